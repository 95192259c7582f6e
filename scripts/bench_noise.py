"""The noisy simulator's cost against the noiseless forward, in one run (docs/noise.md).

The paper's actor at batch 12 (one decision round of two environments), one torch thread,
medians: the noiseless forward (the project's default path), the exact density matrix by
superoperators (``fused``, the default under noise) and gate by gate (``reference``), with
the ``nisq`` preset; ``--backward`` adds forward + backward of the fused path.

    python scripts/bench_noise.py [--batch 12] [--repeats 7] [--backward]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from qmarl.quantum.density import density_probs
from qmarl.quantum.noise import PRESETS
from qmarl.quantum.paper import paper_circuit


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _rows(dtype: torch.dtype, args, noise) -> dict[str, float]:
    vqc = paper_circuit("actor", dtype=dtype)
    x = torch.rand(args.batch, vqc.n_inputs, dtype=dtype)
    c = vqc.circuit()
    rows = {}
    with torch.no_grad():
        rows["noiseless forward"] = _median(lambda: vqc(x), args.repeats)
        rows["density, fused"] = _median(
            lambda: density_probs(c, x, vqc.theta, noise), args.repeats
        )
        rows["density, reference"] = _median(
            lambda: density_probs(c, x, vqc.theta, noise, "reference"), 1
        )
    if args.backward:

        def forward_backward():
            density_probs(c, x, vqc.theta, noise)[:, :8].sum().backward()

        rows["density, fused, forward + backward"] = _median(forward_backward, 3)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backward", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"paper actor, batch {args.batch}, noise preset nisq, medians of {args.repeats}")
    print("| dtype | path | time [ms] | / noiseless |")
    print("|---|---|---|---|")
    for dtype in (torch.float32, torch.float64):
        rows = _rows(dtype, args, PRESETS["nisq"])
        base = rows["noiseless forward"]
        for name, t in rows.items():
            print(f"| {str(dtype).split('.')[-1]} | {name} | {1e3 * t:.2f} | {t / base:.0f}x |")


if __name__ == "__main__":
    main()

"""The noisy simulator's cost against the noiseless one, every ratio measured in one run
(docs/noise.md).

**Circuit table.** The paper's actor (8 qubits, 54 rotations, <Z> on all 8), one torch thread,
medians of ``--repeats``, each method against the noiseless default path at the same batch:

* ``noiseless``: the project's default (adjoint) path;
* ``heisenberg, cached``: the default under noise at unchanged parameters (a rollout's rounds,
  an evaluation): only each sample's overlap with the cached observables;
* ``heisenberg``: after every parameter change (a training step's forward): the observables
  moved back through the noisy ansatz, then the overlap;
* ``density, fused`` and ``density, reference``: the exact density-matrix references
  (batch 12 only; the reference only with ``--reference``).

Forward under ``torch.no_grad`` and forward + backward (the gradient of all outputs' sum with
respect to the parameters; ``heisenberg`` then recomputes the observables with their graph).

**Training row.** ``qmarl train --config configs/proposed.toml --drive abstract --updates U``,
noiseless and with ``[model.proposed] noise = "nisq"``, alternating in fresh processes; the
training loop's time (env + actor + update, as the CLI reports them) and the projection of a
1,000-episode run (500 updates: the start-up once, the loop scaled by 500 / U).

    python scripts/bench/bench_noise.py [--batches 12,360] [--repeats 7] [--dtype float32]
        [--reference] [--train-updates 50] [--train-repeats 1] [--noise nisq]
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from qmarl.quantum.density import density_probs
from qmarl.quantum.noise import NoiseModel
from qmarl.quantum.paper import paper_circuit

ROOT = Path(__file__).resolve().parents[2]
SPLIT = re.compile(r"time env ([0-9.]+) s .*actor ([0-9.]+) s, update ([0-9.]+) s")


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _circuit_rows(batch: int, dtype, noise: NoiseModel, args) -> list[tuple[str, float, float]]:
    """(method, forward, forward + backward) seconds at ``batch``."""
    clean = paper_circuit("actor", dtype=dtype)
    noisy = paper_circuit("actor", dtype=dtype, noise=noise)
    x = torch.rand(batch, clean.n_inputs, generator=torch.Generator().manual_seed(0)).to(dtype)
    engine = noisy.heisenberg()

    def forward(m, fresh=False):
        def run():
            if fresh:
                engine._cache.clear()
            with torch.no_grad():
                m(x)

        return _median(run, args.repeats)

    def backward(m):
        def run():
            m.zero_grad()
            m(x).sum().backward()

        return _median(run, args.repeats)

    rows = [
        ("noiseless (adjoint)", forward(clean), backward(clean)),
        ("heisenberg, cached", forward(noisy), float("nan")),
        ("heisenberg", forward(noisy, fresh=True), backward(noisy)),
    ]
    if batch <= 12:
        c = noisy.circuit()
        theta = noisy.theta

        def dens(how, reps):
            def run():
                with torch.no_grad():
                    density_probs(c, x, theta, noise, how)

            def run_back():
                noisy.zero_grad()
                (density_probs(c, x, theta, noise, how) @ noisy.observable).sum().backward()

            return _median(run, reps), _median(run_back, max(1, reps // 2))

        rows.append(("density, fused", *dens("fused", max(3, args.repeats // 2))))
        if args.reference:
            fwd = _median(lambda: density_probs(c, x, theta.detach(), noise, "reference"), 1)
            rows.append(("density, reference", fwd, float("nan")))
    return rows


def _train(config: Path, updates: int, out: Path) -> tuple[float, float]:
    """(wall seconds, training-loop seconds) of one ``qmarl train`` run."""
    cmd = [sys.executable, "-m", "qmarl", "train", "--config", str(config), "--drive", "abstract"]
    cmd += ["--updates", str(updates), "--seed", "0", "--out", str(out), "--force", "--quiet"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    wall = time.perf_counter() - t0
    m = SPLIT.search(res.stdout + res.stderr)
    if m is None:
        raise SystemExit(f"no timing line in the output of {' '.join(cmd)}")
    return wall, sum(float(v) for v in m.groups())


def _training_rows(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        noisy_cfg = Path(tmp) / "noisy.toml"
        noisy_cfg.write_text(
            f'extends = "{ROOT / "configs" / "proposed.toml"}"\n'
            f'[model.proposed]\nnoise = "{args.noise}"\n'
        )
        runs: dict[str, list[tuple[float, float]]] = {"noiseless": [], args.noise: []}
        for _ in range(args.train_repeats):
            for name, cfg in (
                ("noiseless", ROOT / "configs" / "proposed.toml"),
                (args.noise, noisy_cfg),
            ):
                runs[name].append(_train(cfg, args.train_updates, Path(tmp) / name))
    u = args.train_updates
    print(f"\nproposed (configs/proposed.toml), --drive abstract, {u} updates ({2 * u} episodes),")
    print(f"medians of {args.train_repeats} alternating runs; 1,000 episodes = 500 updates")
    print(
        "| device | wall [s] | loop [s] | loop / noiseless | 1,000 episodes [s] (projected) "
        "| / noiseless |"
    )
    print("|---|---|---|---|---|---|")
    base = None
    for name, vals in runs.items():
        wall = statistics.median(v[0] for v in vals)
        loop = statistics.median(v[1] for v in vals)
        full = (wall - loop) + loop * 500 / u
        base = base or (loop, full)
        print(
            f"| {name} | {wall:.1f} | {loop:.1f} | {loop / base[0]:.2f}x | {full:.0f} "
            f"| {full / base[1]:.2f}x |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="12,360")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--noise", default="nisq")
    ap.add_argument("--reference", action="store_true", help="also time the gate-by-gate path")
    ap.add_argument("--train-updates", type=int, default=50, help="0: no training row")
    ap.add_argument("--train-repeats", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    dtype = getattr(torch, args.dtype)
    noise = NoiseModel.parse(args.noise)
    print(f"paper actor, noise {args.noise}, {args.dtype}, 1 thread, medians of {args.repeats}")
    print("| batch | method | forward [ms] | / noiseless | forward + backward [ms] | / noiseless |")
    print("|---|---|---|---|---|---|")
    for batch in (int(b) for b in args.batches.split(",")):
        rows = _circuit_rows(batch, dtype, noise, args)
        f0, b0 = rows[0][1], rows[0][2]
        for name, f, b in rows:
            back = "-" if b != b else f"{1e3 * b:.2f} | {b / b0:.1f}x"
            back = back if b == b else "- | -"
            print(f"| {batch} | {name} | {1e3 * f:.2f} | {f / f0:.1f}x | {back} |")
    if args.train_updates:
        _training_rows(args)


if __name__ == "__main__":
    main()

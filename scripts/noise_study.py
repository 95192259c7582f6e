"""How much noise a trained quantum policy takes: evaluate runs on noisy devices (docs/noise.md).

For every run directory and depolarizing rate ``p`` (``p1 = p2 = p``, no relaxation or readout
error), the greedy total reward over ``--episodes`` held-out episodes; per scheme and rate the
mean and 95 % t-interval over the runs (seeds). Writes JSON and a PNG with ``--out``.

    python scripts/noise_study.py runs/proposed_s0 runs/proposed_s1 ... --episodes 10 \\
        --rates 0,1e-3,1e-2,1e-1 --out docs/noise
    python scripts/noise_study.py --combine a/noise_study.json b/noise_study.json --out docs/noise
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", help="run directories of quantum schemes")
    ap.add_argument("--combine", nargs="+", help="merge earlier noise_study.json files instead")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--rates", default="0,1e-3,3e-3,1e-2,3e-2,1e-1")
    ap.add_argument("--shots", type=int, default=None, help="also estimate from N shots")
    ap.add_argument("--out", default=None, help="folder for noise_study.json and .png")
    args = ap.parse_args()
    from qmarl.cli.evaluate import evaluate_run
    from qmarl.reproduce import confidence_interval
    from qmarl.runtime import configure_torch

    configure_torch()
    rates = [float(r) for r in args.rates.split(",")]
    rows: dict[str, dict[float, list[float]]] = {}
    for path in args.combine or []:
        data = json.loads(Path(path).read_text())
        args.runs, args.episodes = args.runs + data["runs"], data["episodes"]
        for scheme, by_rate in data["raw"].items():
            rows[scheme] = {float(r): v for r, v in by_rate.items()}
        rates = sorted({r for by in rows.values() for r in by})
    for run in [] if args.combine else args.runs:
        for rate in rates:
            noise = f"p1={rate:g},p2={rate:g}"
            res = evaluate_run(
                run,
                args.episodes,
                0,
                progress=False,
                modes=("greedy",),
                noise=noise,
                shots=args.shots,
            )
            total = res["metrics"]["total_reward"]["mean"]
            rows.setdefault(res["scheme"], {}).setdefault(rate, []).append(total)
            print(f"{run}: p = {rate:g}: {total:.1f}", flush=True)
    table = {
        scheme: {rate: confidence_interval(v) for rate, v in by_rate.items()}
        for scheme, by_rate in rows.items()
    }
    print(f"\n| scheme | {' | '.join(f'p = {r:g}' for r in rates)} |")
    print("|---" * (1 + len(rates)) + "|")
    for scheme, by_rate in table.items():
        cells = " | ".join(f"{m:.1f} +- {h:.1f}" for m, h in by_rate.values())
        print(f"| {scheme} | {cells} |")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        data = {
            "episodes": args.episodes,
            "shots": args.shots,
            "runs": args.runs,
            "raw": {s: {str(r): v for r, v in by.items()} for s, by in rows.items()},
        }
        (out / "noise_study.json").write_text(json.dumps(data, indent=1) + "\n")
        _plot(table, out / "noise_study.png")


def _plot(table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for scheme, by_rate in table.items():
        rates = sorted(by_rate)
        x = [max(r, 3e-4) for r in rates]  # p = 0 drawn at the left edge of the log axis
        m = [by_rate[r][0] for r in rates]
        h = [by_rate[r][1] for r in rates]
        ax.errorbar(x, m, yerr=h, marker="o", capsize=3, label=scheme)
    ax.set_xscale("log")
    ax.set_xlabel("depolarizing rate p (p1 = p2; the leftmost point is p = 0)")
    ax.set_ylabel("greedy total reward")
    ax.set_title(
        "Trained quantum policies on a noisy device (mean +- 95 % CI over seeds)", fontsize=9
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()

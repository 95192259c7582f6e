"""How much noise and how few shots a trained quantum policy takes (docs/noise.md).

For every quantum run directory, depolarizing rate ``p`` (``p1 = p2 = p``, no relaxation or
readout error) and shot count (0: exact expectations), the greedy total reward over
``--episodes`` held-out episodes (evaluation seed 0: the same episodes everywhere); per label
(the run's scheme, or ``--label``) the mean and 95 % t-interval over the runs (seeds). Classical
runs (``--classical``) have no circuit: evaluated once, they are flat references. Results are
written after every evaluation (``--out``: noise_study.json, atomically), so a stopped study
loses nothing; ``--combine`` merges earlier JSON files and redraws.

    python scripts/research/noise_study.py runs/a/proposed_s0 runs/a/proposed_s1 ... \\
        --classical runs/b/comp2_s0 ... --episodes 100 --shots 0,1024,128,16 --out docs/noise
    python scripts/research/noise_study.py runs/c/proposed_s0 ... --label "proposed, trained at p=0.1" \\
        --rates 0,0.1 --shots 0 --out docs/noise/trained
    python scripts/research/noise_study.py --combine docs/noise/noise_study.json docs/noise/trained/... \\
        --out docs/noise
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def _save(data: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "noise_study.json.tmp"
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, out / "noise_study.json")


def _merge(into: dict, data: dict) -> None:
    into["episodes"] = data["episodes"]
    into["runs"] += [r for r in data["runs"] if r not in into["runs"]]
    for label, by_shots in data["raw"].items():
        for shots, by_rate in by_shots.items():
            into["raw"].setdefault(label, {}).setdefault(shots, {}).update(by_rate)
    into["classical"].update(data.get("classical", {}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", help="run directories of quantum schemes")
    ap.add_argument("--classical", nargs="*", default=[], help="classical run directories")
    ap.add_argument("--label", default=None, help="label of the quantum runs (default: scheme)")
    ap.add_argument("--combine", nargs="+", help="merge earlier noise_study.json files instead")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--rates", default="0,1e-3,3e-3,1e-2,3e-2,1e-1")
    ap.add_argument("--shots", default="0", help="shot counts, 0: exact expectations")
    ap.add_argument("--out", default=None, help="folder for noise_study.json and .png")
    args = ap.parse_args()
    from qmarl.cli.evaluate import evaluate_run
    from qmarl.runtime import configure_torch

    configure_torch()
    data: dict = {"episodes": args.episodes, "runs": [], "raw": {}, "classical": {}}
    for path in args.combine or []:
        _merge(data, json.loads(Path(path).read_text()))
    out = Path(args.out) if args.out else None
    rates = [float(r) for r in args.rates.split(",")]
    shots_list = [int(s) for s in args.shots.split(",")]

    def total(run, **device) -> tuple[str, float]:
        res = evaluate_run(run, args.episodes, 0, progress=False, modes=("greedy",), **device)
        return res["scheme"], res["metrics"]["total_reward"]["mean"]

    for run in [] if args.combine else args.classical:
        scheme, value = total(run)
        data["classical"].setdefault(scheme, {})[run] = value
        data["runs"].append(run)
        print(f"{run}: {value:.1f}", flush=True)
        if out:
            _save(data, out)
    for run in [] if args.combine else args.runs:
        data["runs"].append(run)
        for shots in shots_list:
            for rate in rates:
                scheme, value = total(run, noise=f"p1={rate:g},p2={rate:g}", shots=shots or None)
                by_rate = data["raw"].setdefault(args.label or scheme, {})
                by_rate = by_rate.setdefault(str(shots), {}).setdefault(f"{rate:g}", {})
                by_rate[run] = value
                print(f"{run}: shots {shots or 'exact'}, p = {rate:g}: {value:.1f}", flush=True)
                if out:
                    _save(data, out)
    if out:
        _save(data, out)
    _report(data, out)


def _report(data: dict, out: Path | None) -> None:
    from qmarl.reproduce import confidence_interval

    table = {
        label: {
            int(shots): {
                float(r): confidence_interval(list(v.values())) for r, v in by_rate.items()
            }
            for shots, by_rate in by_shots.items()
        }
        for label, by_shots in data["raw"].items()
    }
    flat = {s: confidence_interval(list(v.values())) for s, v in data["classical"].items()}
    for shots in sorted({s for t in table.values() for s in t}, key=lambda s: -(s or 1e18)):
        rates = sorted({r for t in table.values() for r in t.get(shots, {})})
        print(f"\nshots {shots or 'exact'} ({data['episodes']} episodes per seed, greedy)")
        print(f"| scheme | {' | '.join(f'p = {r:g}' for r in rates)} |")
        print("|---" * (1 + len(rates)) + "|")
        for label, by_shots in table.items():
            if shots in by_shots:
                cells = [by_shots[shots].get(r) for r in rates]
                text = " | ".join("" if c is None else f"{c[0]:.1f} +- {c[1]:.1f}" for c in cells)
                print(f"| {label} | {text} |")
    for scheme, (m, h) in flat.items():
        print(f"{scheme} (classical, flat): {m:.1f} +- {h:.1f}")
    if out:
        _plot(table, flat, out / "noise_study.png")


def _plot(table: dict, flat: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shots_all = sorted({s for t in table.values() for s in t}, key=lambda s: -(s or 1e18))
    fig, axes = plt.subplots(
        1, len(shots_all), figsize=(3.4 * len(shots_all), 3.6), sharey=True, squeeze=False
    )
    for ax, shots in zip(axes[0], shots_all, strict=True):
        for (scheme, (m, h)), grey, ls in zip(
            flat.items(), ("0.3", "0.6"), ("--", ":"), strict=False
        ):
            ax.axhline(m, ls=ls, lw=1, color=grey, label=f"{scheme} (classical)")
            ax.axhspan(m - h, m + h, color=grey, alpha=0.1)
        for label, by_shots in table.items():
            by_rate = by_shots.get(shots)
            if not by_rate:
                continue
            rates = sorted(by_rate)
            x = [max(r, 3e-4) for r in rates]  # p = 0 drawn at the left edge of the log axis
            ax.errorbar(
                x,
                [by_rate[r][0] for r in rates],
                yerr=[by_rate[r][1] for r in rates],
                marker="o",
                capsize=3,
                label=label,
            )
        ax.set_xscale("log")
        ax.set_title(f"shots: {shots or 'exact'}", fontsize=9)
        ax.set_xlabel("depolarizing p (leftmost: p = 0)", fontsize=8)
    axes[0][0].set_ylabel("greedy total reward (mean +- 95 % CI)")
    axes[0][-1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()

"""Training curves (mean and 95 % CI over seeds) from learning_ablation.py summaries.

    python scripts/research/plot_learning.py --out docs/learning/curves.png \\
        "tuned proposed=runs/learning/tuned_proposed" "tuned comp3=runs/learning/tuned_comp3"

Each curve is the per-update mean training reward; the x axis counts training episodes
(updates x environments per update), so runs with different ``envs`` line up. A
``label=file.csv`` argument reads a CSV with columns ``episode, mean, ci`` instead.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from qmarl.reproduce import confidence_interval


def _curve(source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    path = Path(source)
    if path.suffix == ".csv":
        rows = list(csv.DictReader(path.open()))
        x, m, h = (np.array([float(r[k]) for r in rows]) for k in ("episode", "mean", "ci"))
        w = max(1, len(x) // 15)  # the same smoothing as the runs' curves
        kernel = np.ones(w) / w
        return x[w - 1 :], np.convolve(m, kernel, "valid"), np.convolve(h, kernel, "valid")
    summary = json.loads((path / "summary.json").read_text())
    curves = np.array([s["curve"] for s in summary["seeds"]])
    envs = 1
    cfg = path / f"s{summary['seeds'][0]['seed']}" / "config.toml"
    for line in cfg.read_text().splitlines():
        if line.startswith("envs ="):
            envs = int(line.split("=")[1])
    w = max(1, curves.shape[1] // 15)  # smooth over a few updates
    smooth = np.array([np.convolve(c, np.ones(w) / w, "valid") for c in curves])
    stats = [confidence_interval(smooth[:, i]) for i in range(smooth.shape[1])]
    episodes = (np.arange(smooth.shape[1]) + w) * envs
    return episodes, np.array([m for m, _ in stats]), np.array([h for _, h in stats])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--title", default="training reward (mean, 95 % CI over seeds)")
    p.add_argument("--hline", action="append", default=[], help="label=value reference line")
    p.add_argument("curves", nargs="+", help="label=run folder (or label=curve.csv)")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for item in args.curves:
        label, _, source = item.partition("=")
        x, m, h = _curve(source)
        ax.plot(x, m, label=label, lw=1.6)
        ax.fill_between(x, m - np.nan_to_num(h), m + np.nan_to_num(h), alpha=0.2)
    for item in args.hline:
        label, _, value = item.partition("=")
        ax.axhline(float(value), ls="--", lw=1, color="gray")
        ax.text(0, float(value) + 0.8, label, fontsize=8, color="gray")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("total reward per episode")
    ax.set_title(args.title)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The reproduction's report: Table IV beside the paper's numbers, the figures, report.md."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from qmarl.metrics import TABLE4_LABELS
from qmarl.reproduce.profile import SCHEME_ORDER
from qmarl.run.rundir import RunDir

# The paper's Table IV (their environment, not ours), by scheme and metric
PAPER_TABLE4 = {
    "proposed": {
        "amr_load": 6.0,
        "warehouse_load": 511,
        "amr_overflow": 81,
        "warehouse_overflow": 2.6,
        "amr_underflow": 77,
        "warehouse_underflow": 371,
        "precision": 92.1,
        "processing_time": 292,
    },
    "comp1": {
        "amr_load": 2.9,
        "warehouse_load": 88,
        "amr_overflow": 101,
        "warehouse_overflow": 0,
        "amr_underflow": 106,
        "warehouse_underflow": 628,
        "precision": 90.8,
        "processing_time": 294,
    },
    "comp2": {
        "amr_load": 9.3,
        "warehouse_load": 87,
        "amr_overflow": 224,
        "warehouse_overflow": 0,
        "amr_underflow": 227,
        "warehouse_underflow": 630,
        "precision": 90.8,
        "processing_time": 255,
    },
    "comp3": {
        "amr_load": 2.9,
        "warehouse_load": 244,
        "amr_overflow": 131,
        "warehouse_overflow": 5.1,
        "amr_underflow": 136,
        "warehouse_underflow": 493,
        "precision": 92.2,
        "processing_time": 371,
    },
    "comp4": {
        "amr_load": 2.6,
        "warehouse_load": 87,
        "amr_overflow": 103,
        "warehouse_overflow": 0,
        "amr_underflow": 100,
        "warehouse_underflow": 579,
        "precision": 89.3,
        "processing_time": 253,
    },
}
ROWS = ("total_reward", *TABLE4_LABELS)  # Table IV's rows, and Fig. 4's curves
FIG5_PHASES = ("random {61.9, 95.8, 97.1} %", "61.9 %", "95.8 %", "97.1 %")
# two-sided 95 % Student t quantiles by degrees of freedom
T975 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
}


def confidence_interval(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval (nan for one value)."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    t = T975.get(len(v) - 1, 1.96)
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(len(v)))


def table4(evals: list[dict]) -> dict:
    """Table IV: per scheme and metric, the mean and 95 % CI of the runs' evaluation means."""
    table = {}
    for scheme in SCHEME_ORDER:
        rows = [e for e in evals if e["scheme"] == scheme]
        if not rows:
            continue
        table[scheme] = {}
        for key in ROWS:
            mean, half = confidence_interval([r["summary"][key]["mean"] for r in rows])
            table[scheme][key] = {"mean": mean, "ci95": half}
    return table


def fig5_summary(fig5: dict, phase_rounds: int) -> dict:
    """Fig. 5: per-round means over the runs, and per-phase means of ``phase_rounds`` rounds."""
    p = np.asarray(fig5["precision"])
    q = np.asarray(fig5["qc_rate"])
    phases = [(i * phase_rounds, (i + 1) * phase_rounds) for i in range(len(FIG5_PHASES))]
    return {
        "precision_per_round": p.mean(axis=0).tolist(),
        "qc_rate_per_round": q.mean(axis=0).tolist(),
        "phase_precision": [float(p[:, a:b].mean()) for a, b in phases],
        "phase_qc_rate": [float(q[:, a:b].mean()) for a, b in phases],
        "runs": int(p.shape[0]),
    }


# -- figures ---------------------------------------------------------------------------------
# Fig. 4(a)'s final total rewards as the paper states them (§V-B): (low, high) of the range
PAPER_FINAL_REWARD = {
    "proposed": (-37.0, -37.0),
    "comp1": (-240.0, -205.0),
    "comp2": (-240.0, -205.0),
    "comp3": (-47.0, -27.0),  # "similar performance to the proposed scheme (+-10)"
    "comp4": (-200.0, -200.0),  # "the expected value of the total reward when a random walk"
}
FINAL_SHARE = 0.1  # the final value of a training curve: the mean of its last 10 % of updates


def fig4_final(out: Path, seeds: int) -> dict:
    """Per scheme: the final training total reward (mean of each run's last ``FINAL_SHARE`` of
    updates), mean and 95 % CI across seeds, beside the paper's final value."""
    table = {}
    for scheme in SCHEME_ORDER:
        finals = []
        for seed in range(seeds):
            run = RunDir(out / "runs" / f"{scheme}_s{seed}")
            if run.metrics.exists():
                rows = [float(r["total_reward"]) for r in run.read_metrics()]
                finals.append(float(np.mean(rows[-max(1, round(FINAL_SHARE * len(rows))) :])))
        if finals:
            mean, ci = confidence_interval(finals)
            table[scheme] = {"mean": mean, "ci95": ci, "paper": PAPER_FINAL_REWARD[scheme]}
    return table


def figures(out: Path, results: dict, phase_rounds: int) -> None:
    """Write the PNG figures of every experiment in ``results`` into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    if "fig4" in results["experiments"]:
        _fig4(out, results["seeds"])
    if "fig5" in results:
        _fig5(out, results["fig5"], phase_rounds)
    if "fig6" in results:
        _fig6(out, results["fig6"])


def _save(fig, out: Path, name: str) -> None:
    import matplotlib.pyplot as plt
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=90)
    plt.close(fig)
    # a 64-colour palette: line plots lose nothing visible and shrink about 4x
    img = Image.open(buf).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
    tmp = out / f".{name}.tmp.png"
    img.save(tmp, optimize=True)
    tmp.replace(out / name)


def _fig4(out: Path, seeds: int) -> None:
    import matplotlib.pyplot as plt

    for key in ROWS:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for k, scheme in enumerate(SCHEME_ORDER):
            curves = []
            for seed in range(seeds):
                run = RunDir(out / "runs" / f"{scheme}_s{seed}")
                if run.metrics.exists():
                    rows = run.read_metrics()
                    curves.append([float(r[key]) for r in rows])
                    episodes = [int(r["episodes"]) for r in rows]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            arr = np.asarray([c[:n] for c in curves])
            x = np.asarray(episodes[:n])
            w = max(1, n // 50)  # the mean across seeds, smoothed over 2 % of the run
            smooth = np.convolve(arr.mean(0), np.ones(w) / w, mode="valid")
            (line,) = ax.plot(x[w - 1 :], smooth, label=scheme, lw=1.2)
            ax.fill_between(x, arr.min(0), arr.max(0), alpha=0.15, color=line.get_color())
            if key == "total_reward":  # the paper's final value (a bar where it gives a range)
                lo, hi = PAPER_FINAL_REWARD[scheme]
                xs = x[-1] * (1.03 + 0.025 * k)
                ax.plot([xs, xs], [lo, hi], color=line.get_color(), lw=3, marker="_", ms=8)
        ax.set_title(
            TABLE4_LABELS.get(key, "(total) reward")
            + (" (right: the paper's final values)" if key == "total_reward" else ""),
            fontsize=9,
        )
        ax.set_xlabel("training episode")
        ax.legend(fontsize=7)
        fig.tight_layout()
        _save(fig, out, f"fig4_{key}.png")


def _fig5(out: Path, f5: dict, phase_rounds: int) -> None:
    import matplotlib.pyplot as plt

    rounds = np.arange(1, len(f5["precision_per_round"]) + 1)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.plot(rounds, f5["precision_per_round"], label="delivered precision [%]")
    for i in range(1, len(FIG5_PHASES)):
        ax.axvline(i * phase_rounds + 0.5, color="grey", lw=0.8, ls="--")
    ax2 = ax.twinx()
    ax2.bar(rounds, f5["qc_rate_per_round"], alpha=0.25, color="purple", label="QC request rate")
    ax.set_xlabel("round (minute)")
    ax.set_ylabel("precision [%]")
    ax2.set_ylabel("QC request rate")
    ax.set_title(
        "Fig. 5: robustness of quality control (phases: random, 61.9 %, 95.8 %, 97.1 %)",
        fontsize=9,
    )
    fig.tight_layout()
    _save(fig, out, "fig5_robustness.png")


def _fig6(out: Path, f6: dict) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for enc, cs in f6["curves"].items():
        arr = np.asarray(cs)
        x = np.arange(1, arr.shape[1] + 1)
        label = {"angle": "1-variable", "dense2": "2-variable", "dense4": "4-variable"}[enc]
        ax.plot(x, arr.mean(0), label=label)
        ax.fill_between(x, arr.min(0), arr.max(0), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("MSE")
    ax.set_title("Fig. 6: state-encoding mini-experiment (50 trainable rotations each)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out, "fig6_encoding.png")


# -- report.md -------------------------------------------------------------------------------
def report(results: dict, phase_rounds: int) -> str:
    """The text of report.md for ``results``."""
    lines = ["# Reproduction report", ""]
    lines += [
        f"Command: `{results['command']}`",
        "",
        f"Profile `{results['profile']}`: {results['seeds']} seed(s), {results['episodes']} training episode(s) per run, "
        f"{results['eval_episodes']} greedy evaluation episode(s), backend `{results['backend']}`, "
        f"wall time {results['wall_time_s'] / 60:.1f} min.",
        "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()),
        "",
    ]
    if results.get("setting"):
        lines += ["Setting: " + ", ".join(f"{k} `{v}`" for k, v in results["setting"].items()), ""]
    if "table4" in results:
        lines += _table4_md(results["table4"])
    if results.get("fig4_final"):
        lines += _final_md(results["fig4_final"])
    if "fig4" in results["experiments"]:
        lines += [
            "## Fig. 4: training curves (mean across seeds, smoothed over 2 % of the run; band min..max)",
            "",
        ]
        lines += [f"![{k}](fig4_{k}.png)" for k in ROWS] + [""]
    if "fig5" in results:
        lines += _fig5_md(results["fig5"], phase_rounds)
    if "fig6" in results:
        lines += _fig6_md(results["fig6"])
    return "\n".join(lines) + "\n"


def _final_md(final: dict) -> list[str]:
    lines = [
        "## Fig. 4(a): final training reward (mean of the last 10 % of updates; mean +- 95 % CI "
        "across seeds) beside the paper's",
        "",
        "| scheme | ours | paper |",
        "|---|---|---|",
    ]
    for scheme, row in final.items():
        ci = "" if math.isnan(row["ci95"]) else f" +- {row['ci95']:.1f}"
        lo, hi = row["paper"]
        paper = f"{lo:g}" if lo == hi else f"{lo:g} to {hi:g}"
        lines.append(f"| {scheme} | {row['mean']:.1f}{ci} | {paper} |")
    return [*lines, ""]


def _table4_md(table: dict) -> list[str]:
    lines = ["## Table IV (ours: mean +- 95 % CI across seeds; paper: their environment)", ""]
    schemes = [s for s in SCHEME_ORDER if s in table]
    lines.append(
        "| metric | "
        + " | ".join(f"{s} (ours)" for s in schemes)
        + " | "
        + " | ".join(f"{s} (paper)" for s in schemes)
        + " |"
    )
    lines.append("|---" * (1 + 2 * len(schemes)) + "|")
    for key in ROWS:
        ours = []
        for s in schemes:
            m = table[s][key]
            ci = "" if math.isnan(m["ci95"]) else f" +- {m['ci95']:.1f}"
            ours.append(f"{m['mean']:.1f}{ci}")
        paper = [_paper(s, key) for s in schemes]
        lines.append(
            f"| {TABLE4_LABELS.get(key, 'total reward')} | "
            + " | ".join(ours)
            + " | "
            + " | ".join(paper)
            + " |"
        )
    return [*lines, ""]


def _paper(scheme: str, key: str) -> str:
    """The paper's number for ``scheme`` and ``key``, or '-' where the paper has none."""
    value = PAPER_TABLE4.get(scheme, {}).get(key)
    return "-" if value is None else f"{value:g}"


def _fig5_md(f5: dict, phase_rounds: int) -> list[str]:
    lines = [
        "## Fig. 5: robustness of quality control",
        "",
        "![fig5](fig5_robustness.png)",
        "",
        "| phase | input precision | delivered precision [%] | QC request rate |",
        "|---|---|---|---|",
    ]
    for i, name in enumerate(FIG5_PHASES):
        lines.append(
            f"| {i + 1} | {name} | {f5['phase_precision'][i]:.1f} | {f5['phase_qc_rate'][i]:.2f} |"
        )
    rounds = len(FIG5_PHASES) * phase_rounds
    return [*lines, "", f"({f5['runs']} runs of {rounds} rounds.)", ""]


def _fig6_md(f6: dict) -> list[str]:
    lines = [
        "## Fig. 6: state encoding",
        "",
        "![fig6](fig6_encoding.png)",
        "",
        "| encoding | final MSE (mean +- std) |",
        "|---|---|",
    ]
    for enc, v in f6["final"].items():
        lines.append(f"| {enc} | {v['final_mse_mean']:.4f} +- {v['final_mse_std']:.4f} |")
    return [*lines, ""]

"""The paper's claims, one column per reproduction setting (docs/reproduction.md).

Reads the ``results.json`` of ``qmarl reproduce --profile paper`` runs (one folder per
setting) and prints a markdown table: for every claim, whether it holds in that setting and the
numbers behind it (greedy evaluation, mean +- 95 % CI across seeds).

    python scripts/research/claims_table.py docs/reproduction/abstract-paper docs/reproduction/...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

LEARNERS = ("proposed", "comp1", "comp2", "comp3")


def _r(t4: dict, scheme: str) -> tuple[float, float]:
    m = t4[scheme]["total_reward"]
    return m["mean"], m["ci95"]


def _fmt(t4: dict, scheme: str) -> str:
    m, h = _r(t4, scheme)
    return f"{scheme} {m:.1f} +- {h:.1f}"


def above(t4: dict, a: str, b: str) -> str:
    """'yes' when a's interval lies above b's, 'no' when below, 'level' when they overlap."""
    (ma, ha), (mb, hb) = _r(t4, a), _r(t4, b)
    if ma - ha > mb + hb:
        return "yes"
    if ma + ha < mb - hb:
        return "no"
    return "level"


def claims(res: dict) -> dict[str, str]:
    t4 = res["table4"]
    out = {}
    verdicts = {s: above(t4, s, "comp4") for s in LEARNERS}
    beat = [s for s, v in verdicts.items() if v == "yes"]
    below = [s for s, v in verdicts.items() if v == "no"]
    head = (
        "**holds for every learner**"
        if len(beat) == 4
        else f"**holds for {', '.join(beat)}**"
        if beat
        else "**does not hold**"
    )
    if below:
        head += f"; below the random walk: {', '.join(below)}"
    out["MARL beats the random walk (greedy evaluation, 100 held-out episodes)"] = (
        f"{head} ({_fmt(t4, 'comp4')}; " + ", ".join(_fmt(t4, s) for s in LEARNERS) + ")"
    )
    final = res.get("fig4_final")
    if final:  # the training curves' last 10 %, sampled actions: where Fig. 4 makes the claim
        ft = {k: {"total_reward": v} for k, v in final.items()}
        beat = [s for s in LEARNERS if above(ft, s, "comp4") == "yes"]
        out["... in the training curves (Fig. 4(a), last 10 %, sampled)"] = (
            (
                "**holds for every learner**"
                if len(beat) == 4
                else f"**holds for {', '.join(beat)}**"
                if beat
                else "**does not hold**"
            )
            + " ("
            + ", ".join(_fmt(ft, s) for s in ("comp4", *LEARNERS))
            + ")"
        )
    v1, v2 = above(t4, "proposed", "comp1"), above(t4, "proposed", "comp2")
    word = {"yes": "ahead of", "no": "behind", "level": "level with"}
    verdict = "**holds**" if v1 == v2 == "yes" else "**does not hold**"
    out["proposed beats comp1 and comp2 at equal parameters"] = (
        f"{verdict}: proposed is {word[v1]} comp1 and {word[v2]} comp2 "
        f"({_fmt(t4, 'proposed')}, {_fmt(t4, 'comp1')}, {_fmt(t4, 'comp2')})"
    )
    (mp, hp), (m3, h3) = _r(t4, "proposed"), _r(t4, "comp3")
    v3 = above(t4, "proposed", "comp3")
    if v3 == "yes" or (v3 == "level" and abs(mp - m3) <= 10 and max(hp, h3) <= 10):
        verdict = "**holds**"
    elif v3 == "level":
        verdict = "**undecided** (the intervals are too wide to tell)"
    else:
        verdict = "**does not hold**"
    out["proposed matches comp3 with ~364x fewer parameters"] = (
        f"{verdict}: {word[v3]} comp3, difference {mp - m3:+.1f} (the paper: within about 10) "
        f"({_fmt(t4, 'proposed')}, {_fmt(t4, 'comp3')})"
    )
    f5 = res.get("fig5")
    if f5:
        q, p = f5["phase_qc_rate"], f5["phase_precision"]
        raises, lowers = q[1] > q[0], q[2] < q[1] and q[3] <= q[2]
        verdict = (
            "**holds**"
            if raises and lowers
            else "**partly**: QC goes up when the input precision drops, but not down after it"
            if raises
            else "**does not hold**: QC does not go up when the input precision drops"
        )
        out["QC robust to changing input precision (Fig. 5)"] = (
            f"{verdict}; QC rate per phase "
            + " / ".join(f"{v:.2f}" for v in q)
            + ", delivered precision "
            + " / ".join(f"{v:.1f}" for v in p)
            + " % (the paper: QC up in phase 2, none in 3-4; lowest 72.4 %)"
        )
    f6 = res.get("fig6")
    if f6:
        mse = {k: v["final_mse_mean"] for k, v in f6["final"].items()}
        ok = mse["angle"] < 0.1 and mse["dense2"] < 0.1 and mse["dense4"] > 2 * mse["dense2"]
        out["1- and 2-variable encodings learn, 4-variable does not (Fig. 6)"] = (
            f"{'**holds**' if ok else '**does not hold**'}: final MSE "
            + ", ".join(f"{k} {v:.3f}" for k, v in mse.items())
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", help="reproduction folders holding results.json")
    args = p.parse_args(argv)
    settings = []
    for folder in args.folders:
        res = json.loads(Path(folder, "results.json").read_text())
        s = res.get("setting", {})
        name = f"{s.get('drive', '?')} factory, {s.get('config', '?')} config"
        settings.append((name.replace("planar factory", "physics factory (planar)"), claims(res)))
    rows = list(settings[0][1])
    print("| claim (paper) | " + " | ".join(name for name, _ in settings) + " |")
    print("|---" * (1 + len(settings)) + "|")
    for claim in rows:
        print(f"| {claim} | " + " | ".join(c.get(claim, "-") for _, c in settings) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

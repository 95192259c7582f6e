"""Our reading of the paper, checked against its own reference points (docs/model.md, "Readings").

Three parts, printed as markdown tables (and written as JSON with ``--json``):

1. **The paper against itself**: its Table IV (comp4 and proposed) put into eq. 6 under each
   reading of the precision utility (eq. 2 shifted to ``p - 1`` or as printed), of eqs. 4-5's
   units (over-/underflow per capacity or in kg) and of Table IV's units (episode totals or
   per-round means), beside the total rewards the paper states (random walk about -200,
   proposed -37).
2. **The random walk and the rule on the abstract factory** (``drive = "abstract"``) under each
   reading, 100 held-out episodes each: mean total reward with its 95 % interval.
3. **The constants the paper does not give**: the random walk's total reward as the warehouse
   outflow (kg per round and warehouse) varies, the default reading.
4. **How a quantity level maps to kilograms** (``p_min``, ``p_max``): the random walk and the
   rule with 1-2, 10-30 (ours) and 1-30 LCDs of 6 kg per trip.

    python scripts/research/paper_readings.py --episodes 100 --json docs/reproduction/readings.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import tempfile
from pathlib import Path

import numpy as np

PAPER_TOTAL = {"comp4": -200.0, "proposed": -37.0}  # Fig. 4(a) / §V-B
# Table IV of the paper: (precision %, processing time, AMR over, AMR under, WH over, WH under)
PAPER_TABLE4 = {
    "proposed": (92.1, 292.0, 81.0, 77.0, 2.6, 371.0),
    "comp4": (89.3, 253.0, 103.0, 100.0, 0.0, 579.0),
}
N, M, T = 6, 2, 30
C_AMR, C_WH = 500.0, 2000.0
W_D, W_B, W_W = 0.1, 1.0, 10.0
PRECISION = ("shifted", "paper")
BALANCE = ("capacity", "kg")
TABLE4_UNITS = ("episode totals", "per-round means")


def paper_implied_reward(scheme: str, precision: str, balance: str, units: str) -> float:
    """Eq. 6 summed over an episode, with the paper's Table IV as the episode's averages."""
    p, minutes, ao, au, wo, wu = PAPER_TABLE4[scheme]
    quality = N * T * (p / 100 - (1.0 if precision == "shifted" else 0.0))
    delay = -W_D * minutes  # (h) is the episode's sum of 1 + tau_qual q (eq. 3)
    rounds = T if units == "per-round means" else 1
    c_a, c_w = (C_AMR, C_WH) if balance == "capacity" else (1.0, 1.0)
    return quality + delay - W_B * rounds * (ao + au) / c_a - W_W * rounds * (wo + wu) / c_w


def part1() -> list[dict]:
    rows = []
    for precision, balance, units in itertools.product(PRECISION, BALANCE, TABLE4_UNITS):
        row = {"precision_utility": precision, "balance_units": balance, "table4": units}
        for scheme in ("comp4", "proposed"):
            row[scheme] = paper_implied_reward(scheme, precision, balance, units)
        row["gap"] = row["proposed"] - row["comp4"]
        rows.append(row)
    return rows


def evaluate(scheme: str, env: dict, episodes: int) -> dict:
    from qmarl.cli.common import env_factory
    from qmarl.config import TrainConfig
    from qmarl.learn.trainer import build_models
    from qmarl.reproduce import confidence_interval
    from qmarl.run.envpool import env_sizes
    from qmarl.run.evaluate import evaluate_policy

    cfg = TrainConfig(scheme=scheme, env=env).validate("paper_readings")
    make = env_factory(cfg)
    probe = make()
    actor, _, _ = build_models(cfg, env_sizes(probe))
    probe.close()
    eps = evaluate_policy(actor, make, episodes, seed=0, greedy=scheme != "comp4")
    totals = [e["total_reward"] for e in eps]
    mean, half = confidence_interval(totals)
    out = {"mean": mean, "ci95": half}
    for k in ("amr_underflow", "warehouse_underflow", "amr_overflow", "processing_time"):
        out[k] = float(np.mean([e[k] for e in eps]))
    return out


def part2(episodes: int) -> list[dict]:
    rows = []
    for precision, balance in itertools.product(PRECISION, BALANCE):
        env = {"drive": "abstract", "precision_utility": precision, "balance_units": balance}
        row = {"precision_utility": precision, "balance_units": balance}
        for scheme in ("comp4", "rule"):
            row[scheme] = evaluate(scheme, env, episodes)
        rows.append(row)
    return rows


def part3(episodes: int, outflows: list[float]) -> list[dict]:
    from factory3d import builtin_path

    text = builtin_path("lcd_factory").read_text()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for outflow in outflows:
            plan = Path(tmp, f"lcd_factory_outflow{outflow:g}.xml")
            plan.write_text(
                re.sub(
                    r'<numeric name="outflow_mean" data="[^"]*"/>',
                    f'<numeric name="outflow_mean" data="{outflow:g}"/>',
                    text,
                )
            )
            env = {"drive": "abstract", "scenario": str(plan)}
            rows.append({"outflow_mean": outflow, "comp4": evaluate("comp4", env, episodes)})
    return rows


QUANTITIES = {
    "1-2 LCDs": (6.0, 12.0),
    "10-30 LCDs (ours)": (60.0, 180.0),
    "1-30 LCDs": (6.0, 180.0),
}


def part4(episodes: int) -> list[dict]:
    rows = []
    for label, (lo, hi) in QUANTITIES.items():
        env = {"drive": "abstract", "p_min": lo, "p_max": hi}
        row = {"quantity": label, "p_min": lo, "p_max": hi}
        for scheme in ("comp4", "rule"):
            row[scheme] = evaluate(scheme, env, episodes)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per cell")
    p.add_argument("--outflows", default="100,200,300,400,600,800")
    p.add_argument("--json", help="also write every number to this JSON file")
    args = p.parse_args(argv)
    from qmarl.runtime import configure_torch

    configure_torch()
    res = {"part1": part1(), "part2": part2(args.episodes)}
    res["part3"] = part3(args.episodes, [float(v) for v in args.outflows.split(",")])
    res["part4"] = part4(args.episodes)

    print("## 1. The paper's Table IV put into eq. 6 (paper: comp4 about -200, proposed -37)\n")
    print("| u^q (eq. 2) | eqs. 4-5 in | Table IV as | comp4 | proposed | proposed - comp4 |")
    print("|---|---|---|---|---|---|")
    for r in res["part1"]:
        print(
            f"| {r['precision_utility']} | {r['balance_units']} | {r['table4']} | "
            f"{r['comp4']:.1f} | {r['proposed']:.1f} | {r['gap']:+.1f} |"
        )
    print("\n## 2. Random walk and rule on the abstract factory (mean +- 95 % CI over episodes)\n")
    print("| u^q (eq. 2) | eqs. 4-5 in | comp4 | rule | comp4 vs -200 |")
    print("|---|---|---|---|---|")
    for r in res["part2"]:
        c, u = r["comp4"], r["rule"]
        print(
            f"| {r['precision_utility']} | {r['balance_units']} | {c['mean']:.1f} +- "
            f"{c['ci95']:.1f} | {u['mean']:.1f} +- {u['ci95']:.1f} | "
            f"{100 * (c['mean'] + 200) / 200:+.0f} % |"
        )
    print("\n## 3. Random walk vs the warehouse outflow (paper silent; ours 300 kg per round)\n")
    print("| outflow mean [kg/round] | comp4 | warehouse underflow [kg/episode] |")
    print("|---|---|---|")
    for r in res["part3"]:
        c = r["comp4"]
        print(
            f"| {r['outflow_mean']:g} | {c['mean']:.1f} +- {c['ci95']:.1f} | "
            f"{c['warehouse_underflow']:.0f} |"
        )
    print("\n## 4. Quantity levels in kg (p_min, p_max; default reading)\n")
    print("| quantity per trip | comp4 | rule | comp4 AMR underflow [kg/episode] |")
    print("|---|---|---|---|")
    for r in res["part4"]:
        c, u = r["comp4"], r["rule"]
        print(
            f"| {r['quantity']} ({r['p_min']:g}-{r['p_max']:g} kg) | {c['mean']:.1f} +- "
            f"{c['ci95']:.1f} | {u['mean']:.1f} +- {u['ci95']:.1f} | {c['amr_underflow']:.0f} |"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

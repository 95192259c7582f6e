"""Benchmark the fleet controller on random traffic: robot-robot contacts, time-outs, travel time.

Each round is a random joint errand, as a uniformly random policy would send it: every AMR to
a uniformly drawn warehouse, with quality control (QC bay, defect point) with probability 1/2,
then home. Round ``i`` of a configuration draws from ``default_rng([seed, i])``, so two runs (two
versions of the controller) drive the same errands; ``--save FILE`` keeps every round's facts and
``--baseline FILE`` adds, per configuration, the travel-time cost on the rounds both runs drove.

    python scripts/bench/bench_fleet.py [--configs lcd_factory:planar:6,...] [--rounds 1000]
        [--workers 2] [--save now.json] [--baseline before.json]

A configuration is ``plan:drive:amrs[:rounds[:first]]`` (its own round count overrides
``--rounds``; ``first``: the index of its first round, to run a long configuration in parts);
``rounds`` = ``all`` drives every joint errand of the env's decision space instead (round ``i``
is ``FactoryEnv.joint_errand(i)``: ``(2 M)^N`` rounds, 4,096 on the default plan).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time

import numpy as np

import factory3d
from factory3d import PhysicsRunner
from factory3d.rounds.errands import random_errands

DEFAULT_CONFIGS = (
    "lcd_factory:planar:6,lcd_factory:wheels:6,lcd_factory_xl:planar:6,"
    "lcd_factory_xl:planar:12,lcd_factory_xl:planar:24:100"
)


def _run_share(job: tuple[str, str, int, list[int], int, bool]) -> list[dict]:
    """Simulate the rounds ``indices`` of one configuration (in a worker process)."""
    plan, drive, n, indices, seed, space = job
    sc = factory3d.load_scenario(plan, n_amrs=n)
    runner = PhysicsRunner(sc, drive=drive)
    env = factory3d.make_env(plan, n_amrs=n, drive=drive, physics_cache="off") if space else None
    out = []
    for i in indices:
        if env is not None:
            errands = env.joint_errands(*env.joint_errand(i))
        else:
            errands = random_errands(sc, runner, np.random.default_rng([seed, i]))
        t0 = time.perf_counter()
        res = runner.run_round(errands)
        out.append(
            {
                "round": i,
                "wall": time.perf_counter() - t0,
                "sim_time": res.sim_time,
                "travel": res.travel_time.tolist(),
                "robot_contacts": int(res.robot_contacts.sum()) // 2,  # onsets of a pair
                "obstacle_contacts": int(res.obstacle_contacts.sum()),
                "timed_out": bool(res.timed_out.any()),
                "cause": res.timeout_cause,
            }
        )
    return out


def measure(config: str, rounds: int, workers: int, seed: int) -> tuple[str, list[dict]]:
    parts = config.split(":")
    plan, drive, n = parts[0], parts[1], int(parts[2])
    space = len(parts) > 3 and parts[3] == "all"
    if space:
        rounds = factory3d.make_env(
            plan, n_amrs=n, drive=drive, physics_cache="off"
        ).n_joint_errands
    else:
        rounds = int(parts[3]) if len(parts) > 3 else rounds
    first = int(parts[4]) if len(parts) > 4 else 0
    shares = [list(range(first + w, first + rounds, workers)) for w in range(workers)]
    jobs = [(plan, drive, n, s, seed, space) for s in shares if s]
    if workers > 1:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            results = [r for share in pool.map(_run_share, jobs) for r in share]
    else:
        results = _run_share(jobs[0])
    return f"{plan}:{drive}:{n}", sorted(results, key=lambda r: r["round"])


def summary(rows: list[dict]) -> dict:
    """Contacts, time-outs and travel times of one configuration's rounds."""
    ok = [r for r in rows if not r["timed_out"]]
    return {
        "rounds": len(rows),
        "contacts": sum(r["robot_contacts"] for r in rows),
        "rounds_with_contact": sum(r["robot_contacts"] > 0 for r in rows),
        "obstacle": sum(r["obstacle_contacts"] for r in rows),
        "timeouts": sum(r["timed_out"] for r in rows),
        "travel": statistics.mean(float(np.mean(r["travel"])) for r in ok) if ok else float("nan"),
        "round_time": statistics.mean(r["sim_time"] for r in ok) if ok else float("nan"),
        "wall": statistics.median(r["wall"] for r in rows),
    }


def travel_cost(rows: list[dict], base: list[dict]) -> str:
    """Mean per-AMR travel time now / baseline, on the rounds neither timed out, and the
    median over those rounds of each round's change (its mean over AMRs)."""
    before = {r["round"]: r for r in base if not r["timed_out"]}
    pairs = [
        (np.mean(r["travel"]), np.mean(before[r["round"]]["travel"]))
        for r in rows
        if r["round"] in before and not r["timed_out"]
    ]
    if not pairs:
        return "-"
    now, then = (statistics.mean(p[i] for p in pairs) for i in (0, 1))
    median = statistics.median(a / b - 1 for a, b in pairs)
    return (
        f"{then:.1f} -> {now:.1f} s ({now / then - 1:+.1%}; median round {median:+.2%}; "
        f"{len(pairs)} rounds)"
    )


def print_row(name: str, rows: list[dict], base: dict) -> None:
    s = summary(rows)
    plan, drive, n = name.split(":")
    cost = travel_cost(rows, base[name]) if name in base else "-"
    print(
        f"| {plan} | {drive} | {n} | {s['rounds']} | {s['contacts']} "
        f"| {s['rounds_with_contact']} | {s['timeouts']} | {s['travel']:.1f} "
        f"| {s['round_time']:.1f} | {s['wall']:.2f} | {cost} |",
        flush=True,
    )


def load(paths: str) -> dict[str, list[dict]]:
    """Merge ``--save`` files (comma-separated): rounds of the same configuration join."""
    out: dict[str, dict[int, dict]] = {}
    for path in paths.split(","):
        with open(path) as f:
            for name, rows in json.load(f).items():
                out.setdefault(name, {}).update({r["round"]: r for r in rows})
    return {name: [rows[i] for i in sorted(rows)] for name, rows in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default=DEFAULT_CONFIGS)
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", help="write every round's facts to this JSON file")
    ap.add_argument("--baseline", help="--save file(s) of another version: travel-time cost")
    ap.add_argument("--report", help="print the table of --save file(s) instead of simulating")
    args = ap.parse_args()
    base = load(args.baseline) if args.baseline else {}
    print(
        "| floor plan | drive | AMRs | rounds | robot-robot contacts | rounds with contact "
        "| time-outs | mean travel time per AMR [s] | mean round time [s] | wall per round [s] "
        "| travel time vs baseline |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    if args.report:
        for name, rows in load(args.report).items():
            print_row(name, rows, base)
        return
    saved = {}
    for config in args.configs.split(","):
        name, rows = measure(config, args.rounds, args.workers, args.seed)
        saved[name] = rows
        print_row(name, rows, base)
        if args.save:
            with open(args.save, "w") as f:
                json.dump(saved, f)


if __name__ == "__main__":
    main()

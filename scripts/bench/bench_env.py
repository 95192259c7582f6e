"""Benchmark physics rounds against raw MuJoCo stepping of the same compiled model.

For each floor plan, drive model and fleet size: simulated seconds per wall second of full
rounds (random errands, 30 % with quality control, fixed seed), rounds per second, and the raw
``mj_step`` rate of the same model over the same number of steps, measured in the same run.
Routes are planned (and cached) in a warm-up pass first, so the timings are steady-state.
The raw baseline replays each round's recorded controls open-loop from the same docked start
(one ``mj_step(nstep)`` per control tick and nothing else), so it moves the same robots the
same way. The overhead ratio is round wall time / raw replay wall time for the same simulated
time.

    python scripts/bench/bench_env.py [--rounds 6] [--sizes 6,12,24] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import numpy as np

import factory3d
from factory3d import Errand, PhysicsRunner, Stop


def errands(sc, runner, rng):
    out = []
    for k in range(runner.n):
        w = sc.warehouses[rng.integers(len(sc.warehouses))]
        qc = [Stop(sc.qc, sc.constants["dwell_qc"]), Stop(sc.defect, sc.constants["dwell_qc"])]
        stops = (qc if rng.random() < 0.3 else []) + [
            Stop(w, sc.constants["dwell_dock"]),
            Stop(runner.homes[k], sc.constants["dwell_dock"]),
        ]
        out.append(Errand(stops))
    return out


def measure(name: str, drive: str, n: int, rounds: int, repeats: int) -> dict | None:
    sc = factory3d.load_scenario(name)
    if n > len(sc.spawns):
        return None
    sc = factory3d.load_scenario(name, n_amrs=n)
    runner = PhysicsRunner(sc, drive=drive)
    warm = np.random.default_rng(99)  # plan (and cache) the routes before timing
    for _ in range(rounds):
        runner.run_round(errands(sc, runner, warm))
    walls, raws, sims, steps_all, contacts, timeouts = [], [], [], [], 0, 0
    for rep in range(repeats):
        rng = np.random.default_rng(rep)
        runner.reset()
        logs = []
        sim = steps = 0
        t0 = time.perf_counter()
        for _ in range(rounds):
            runner.control_log = []
            res = runner.run_round(errands(sc, runner, rng))
            logs.append(runner.control_log[:-1])  # the last is the stop after the round
            sim += res.sim_time
            steps += res.steps
            contacts += int(res.robot_contacts.sum())
            timeouts += int(res.timed_out.any())
        walls.append(time.perf_counter() - t0)
        runner.control_log = None
        sims.append(sim)
        # raw: the same model replaying each round's recorded controls from the same docked
        # start, nothing else per tick (so it drives the robots the rounds drove)
        model, data, nstep = runner.model, runner.data, runner.nstep
        raw = 0.0
        for log in logs:
            runner.dock()
            t0 = time.perf_counter()
            for ctrl in log:
                data.ctrl[:] = ctrl
                mujoco.mj_step(model, data, nstep=nstep)
            raw += time.perf_counter() - t0
        raws.append(raw)
        steps_all.append(sum(len(log) for log in logs) * nstep)
    ratio = statistics.median(w / r for w, r in zip(walls, raws, strict=True))
    return {
        "rtf": statistics.median(s / w for s, w in zip(sims, walls, strict=True)),
        "rounds_per_s": statistics.median(rounds / w for w in walls),
        "raw_steps_per_s": statistics.median(st / r for st, r in zip(steps_all, raws, strict=True)),
        "raw_rtf": statistics.median(
            st * runner.model.opt.timestep / r for st, r in zip(steps_all, raws, strict=True)
        ),
        "ratio": ratio,
        "sim_per_round": statistics.median(sims) / rounds,
        "contacts_per_round": contacts / (rounds * repeats),
        "timeouts": timeouts,
        "dt": runner.model.opt.timestep,
        "hz": 1 / runner.tick,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="6,12,24")
    ap.add_argument("--plans", default="lcd_factory,lcd_factory_xl")
    ap.add_argument("--drives", default="planar,wheels")
    args = ap.parse_args()
    print(
        "| floor plan | drive | AMRs | dt / control | sim s per round | sim s / wall s | rounds/s "
        "| raw mj_step/s | raw sim s / wall s | overhead ratio | robot contacts/round | time-outs |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.plans.split(","):
        for drive in args.drives.split(","):
            for n in (int(v) for v in args.sizes.split(",")):
                m = measure(name, drive, n, args.rounds, args.repeats)
                if m is None:
                    print(
                        f"| {name} | {drive} | {n} | n/a: the plan has fewer spawn poses |"
                        + " |" * 8
                    )
                    continue
                print(
                    f"| {name} | {drive} | {n} | {m['dt'] * 1e3:g} ms / {m['hz']:g} Hz "
                    f"| {m['sim_per_round']:.0f} | {m['rtf']:.0f}x | {m['rounds_per_s']:.2f} "
                    f"| {m['raw_steps_per_s']:,.0f} | {m['raw_rtf']:.0f}x | {m['ratio']:.2f} "
                    f"| {m['contacts_per_round']:.2f} | {m['timeouts']} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()

"""The best hand rule (issue 42): a small search over the rule's named options on the tuning
seeds, then the chosen rule against the rule's defaults on final seeds (docs/learning.md, "The
best hand rule (the yardstick)"). One process, one evaluation at a time.

    python scripts/research/tune_rule.py search            # abstract, seeds 0-2, staged grid
    python scripts/research/tune_rule.py confirm OPTS...   # the top few on 50 episodes, both factories
    python scripts/research/tune_rule.py final             # configs/rule.toml vs defaults, seeds 60-64

Every row is greedy (the rule chooses one action either way), ``evaluate_policy`` on held-out
episodes of the seed, as ``tuning_protocol.task`` evaluates its references.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

from qmarl.reproduce import confidence_interval as ci

TUNING_SEEDS = (0, 1, 2)
FINAL_SEEDS = (60, 61, 62, 63, 64)
DEFAULT: dict = {}  # the rule's defaults (the yardstick of every earlier table)


def evaluate(options: dict, drive: str, seed: int, episodes: int) -> dict:
    """Mean total reward and Table IV of the rule with ``options`` on held-out episodes."""
    from qmarl.cli.common import env_factory, resolve_env
    from qmarl.config import TrainConfig
    from qmarl.run.build import build_models
    from qmarl.run.envpool import env_sizes
    from qmarl.run.evaluate import evaluate_policy

    cfg = resolve_env(
        TrainConfig(scheme="rule", env={"drive": drive}, seed=seed, model={"rule": options})
    )
    probe = env_factory(cfg)()
    actor, _, _ = build_models(cfg, env_sizes(probe))
    probe.close()
    eps = evaluate_policy(actor, env_factory(cfg), episodes, seed=seed, greedy=True)
    keys = ("total_reward", "warehouse_underflow", "warehouse_overflow", "amr_overflow")
    keys += ("amr_underflow", "precision", "processing_time")
    return {k: float(np.mean([e[k] for e in eps])) for k in keys if k in eps[0]}


def over_seeds(options: dict, drive: str, seeds, episodes: int) -> dict:
    rows = [evaluate(options, drive, s, episodes) for s in seeds]
    return {"options": options, "seeds": list(seeds), "rows": rows}


def label(options: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in options.items()) or "(defaults)"


def show(results: list[dict], title: str, base: dict | None = None) -> None:
    print(f"\n{title}")
    print("| rule | mean +- 95 % CI | per seed | minus defaults, paired |")
    print("|---|---|---|---|")
    for r in results:
        tot = [x["total_reward"] for x in r["rows"]]
        m, h = ci(tot)
        diff = ""
        if base is not None:
            d = np.subtract(tot, [x["total_reward"] for x in base["rows"]])
            dm, dh = ci(d)
            diff = f"{dm:+.1f} +- {dh:.1f}"
        seeds = ", ".join(f"{t:.1f}" for t in tot)
        print(f"| {label(r['options'])} | {m:.1f} +- {h:.1f} | {seeds} | {diff} |", flush=True)


def search(episodes: int) -> list[dict]:
    """Staged grid on the abstract factory: QC, then the quantity, then the destination gain,
    each stage on top of the best of the one before."""
    done: list[dict] = []

    def run(opts: dict) -> dict:
        r = over_seeds(opts, "abstract", TUNING_SEEDS, episodes)
        r["mean"] = float(np.mean([x["total_reward"] for x in r["rows"]]))
        done.append(r)
        print(f"{r['mean']:8.2f}  {label(opts)}", flush=True)
        return r

    base = run(DEFAULT)
    best = base
    # stage 1: quality control (precision threshold, defect mass, the fit after QC)
    for qb, qd, fit in itertools.product((0.0, 0.7, 0.9), (0.0, 0.06, 0.1, 0.15), (False, True)):
        if qb == 0.0 and qd == 0.0 and fit:
            continue
        opts = {k: v for k, v in (("qc_below", qb), ("qc_defects", qd)) if v} | (
            {"fit_after_qc": True} if fit else {}
        )
        if opts:
            r = run(opts)
            best = r if r["mean"] > best["mean"] else best
    # stage 2: the quantity (reserve, the fill-dependent reserve, the overflow guard)
    stage1 = best
    for res, fr, la in itertools.product((0.0, 0.1, 0.2), (0.0, 0.4, 0.8), (1.0, 0.7)):
        if res == fr == 0.0 and la == 1.0:
            continue
        opts = dict(stage1["options"]) | {
            k: v
            for k, v in (("reserve", res), ("fill_reserve", fr), ("large_above", la))
            if v != {"large_above": 1.0}.get(k, 0.0)
        }
        r = run(opts)
        best = r if r["mean"] > best["mean"] else best
    # stage 3: the destination gain
    stage2 = best
    for g in (5.0, 20.0):
        r = run(dict(stage2["options"]) | {"gain": g})
        best = r if r["mean"] > best["mean"] else best
    done.sort(key=lambda r: -r["mean"])
    show(
        done[:12], f"abstract, tuning seeds {TUNING_SEEDS}, {episodes} episodes each (top 12)", base
    )
    return done


def final(options: dict, seeds, episodes: int, drives) -> None:
    for drive in drives:
        t0 = time.perf_counter()
        old = over_seeds(DEFAULT, drive, seeds, episodes)
        new = over_seeds(options, drive, seeds, episodes)
        show([old, new], f"{drive}, seeds {tuple(seeds)}, {episodes} held-out episodes each", old)
        for name, r in (("defaults", old), ("chosen", new)):
            t4 = {k: np.mean([x[k] for x in r["rows"]]) for k in r["rows"][0]}
            print(f"  {name}: " + ", ".join(f"{k} {v:.1f}" for k, v in t4.items()))
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


def rule_toml_options() -> dict:
    from qmarl.config import load_config

    return dict(load_config("configs/rule.toml").model.get("rule", {}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("phase", choices=("search", "confirm", "final"))
    ap.add_argument("options", nargs="*", help="confirm: JSON option dicts")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--drives", default="abstract,planar")
    a = ap.parse_args()
    drives = a.drives.split(",")
    if a.phase == "search":
        search(a.episodes or 25)
    elif a.phase == "confirm":
        opts = [DEFAULT] + [json.loads(o) for o in a.options]
        for drive in drives:
            rs = [over_seeds(o, drive, TUNING_SEEDS, a.episodes or 50) for o in opts]
            show(rs, f"{drive}, tuning seeds {TUNING_SEEDS}, {a.episodes or 50} episodes", rs[0])
    else:
        opts = rule_toml_options()
        print(f"configs/rule.toml [model.rule]: {label(opts)}")
        final(opts, FINAL_SEEDS, a.episodes or 100, drives)


if __name__ == "__main__":
    main()

"""Train one configuration over several seeds and evaluate it on held-out episodes.

Prints one row: mean total reward with a 95 % confidence interval (Student t over the seeds'
means), greedy and sampled, and the normalised score ``(R - R_comp4) / (R_rule - R_comp4)``
when those references are given. Each run's metrics.csv and evaluation land in ``--out``.

    python scripts/research/learning_ablation.py --config configs/proposed.toml --seeds 3 \\
        --set train.entropy_coef=0 --label "no entropy bonus" --out runs/ablation/no-entropy
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from qmarl.config import apply_overrides
from qmarl.reproduce import confidence_interval as mean_ci


def one_seed(args) -> dict:
    config, sets, seed, out, eval_episodes = args
    from qmarl.runtime import configure_torch

    configure_torch()  # one thread, portable kernels: what the CLI runs
    from qmarl.cli.common import env_factory, resolve_env
    from qmarl.config import load_config
    from qmarl.learn.trainer import Trainer
    from qmarl.run.evaluate import evaluate_policy

    cfg = apply_overrides(load_config(config), sets)
    cfg.seed = seed
    cfg = resolve_env(cfg)
    t0 = time.perf_counter()
    trainer = Trainer(cfg, env_factory(cfg), out=out, log=lambda *a: None, progress=False)
    rows = trainer.train(force=True)
    wall = time.perf_counter() - t0
    res = {"seed": seed, "train_wall_s": wall, "curve": [r["total_reward"] for r in rows]}
    for mode in ("greedy", "sampled"):
        eps = evaluate_policy(
            trainer.actor, env_factory(cfg), eval_episodes, seed=seed, greedy=mode == "greedy"
        )
        res[mode] = float(np.mean([e["total_reward"] for e in eps]))
    Path(out, "evaluation.json").write_text(json.dumps(res))
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True)
    p.add_argument("--set", action="append", default=[], help="table.key=value override")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--label", default="")
    p.add_argument("--out", required=True)
    p.add_argument("--refs", default="", help="R_comp4,R_rule for the normalised score")
    args = p.parse_args(argv)
    import factory3d  # noqa: F401  (GL backend before mujoco)

    out = Path(args.out)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    tasks = [(args.config, args.set, s, str(out / f"s{s}"), args.eval_episodes) for s in seeds]
    t0 = time.perf_counter()
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(one_seed, tasks)
    else:
        results = [one_seed(t) for t in tasks]
    row = {"label": args.label or args.config, "config": args.config, "set": args.set}
    for mode in ("greedy", "sampled"):
        row[mode] = mean_ci([r[mode] for r in results])
    row["train_wall_s"] = float(np.median([r["train_wall_s"] for r in results]))
    row["wall_s"] = time.perf_counter() - t0
    row["seeds"] = results
    text = f"{row['label']:40s}"
    for mode in ("greedy", "sampled"):
        m, h = row[mode]
        text += f"  {mode} {m:8.1f} +- {h:5.1f}"
    if args.refs:
        r4, rr = (float(x) for x in args.refs.split(","))
        row["normalised"] = {m: (row[m][0] - r4) / (rr - r4) for m in ("greedy", "sampled")}
        text += "  norm " + "/".join(f"{row['normalised'][m]:.2f}" for m in ("greedy", "sampled"))
    text += f"  ({row['train_wall_s']:.0f} s/run)"
    print(text, flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(row, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

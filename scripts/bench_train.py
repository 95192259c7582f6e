"""Wall time per training episode for each scheme on the default scenario (planar drive).

Splits each episode into environment stepping, actor forwards (action selection) and the
update, and projects the time of a 1000-episode ``proposed`` run.

    python scripts/bench_train.py [--episodes 3] [--envs 1] [--workers 0]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch

import factory3d
from qmarl.config import TrainConfig
from qmarl.ctde import Trainer
from qmarl.schemes import SCHEMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--envs", type=int, default=1)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    env_fn = functools.partial(factory3d.make_env, "lcd_factory", drive="planar")
    print(
        f"per-episode wall time, {args.episodes} episodes each, K = {args.envs} env(s), {args.workers} worker(s)"
    )
    print(
        "| scheme | episode [s] | environment [s] | actor forward [ms] | update [ms] | env share |"
    )
    print("|---|---|---|---|---|---|")
    per_episode = {}
    for name in SCHEMES:
        cfg = TrainConfig(
            scheme=name, episodes=args.episodes, envs=args.envs, workers=args.workers, seed=0
        )
        trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
        t0 = time.perf_counter()
        trainer.train()
        wall = (time.perf_counter() - t0) / args.episodes
        t = {k: v / args.episodes for k, v in trainer.timing.items()}
        per_episode[name] = wall
        print(
            f"| {name} | {wall:.2f} | {t['env']:.2f} | {1e3 * t['actor']:.1f} | {1e3 * t['update']:.1f} | {100 * t['env'] / wall:.0f} % |",
            flush=True,
        )
    proj = 1000 * per_episode["proposed"]
    print(
        f"\nprojected 1000-episode proposed run: {proj / 60:.1f} min ({statistics.mean(per_episode.values()):.2f} s/episode over schemes)"
    )


if __name__ == "__main__":
    main()

"""``qmarl demo``: the README's main job on the built-in default scenario.

Trains a short ``proposed`` run with the tuned default config (``configs/proposed.toml``),
evaluates it greedy and sampled on held-out episodes beside the random walk (``comp4``) and the
hand-written ``rule``, and renders a video of the trained policy -- the whole pipeline in a few
minutes (less once the physics cache is warm).
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEMO_UPDATES = 150  # x 2 environments = 300 training episodes: the budget at which the tuned
# proposed beats the random walk over 5 seeds (docs/learning.md); its curve is still at the
# random walk's level after 50-100 episodes, so a shorter demo would show a policy that loses
SCHEMES = ("proposed", "comp4", "rule")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="train a short proposed run, compare it with comp4, render a video"
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument(
        "--updates",
        type=int,
        default=DEMO_UPDATES,
        help=f"training updates (default {DEMO_UPDATES})",
    )
    p.add_argument(
        "--eval-episodes", type=int, default=10, help="evaluation episodes per scheme (default 10)"
    )
    p.add_argument("--no-video", action="store_true", help="skip the video")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import os

    import mujoco  # (qmarl.cli.main imported factory3d first: the GL backend is chosen)
    import numpy
    import torch

    import factory3d
    import qmarl
    from qmarl.cli.common import env_factory, resolve_env
    from qmarl.cli.evaluate import LABELS, evaluate_run
    from qmarl.config import load_config
    from qmarl.ctde import Trainer
    from qmarl.errors import QmarlError

    if args.updates < 1 or args.eval_episodes < 1:
        raise QmarlError("--updates and --eval-episodes must be >= 1")
    configs = Path(__file__).resolve().parents[2] / "configs"
    if not (configs / "proposed.toml").is_file():
        raise QmarlError(f"{configs}: the demo needs the configs/ folder of a source checkout")

    print(
        f"qmarl-factory {qmarl.__version__}: mujoco {mujoco.__version__}, torch {torch.__version__}, "
        f"numpy {numpy.__version__}; GL backend {factory3d.gl_backend() or 'none'}"
    )
    out = Path(args.out)
    results = {}
    for scheme in SCHEMES:
        cfg = load_config(configs / f"{scheme}.toml")
        cfg.seed = 0
        cfg.updates = args.updates if scheme == "proposed" else 1
        # the environments in worker processes: a cold physics cache keeps every core busy
        cfg.workers = min(cfg.envs, os.cpu_count() or 1)
        cfg = resolve_env(cfg)
        print(
            f"\n== train {scheme}: {cfg.updates} update(s) x {cfg.envs} environments "
            f"on {cfg.scenario} -> {out / scheme}"
        )
        Trainer(cfg, env_factory(cfg), out=out / scheme).train(force=True)
        results[scheme] = evaluate_run(str(out / scheme), args.eval_episodes, seed=0)
    print(f"\n== held-out evaluation, {args.eval_episodes} episodes each (mean)")
    head = "".join(f" {s + ' ' + m[:6]:>16s}" for s in SCHEMES for m in ("greedy", "sampled"))
    print(f"  {'metric':42s}{head}")
    for key, label in LABELS.items():
        cells = "".join(
            f" {results[s]['by_mode'][m][key]['mean']:16.2f}"
            for s in SCHEMES
            for m in ("greedy", "sampled")
        )
        print(f"  {label:42s}{cells}")
    if not args.no_video:
        from qmarl.cli import render

        video = out / "proposed.mp4"
        print(f"\n== render 2 rounds of the trained policy -> {video}")
        ns = render.register_defaults(
            run_dir=str(out / "proposed"), out=str(video), rounds=2, sim_fps=4.0
        )
        render.run(ns)
    print(
        f"\ndone: runs, curves and checkpoints in {out}/; next: qmarl train --config configs/proposed.toml"
    )
    return 0

"""``qmarl demo``: the README's main job on the built-in default scenario.

Trains a short ``proposed`` run, evaluates it greedily against the random walk (``comp4``),
and renders a short video of the trained policy -- the whole pipeline in a few minutes.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="train a short proposed run, compare it with comp4, render a video"
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--episodes", type=int, default=10, help="training episodes (default 10)")
    p.add_argument("--eval-episodes", type=int, default=3, help="evaluation episodes per scheme")
    p.add_argument("--no-video", action="store_true", help="skip the video")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import mujoco
    import numpy
    import torch

    import factory3d  # first: it chooses the GL backend before mujoco is imported
    import qmarl
    from qmarl.cli.common import env_factory
    from qmarl.cli.evaluate import LABELS, evaluate_run
    from qmarl.config import TrainConfig
    from qmarl.ctde import Trainer

    print(
        f"qmarl-factory {qmarl.__version__}: mujoco {mujoco.__version__}, torch {torch.__version__}, "
        f"numpy {numpy.__version__}; GL backend {factory3d.gl_backend() or 'none'}"
    )
    out = Path(args.out)
    results = {}
    for scheme, episodes in (("proposed", args.episodes), ("comp4", 1)):
        cfg = TrainConfig(scheme=scheme, episodes=episodes, seed=0).validate("demo")
        print(f"\n== train {scheme} for {episodes} episode(s) on lcd_factory -> {out / scheme}")
        Trainer(cfg, env_factory(cfg), out=out / scheme).train(force=True)
        results[scheme] = evaluate_run(str(out / scheme), args.eval_episodes, seed=0)
    print(f"\n== greedy evaluation, {args.eval_episodes} episodes each (mean)")
    print(f"  {'metric':42s} {'proposed':>10s} {'comp4':>10s}")
    for key, label in LABELS.items():
        a, b = (results[s]["metrics"][key]["mean"] for s in ("proposed", "comp4"))
        print(f"  {label:42s} {a:10.2f} {b:10.2f}")
    if not args.no_video:
        from qmarl.cli import render

        video = out / "proposed.mp4"
        print(f"\n== render 2 rounds of the trained policy -> {video}")
        ns = render.register_defaults(
            run_dir=str(out / "proposed"), out=str(video), rounds=2, sim_fps=4.0
        )
        render.run(ns)
    print(
        f"\ndone: runs, curves and checkpoints in {out}/; next: qmarl train --config configs/paper.toml"
    )
    return 0

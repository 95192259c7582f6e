"""``qmarl demo``: the README's main job on the built-in default scenario.

Trains a short ``proposed`` run with the tuned default config (``configs/proposed.toml``),
evaluates it greedy and sampled on held-out episodes beside the random walk (``comp4``) and the
hand-written ``rule``, and renders a video of the trained policy -- the whole pipeline in a few
minutes (less once the physics cache is warm).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import qmarl
from qmarl.cli import render
from qmarl.cli.common import compile_physics, env_factory, resolve_env
from qmarl.cli.evaluate import LABELS, evaluate_run
from qmarl.config import default_config_path, load_config
from qmarl.errors import QmarlError

DEMO_UPDATES = 100  # x 2 environments = 200 training episodes (its teacher plays 10 more): with
# its rule prior and the teacher the tuned proposed is far above the random walk from its first
# updates (docs/learning.md), and on a fresh clone the physics of every round it meets is
# simulated the first time, so the demo's budget is what keeps it within a few minutes there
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


def _train_and_evaluate(task) -> dict:
    """A reference scheme's short run (``proposed`` is trained already), then the evaluation
    of the run greedy and sampled (quietly: several of these run at once)."""
    from qmarl.learn.trainer import Trainer  # torch: when the command runs, not for --help

    scheme, run_dir, cfg, episodes = task
    if scheme != "proposed":
        trainer = Trainer(cfg, env_factory(cfg), out=run_dir, log=lambda *a: None, progress=False)
        trainer.train(force=True)
    return evaluate_run(run_dir, episodes, seed=0, progress=False)


def run(args: argparse.Namespace) -> int:
    import multiprocessing as mp
    import os
    import time

    import mujoco  # (qmarl.cli.main imported factory3d first: the GL backend is chosen)
    import numpy
    import torch

    import factory3d
    from qmarl.learn.teacher import demonstrations
    from qmarl.learn.trainer import Trainer  # (torch, as above: when it runs, not for --help)

    if args.updates < 1 or args.eval_episodes < 1:
        raise QmarlError("--updates and --eval-episodes must be >= 1")

    print(
        f"qmarl-factory {qmarl.__version__}: mujoco {mujoco.__version__}, torch {torch.__version__}, "
        f"numpy {numpy.__version__}; GL backend {factory3d.gl_backend() or 'none'}"
    )
    out = Path(args.out)
    cores = os.cpu_count() or 1
    cfgs = {}
    for scheme in SCHEMES:
        cfg = load_config(default_config_path(scheme))  # the tuned configs/<scheme>.toml
        cfg.seed = 0
        cfg.updates = args.updates if scheme == "proposed" else 1
        # the environments in worker processes: a cold physics cache keeps every core busy
        cfg.workers = min(cfg.envs, cores) if scheme == "proposed" else 0
        cfgs[scheme] = resolve_env(cfg)
    cfg = cfgs["proposed"]
    # the references' one-update runs and their evaluations are independent of proposed's
    # training: a process of their own does them meanwhile, on the time the two lockstep
    # environment workers leave idle (each run is seeded on its own: the same numbers as one
    # after the other)
    refs = [(s, str(out / s), cfgs[s], args.eval_episodes) for s in SCHEMES if s != "proposed"]
    teacher = (
        f", after {cfg.demonstration_episodes} episodes of its teacher, the {cfg.teacher}"
        if cfg.teacher != "none"
        else ""
    )
    print(
        f"\n== train proposed: {cfg.updates} update(s) x {cfg.envs} environments "
        f"on {cfg.scenario}{teacher} -> {out / 'proposed'}; meanwhile train comp4 and rule "
        f"(1 update each) and evaluate them on {args.eval_episodes} held-out episodes"
    )
    compile_physics(cfg)  # (before the forks: every process would compile them at once)
    # the teacher's episodes first, on every core (their processes would share the cores with
    # the references'); the run reads them back from its folder
    t0 = time.perf_counter()
    if cfg.teacher != "none":
        demonstrations(cfg, env_factory(cfg), out / "proposed" / "teacher.npz", progress=True)
    teacher_s = time.perf_counter() - t0
    with mp.get_context("fork").Pool(1) as pool:
        pending = pool.map_async(_train_and_evaluate, refs)
        trainer = Trainer(cfg, env_factory(cfg), out=out / "proposed")
        trainer.train(force=True)
        trainer.timing["teacher"] += teacher_s
        print("time " + ", ".join(f"{k} {v:.1f} s" for k, v in trainer.timing.items()))
        print(f"\n== evaluate proposed on {args.eval_episodes} held-out episodes")
        results = {
            "proposed": _train_and_evaluate(
                ("proposed", str(out / "proposed"), cfg, args.eval_episodes)
            )
        }
        results |= dict(zip([r[0] for r in refs], pending.get(), strict=True))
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
        video = out / "proposed.mp4"
        print(f"\n== render a round of the trained policy -> {video}")
        ns = render.register_defaults(
            run_dir=str(out / "proposed"), out=str(video), rounds=1, sim_fps=4.0
        )
        render.run(ns)
    print(f"\ndone: runs, curves and checkpoints in {out}/; next: qmarl train --scheme proposed")
    return 0

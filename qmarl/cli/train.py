"""``qmarl train``: Algorithm 1 for one scheme on a factory scenario."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from qmarl.cli.common import (
    add_physics_cache_flag,
    compile_physics,
    env_factory,
    log_physics,
    physics_cache_kwargs,
    resolve_env,
)
from qmarl.config import TrainConfig, default_config_path, load_config
from qmarl.errors import ConfigError

FLAGS = (
    "scheme",
    "updates",
    "envs",
    "seed",
    "device",
    "grad",
    "workers",
    "backend",
    "ray_address",
    "teacher",
    "teacher_episodes",
    "teacher_workers",
)
ENV_FLAGS = ("scenario", "drive", "n_amrs", "episode_rounds")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a scheme (Algorithm 1) on a factory scenario",
        description="Train a scheme. Without --config a run gets the project's tuned settings "
        "(configs/<scheme>.toml, which extends configs/default.toml: the learning options "
        "docs/learning.md measured best); the paper's literal Algorithm 1 and Table II are "
        "--config configs/paper.toml.",
    )
    p.add_argument("--scheme", help="proposed | comp1 | comp2 | comp3 | comp4 | rule")
    p.add_argument(
        "--config",
        help="TOML file with [train], [env], [model.<scheme>] tables (default: the tuned "
        "configs/<scheme>.toml; the paper, literally: configs/paper.toml)",
    )
    p.add_argument("--scenario", help="built-in floor plan name or MJCF path (default lcd_factory)")
    p.add_argument(
        "--updates",
        type=int,
        help="training updates; each trains on one episode of every environment "
        "(training episodes = updates x envs; the learners' configs/<scheme>.toml: 500 x 2)",
    )
    p.add_argument("--episodes", type=int, help=argparse.SUPPRESS)  # renamed: refused in run()
    p.add_argument(
        "--envs", type=int, help="environments stepped in lockstep, K episodes per update"
    )
    p.add_argument("--workers", type=int, help="worker processes stepping environments (default 0)")
    p.add_argument(
        "--backend",
        help="where the workers run: local (processes here, the default) or ray (Ray actors "
        "anywhere in the cluster; same results)",
    )
    p.add_argument(
        "--ray-address",
        dest="ray_address",
        metavar="ADDR",
        help="Ray cluster of --backend ray: auto (the one `ray start` runs here) or host:port; "
        "default: a local Ray instance",
    )
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--device", help="cpu or cuda")
    p.add_argument("--grad", help="backprop or parameter_shift (quantum circuits)")
    p.add_argument(
        "--drive", help="planar, wheels or abstract (the paper's own factory, no physics)"
    )
    p.add_argument(
        "--teacher",
        help="none or planner: clone the look-ahead planner's choices first (qmarl.learn.teacher; "
        "the tuned configs' default, docs/learning.md)",
    )
    p.add_argument(
        "--teacher-episodes",
        dest="teacher_episodes",
        type=int,
        help="episodes the teacher plays before the first update (default: 5 %% of the "
        "training episodes, at least 1)",
    )
    p.add_argument(
        "--teacher-workers",
        dest="teacher_workers",
        type=int,
        help="processes playing the teacher's episodes when they are not cached (default 0: one "
        "per core; the same demonstrations either way)",
    )
    p.add_argument(
        "--teacher-cache",
        dest="teacher_cache",
        metavar="DIR|off",
        help="the teacher's demonstrations shared by every run that asks for the same ones: a "
        "folder, or off (default $QMARL_TEACHER_CACHE, else "
        "~/.cache/qmarl-factory/teacher-demos)",
    )
    p.add_argument("--n-amrs", dest="n_amrs", type=int, help="AMRs (default: the floor plan's)")
    p.add_argument("--episode-rounds", dest="episode_rounds", type=int, help="rounds per episode")
    p.add_argument("--out", default="runs/latest", help="run directory (default runs/latest)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--force", action="store_true", help="replace a run already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_physics_cache_flag(p)
    p.add_argument(
        "--no-debug-images",
        action="store_true",
        help="no PNGs of time-outs/collisions in OUT/debug",
    )
    p.add_argument(
        "--debug-replay",
        action="store_true",
        help="also draw PNGs of time-outs/collisions of rounds from the physics cache "
        "(re-simulates each such round once; default: only rounds this run simulates)",
    )
    p.set_defaults(run=run)


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """The run's config: a resumed run's own, else ``--config``, else the tuned default of the
    scheme; then the flags on top."""
    if getattr(args, "episodes", None) is not None:
        raise ConfigError(
            "--episodes was renamed --updates (each update trains on one episode of each of "
            "the --envs environments: training episodes = updates x envs)"
        )
    out = Path(args.out)
    if args.resume and (out / "config.toml").exists():
        cfg = load_config(out / "config.toml")
    elif args.config:
        cfg = load_config(args.config)
    else:
        cfg = load_config(default_config_path(args.scheme or TrainConfig.scheme))
    for k in FLAGS:
        if getattr(args, k, None) is not None:
            setattr(cfg, k, getattr(args, k))
    for k in ENV_FLAGS:
        if getattr(args, k, None) is not None:
            cfg.env = dict(cfg.env) | {k: getattr(args, k)}
    return cfg.validate("command line")


def run(args: argparse.Namespace) -> int:
    from factory3d import FactoryError
    from qmarl.learn.trainer import Trainer  # torch: when training, not for qmarl --help

    cache = physics_cache_kwargs(args)
    if args.teacher_cache is not None:  # (the variable: so that every process of it sees it)
        from qmarl.learn.teacher import CACHE_ENV  # (torch, as Trainer)

        os.environ[CACHE_ENV] = args.teacher_cache
    cfg = resolve_config(args)
    try:
        cfg = resolve_env(cfg)
    except FactoryError as exc:  # an [env] value the factory refuses: say where it came from
        resumed = Path(args.out) / "config.toml"
        where = resumed if args.resume and resumed.exists() else args.config or "command line"
        raise ConfigError(f"{where}: [env]: {exc}") from None
    extra = {} if args.no_debug_images else {"debug_dir": str(Path(args.out) / "debug")}
    if args.debug_replay and not args.no_debug_images:
        extra["debug_replay"] = True
    extra |= cache
    log_physics(not args.quiet)
    if cfg.workers or cfg.teacher != "none":  # (processes forked: compile the kernels first)
        compile_physics(cfg)
    trainer = Trainer(cfg, env_factory(cfg, **extra), out=args.out, progress=not args.quiet)
    rows = trainer.train(resume=args.resume, force=args.force)
    t = trainer.timing
    total = sum(t.values()) or 1.0
    if rows:
        last = rows[-1]
        print(
            f"done: {len(rows)} updates, {last['episodes']} training episodes in {args.out}; "
            f"last total reward {float(last['total_reward']):.2f}; "
            f"time env {t['env']:.2f} s ({100 * t['env'] / total:.0f} %), actor {t['actor']:.2f} s, "
            f"update {t['update']:.2f} s, teacher {t['teacher']:.2f} s, "
            f"cloning {t['cloning']:.2f} s"
        )
    return 130 if trainer.stopped_by else 0

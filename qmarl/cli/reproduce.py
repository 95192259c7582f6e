"""``qmarl reproduce``: the paper's Table IV and Figs. 4-6 on our factory, locally or on Ray."""

from __future__ import annotations

import argparse
import shlex
import sys

from qmarl.cli.common import env_factory
from qmarl.config import CONFIG_DIR, default_config_path, load_config
from qmarl.errors import QmarlError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="regenerate Table IV and Figs. 4-6 into a report")
    p.add_argument("--out", default="runs/reproduce", help="output folder (re-running resumes it)")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick")
    p.add_argument("--seeds", type=int, help="seeds per scheme (profile default)")
    p.add_argument("--episodes", type=int, help="training episodes per run (profile default)")
    p.add_argument("--eval-episodes", type=int, help="greedy evaluation episodes per run")
    p.add_argument("--rounds", type=int, help="rounds per episode (default: the scenario's 30)")
    p.add_argument(
        "--fig5-runs", type=int, help="runs of the robustness experiment (profile default)"
    )
    p.add_argument("--experiments", default="table4,fig4,fig5,fig6")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--ray-address", default=None, help="join an existing Ray cluster")
    p.add_argument("--workers", type=int, default=2, help="parallel runs (default 2)")
    p.add_argument("--scenario", default="lcd_factory")
    p.add_argument(
        "--drive",
        choices=["planar", "wheels", "abstract"],
        default=None,
        help="planar (default), wheels, or abstract: the paper's own factory, no physics",
    )
    p.add_argument(
        "--config",
        default="paper",
        help="paper (configs/paper.toml for every scheme: the paper's Algorithm 1 and Table II, "
        "the default), tuned (each scheme's configs/<scheme>.toml) or a TOML file",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import factory3d

    # the reproduction (torch, NumPy): loaded when it runs, not for qmarl --help
    from qmarl.reproduce import FIG5_PHASE_ROUNDS, SCHEME_ORDER, Profile, reproduce

    for key in ("seeds", "episodes", "eval_episodes", "rounds", "fig5_runs", "workers"):
        v = getattr(args, key)
        if v is not None and v < 1:
            raise QmarlError(f"--{key.replace('_', '-')} must be >= 1, got {v}")
    profile = Profile.named(
        args.profile,
        seeds=args.seeds,
        episodes=args.episodes,
        eval_episodes=args.eval_episodes,
        rounds=args.rounds,
        fig5_runs=args.fig5_runs,
        experiments=tuple(e.strip() for e in args.experiments.split(",") if e.strip()),
        backend=args.backend,
        workers=args.workers,
        ray_address=args.ray_address,
    )
    bases = _bases(args)
    if bases[SCHEME_ORDER[0]].env.get("drive") != "abstract":
        factory3d.load_scenario(args.scenario)  # fail early, with the scenario's own message
    schedule = factory3d.PrecisionSchedule.robustness(FIG5_PHASE_ROUNDS)
    results = reproduce(
        args.out,
        profile,
        env_fn=env_factory,
        fig5_options={"precision_schedule": schedule},
        base=bases,
        setting={
            "factory": args.scenario,
            "drive": bases[SCHEME_ORDER[0]].env.get("drive", "planar"),
            "config": args.config,
        },
        command="qmarl " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        versions={"factory3d": factory3d.__version__},
    )
    print(f"wrote {args.out}/report.md and results.json in {results['wall_time_s'] / 60:.1f} min")
    return 0


def _bases(args: argparse.Namespace) -> dict:
    """Each scheme's training config: ``--config`` (paper, tuned or a file) with the command
    line's scenario and drive."""
    from qmarl.reproduce import SCHEME_ORDER  # (torch, as in run: not for --help)

    out = {}
    for scheme in SCHEME_ORDER:
        if args.config == "tuned":
            path = default_config_path(scheme)
        elif args.config == "paper":
            path = CONFIG_DIR / "paper.toml"
        else:
            path = args.config
        cfg = load_config(path)
        cfg.env = (
            cfg.env | {"scenario": args.scenario} | ({"drive": args.drive} if args.drive else {})
        )
        out[scheme] = cfg.validate(str(path))
    return out

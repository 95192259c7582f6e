"""Helpers shared by CLI subcommands: the factory wiring and argument validation."""

from __future__ import annotations

import functools
import logging
import sys

from qmarl.config import TrainConfig

# the [env] values a run records (the rest -- seed, rendering, debug images -- are per call)
RECORDED_ENV = (
    "scenario",
    "drive",
    "n_amrs",
    "episode_rounds",
    "quantity_levels",
    "p_min",
    "p_max",
    "w_d",
    "w_b",
    "w_W",
    "precisions",
    "observation",
    "precision_utility",
    "balance_units",
)


def env_factory(cfg: TrainConfig, **extra):
    """A picklable zero-argument constructor of the factory environment for ``cfg.env``."""
    import factory3d

    kwargs = dict(cfg.env)
    scenario = str(kwargs.pop("scenario", "lcd_factory"))
    if kwargs.get("drive") != "abstract":  # (the abstract factory never compiles the plan)
        factory3d.load_scenario(scenario)  # fail early, with the scenario's own message
    return functools.partial(factory3d.make_env, scenario, **(kwargs | extra))


def sizes_of_env(**extra):
    """``sizes_of(cfg)``: the sizes (agents, observation, state, actions) of ``cfg``'s
    environment with ``extra`` make_env arguments, from one environment built and closed."""
    from qmarl.run.envpool import env_sizes

    def sizes_of(cfg: TrainConfig) -> list[int]:
        env = env_factory(cfg, **extra)()
        try:
            return env_sizes(env)
        finally:
            env.close()

    return sizes_of


def resolve_env(cfg: TrainConfig) -> TrainConfig:
    """Fill ``cfg.env`` with every value the environment actually uses (floor-plan defaults
    included), so the run's config.toml reproduces the run; unknown keys fail here."""
    env = env_factory(cfg)()
    try:
        c = env.config
        values = {k: getattr(c, k) for k in RECORDED_ENV}
        values |= {"n_amrs": env.n, "episode_rounds": env.horizon}
        values["precisions"] = [float(p) for p in values["precisions"]]
    finally:
        env.close()
    cfg.env = dict(cfg.env) | values
    return cfg


def compile_physics(cfg: TrainConfig) -> None:
    """Compile the fleet controller's kernels in this process, before it forks workers.

    The kernels are Numba functions compiled on their first call and cached on disk beside
    their modules; on a fresh clone that takes about 13 s per process. Worker processes forked
    at once (the teacher's, the environments', a demo's references) would each compile them
    at the same time on the same cores. One round simulated here, with the physics cache off
    so that it always drives, compiles them once and the forks inherit them (a spawned worker
    reads them from the disk cache). No result depends on it: the round is thrown away with
    its environment.
    """
    if cfg.env.get("drive") == "abstract":  # (no physics)
        return
    env = env_factory(cfg, physics_cache="off")()
    try:
        env.reset(seed=0)
        env.step(dict.fromkeys(env.agents, 0))
    finally:
        env.close()


def log_physics(show: bool) -> None:
    """Show the factory's INFO lines on stderr (each environment says at close how many of its
    rounds were simulated and how many came from the physics cache: how, never what, so they
    stay out of infos and metrics.csv)."""
    log = logging.getLogger("factory3d")
    if show and not any(isinstance(h, _Stderr) for h in log.handlers):
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)


class _Stderr(logging.StreamHandler):
    """A log handler writing to whatever ``sys.stderr`` is when a line is logged."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def add_physics_cache_flag(p) -> None:
    """``--physics-cache PATH|off`` on a subcommand's parser."""
    p.add_argument(
        "--physics-cache",
        dest="physics_cache",
        metavar="PATH|off",
        help="exact memo of physics rounds: an SQLite file, or off "
        "(default $QMARL_PHYSICS_CACHE, else ~/.cache/qmarl-factory/physics-rounds.sqlite)",
    )


def physics_cache_kwargs(args) -> dict:
    """The env kwarg for ``--physics-cache``; also exported as ``$QMARL_PHYSICS_CACHE`` so
    every environment this command and its workers build (probes included) uses it."""
    import os

    import factory3d

    value = getattr(args, "physics_cache", None)
    if value is None:
        return {}
    os.environ[factory3d.CACHE_ENV] = value
    return {"physics_cache": value}

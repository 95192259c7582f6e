"""Helpers shared by CLI subcommands: the factory wiring and argument validation."""

from __future__ import annotations

import functools

from qmarl.config import TrainConfig


def env_factory(cfg: TrainConfig, **extra):
    """A picklable zero-argument constructor of the factory environment for ``cfg``."""
    import factory3d

    factory3d.load_scenario(cfg.scenario)  # fail early, with the scenario's own message
    kwargs = {"drive": cfg.drive} | extra
    if cfg.n_amrs:
        kwargs["n_amrs"] = cfg.n_amrs
    if cfg.episode_rounds:
        kwargs["episode_rounds"] = cfg.episode_rounds
    return functools.partial(factory3d.make_env, cfg.scenario, **kwargs)

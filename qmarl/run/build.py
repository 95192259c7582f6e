"""The networks of a run: a scheme's actor, critic and target critic for an environment's sizes."""

from __future__ import annotations

import copy

import torch

from qmarl.config import TrainConfig
from qmarl.errors import ConfigError
from qmarl.models.codec import REWARD_TERMS
from qmarl.models.schemes import get_scheme

__all__ = ["build_models"]


def build_models(cfg: TrainConfig, sizes):
    """Actor, critic and target critic of ``cfg.scheme`` for environment ``sizes`` (agents,
    observation size, state size, actions); the critic is None for schemes that do not learn."""
    scheme = get_scheme(cfg.scheme)
    terms = len(REWARD_TERMS) if cfg.credit == "factors" else 1
    actor, critic = scheme.build(sizes, cfg.seed, cfg.grad, cfg.model.get(cfg.scheme, {}), terms)
    if cfg.credit == "factors" and critic is not None and getattr(actor, "factors", None) is None:
        raise ConfigError(
            f"key 'train.credit': credit = factors needs a factored actor; set "
            f'[model.{cfg.scheme}] readout = "factored"'
        )
    device = torch.device(cfg.device)
    actor = actor.to(device)
    critic = critic.to(device) if critic is not None else None
    target = copy.deepcopy(critic) if critic is not None else None
    if target is not None:
        target.requires_grad_(False)
    return actor, critic, target

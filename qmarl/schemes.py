"""The five benchmark schemes of the paper's Table III, as a registry.

| name | actor | critic | parameters (default scenario) |
|---|---|---|---|
| proposed | quantum | quantum | 54 + 54 = 108 |
| comp1 | quantum | classical on the state (hybrid A2C, Schenk et al.) | 54 + 55 = 109 |
| comp2 | classical | classical, VDN | 76 + 31 = 107 |
| comp3 | classical | classical, VDN | 20,952 + 19,993 = 40,945 |
| comp4 | random walk | none | 0 |
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import nn

from qmarl.errors import ConfigError
from qmarl.nets import (
    ClassicalActor,
    MLPCritic,
    QuantumActor,
    QuantumCritic,
    RandomActor,
    VDNCritic,
)

__all__ = ["SCHEMES", "Scheme", "get_scheme"]


@dataclass(frozen=True)
class Scheme:
    """How to build one row of Table III for given observation/state/action sizes."""

    name: str
    description: str
    paper_parameters: str
    actor: Callable[..., nn.Module]
    critic: Callable[..., nn.Module] | None
    quantum: bool

    def build(
        self, n_obs: int, n_state: int, n_actions: int, seed: int, **vqc
    ) -> tuple[nn.Module, nn.Module | None]:
        actor = self.actor(n_obs, n_actions, seed, vqc)
        critic = None if self.critic is None else self.critic(n_obs, n_state, seed, vqc)
        return actor, critic


SCHEMES: dict[str, Scheme] = {
    "proposed": Scheme(
        "proposed",
        "quantum actor + quantum centralised critic (the paper's QMARL)",
        "~110",
        lambda o, a, s, v: QuantumActor(o, a, seed=s, **v),
        lambda o, st, s, v: QuantumCritic(st, seed=s + 1, **v),
        True,
    ),
    "comp1": Scheme(
        "comp1",
        "quantum actor + classical critic (hybrid quantum-classical A2C)",
        "~110",
        lambda o, a, s, v: QuantumActor(o, a, seed=s, **v),
        lambda o, st, s, v: MLPCritic(st, [3], seed=s + 1),
        True,
    ),
    "comp2": Scheme(
        "comp2",
        "classical actor + classical VDN critic, ~110 parameters",
        "~110",
        lambda o, a, s, v: ClassicalActor(o, a, [4], seed=s),
        lambda o, st, s, v: VDNCritic(o, [3], seed=s + 1),
        False,
    ),
    "comp3": Scheme(
        "comp3",
        "classical actor + classical VDN critic, ~40K parameters",
        "~40K",
        lambda o, a, s, v: ClassicalActor(o, a, [136, 136], seed=s),
        lambda o, st, s, v: VDNCritic(o, [136, 136], seed=s + 1),
        False,
    ),
    "comp4": Scheme(
        "comp4", "random walk", "none", lambda o, a, s, v: RandomActor(o, a), None, False
    ),
}


def get_scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise ConfigError(f"unknown scheme {name!r}; choose one of {', '.join(SCHEMES)}")
    return SCHEMES[name]

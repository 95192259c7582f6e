"""The training configuration: one dataclass, a docstring per field, loadable from TOML."""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from qmarl.errors import ConfigError

__all__ = ["TrainConfig", "dump_toml", "load_config"]


@dataclass
class TrainConfig:
    """Algorithm 1's settings; defaults are the paper's Table II."""

    scheme: str = "proposed"
    """benchmark scheme: proposed, comp1, comp2, comp3 or comp4"""
    scenario: str = "lcd_factory"
    """built-in floor plan name or path to an MJCF floor plan"""
    drive: str = "planar"
    """physics drive model of the AMRs: planar or wheels"""
    n_amrs: int = 0
    """AMRs (0: the floor plan's own number)"""
    episode_rounds: int = 0
    """decision rounds per episode (0: the floor plan's, 30)"""
    episodes: int = 1000
    """training episodes (each collects one episode from every environment)"""
    envs: int = 1
    """K environments stepped in lockstep per episode"""
    workers: int = 0
    """worker processes stepping the environments (0: in this process)"""
    seed: int = 0
    """seed of every random draw of the run"""
    device: str = "cpu"
    """torch device: cpu or cuda"""
    grad: str = "backprop"
    """gradients of the quantum circuits: backprop (autograd) or parameter_shift"""
    gamma: float = 0.99
    """discount factor"""
    actor_lr: float = 1e-2
    """Adam learning rate of the actor"""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic"""
    weight_decay: float = 1e-5
    """Adam weight decay"""
    target_update: int = 10
    """episodes between copies of the critic into the target critic"""
    beta_actor: float = 3.0
    """beta_a: scale of the actor's observable before the softmax"""
    beta_critic: float = 35.0
    """beta_c: scale of the critic's observable"""
    n_rotations: int = 54
    """trainable rotations per circuit (the paper's 54 gates)"""
    checkpoint_every: int = 10
    """episodes between checkpoints"""
    normalize_advantage: bool = False
    """standardise the TD errors y_t over the batch in the actor loss (not in the paper)"""

    def validate(self, where: str = "config") -> TrainConfig:
        from qmarl.schemes import SCHEMES

        def bad(key, msg):
            raise ConfigError(f"{where}: key '{key}': {msg}")

        for f in fields(self):
            v = getattr(self, f.name)
            want = {"int": int, "float": float, "str": str, "bool": bool}[f.type]
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                setattr(self, f.name, float(v))
                v = float(v)
            if not isinstance(v, want) or (isinstance(v, bool) and want is not bool):
                bad(f.name, f"must be {'an' if want is int else 'a'} {f.type}, got {v!r}")
        if self.scheme not in SCHEMES:
            bad("scheme", f"unknown scheme {self.scheme!r}; choose one of {', '.join(SCHEMES)}")
        if self.drive not in ("planar", "wheels"):
            bad("drive", f"must be planar or wheels, got {self.drive!r}")
        if self.grad not in ("backprop", "parameter_shift"):
            bad("grad", f"must be backprop or parameter_shift, got {self.grad!r}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            bad("device", f"must be cpu or cuda, got {self.device!r}")
        for key, lo in (
            ("episodes", 1),
            ("envs", 1),
            ("target_update", 1),
            ("checkpoint_every", 1),
            ("n_rotations", 1),
        ):
            if getattr(self, key) < lo:
                bad(key, f"must be >= {lo}, got {getattr(self, key)}")
        for key in ("workers", "n_amrs", "episode_rounds", "seed"):
            if getattr(self, key) < 0:
                bad(key, f"must be >= 0, got {getattr(self, key)}")
        if not (0.0 <= self.gamma <= 1.0):
            bad("gamma", f"must be in [0, 1], got {self.gamma}")
        for key in ("actor_lr", "critic_lr"):
            v = getattr(self, key)
            if not (math.isfinite(v) and 0.0 < v <= 1.0):
                bad(key, f"must be in (0, 1], got {v}")
        for key in ("weight_decay", "beta_actor", "beta_critic"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                bad(key, f"must be a finite number >= 0, got {v}")
        return self


def load_config(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    """Read a TOML file (flat keys of :class:`TrainConfig`, or under a ``[train]`` table)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    data = data.get("train", data)
    names = {f.name for f in fields(TrainConfig)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{path}: unknown key '{key}' (known: {', '.join(sorted(names))})")
    cfg = base or TrainConfig()
    values = asdict(cfg) | data
    return TrainConfig(**values).validate(str(path))


def dump_toml(cfg: TrainConfig) -> str:
    """The config as TOML (every field, so a run directory documents itself)."""
    lines = ["# qmarl train configuration (every field; see qmarl/config.py)", "[train]"]
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        text = (
            f'"{v}"' if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else repr(v)
        )
        lines.append(f"{f.name} = {text}")
    return "\n".join(lines) + "\n"

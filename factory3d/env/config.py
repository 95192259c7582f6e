"""The factory environment's configuration: every knob of :class:`~factory3d.env.factory_env.FactoryEnv`
(defaults: the paper's Table II), checked with a one-line error naming the field."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from factory3d.env import logistics as L
from factory3d.errors import ScenarioError

__all__ = ["DRIVES", "READINGS", "FactoryConfig"]

DRIVES = ("planar", "wheels", "abstract")
# the modelling choices where the paper can be read more than one way (docs/model.md), first
# the default
READINGS = {
    "observation": ("full", "paper"),
    "precision_utility": ("shifted", "paper"),
    "balance_units": ("capacity", "kg"),
}


@dataclass
class FactoryConfig:
    """Everything that defines a factory environment (defaults: the paper's Table II)."""

    scenario: str = "lcd_factory"
    """built-in floor plan name or path to an MJCF file"""
    n_amrs: int | None = None
    """AMRs (None: the floor plan's ``n_amrs``)"""
    drive: str = "planar"
    """the round model: 'planar' (cheap physics), 'wheels' (wheel-ground contact) or
    'abstract' (the paper's own factory: one time step per round, eq. 3's delay, no MuJoCo)"""
    seed: int | None = None
    """seed of the environment's random draws (intake, outflow, precision, initial loads)"""
    quantity_levels: int = 2
    """|P|, the number of conveyed-quantity levels"""
    p_min: float = 60.0
    """smallest conveyed quantity, kg (10 LCDs)"""
    p_max: float = 180.0
    """largest conveyed quantity, kg (30 LCDs)"""
    w_d: float = 0.1
    """reward weight of the delay utility"""
    w_b: float = 1.0
    """reward weight of the AMR load-balance utility"""
    w_W: float = 10.0
    """reward weight of the warehouse load-balance utility"""
    observation: str = "full"
    """what the learner sees: 'full' (z adds the load's precision and t / T, s adds the delays,
    mean precision and t / T) or 'paper' (Table II's sizes: z = index bits, own load, warehouse
    loads; s = AMR and warehouse loads)"""
    precision_utility: str = "shifted"
    """eq. 2's reading: 'shifted' (u^q = precision - 1 <= 0, so that r <= 0) or 'paper'
    (u^q = precision, as printed)"""
    balance_units: str = "capacity"
    """eqs. 4-5's amounts: 'capacity' (over- and underflow / capacity: one full load costs 1)
    or 'kg' (the amounts themselves, as printed)"""
    episode_rounds: int | None = None
    """rounds per episode (None: the floor plan's ``episode_rounds``, 30)"""
    precisions: tuple[float, ...] = L.DEFAULT_PRECISIONS
    """precisions of the incoming goods, drawn per AMR and round"""
    render_mode: str | None = None
    """None or 'rgb_array'"""
    frame_interval: float = 0.1
    """simulated seconds between rendered frames during a round (10 fps of sim time)"""
    debug_dir: str | None = None
    """folder for debug images of time-outs, collisions and physics faults"""
    max_debug_images: int = 20
    """debug images saved at most; then collisions and time-outs are reported in infos only"""
    debug_replay: bool = False
    """re-simulate a round with a time-out or collision that comes from the physics cache, once
    per distinct round, to draw its debug image (off: only rounds this process simulates get
    one; a cached one is logged with its cause and looked up, never simulated again)"""
    physics_cache: str | None = None
    """exact memo of physics rounds (:mod:`factory3d.rounds.cache`): an SQLite file path;
    None: ``$QMARL_PHYSICS_CACHE``, else the user cache dir
    (``$XDG_CACHE_HOME/qmarl-factory/physics-rounds.sqlite``); ``"off"``: simulate every
    round and never touch the disk"""

    def validate(self) -> None:
        if self.drive not in DRIVES:
            raise ScenarioError(f"drive must be one of {', '.join(DRIVES)}, got {self.drive!r}")
        for name, choices in READINGS.items():
            if getattr(self, name) not in choices:
                raise ScenarioError(
                    f"{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}"
                )
        if not (isinstance(self.quantity_levels, int) and 1 <= self.quantity_levels <= 16):
            raise ScenarioError(
                f"quantity_levels must be an integer in [1, 16], got {self.quantity_levels!r}"
            )
        if not (0 < self.p_min <= self.p_max) or not math.isfinite(self.p_max):
            raise ScenarioError(
                f"need 0 < p_min <= p_max, got p_min={self.p_min}, p_max={self.p_max}"
            )
        for name in ("w_d", "w_b", "w_W"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ScenarioError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.episode_rounds is not None and not (
            isinstance(self.episode_rounds, int) and self.episode_rounds >= 1
        ):
            raise ScenarioError(
                f"episode_rounds must be an integer >= 1, got {self.episode_rounds!r}"
            )
        if self.render_mode not in (None, "rgb_array"):
            raise ScenarioError(
                f"render_mode must be None or 'rgb_array', got {self.render_mode!r}"
            )
        if self.physics_cache is not None and not isinstance(self.physics_cache, str | Path):
            raise ScenarioError(
                f"physics_cache must be a path, 'off' or None, got {self.physics_cache!r}"
            )
        if not all(0 < p <= 1 for p in self.precisions):
            raise ScenarioError(f"precisions must be in (0, 1], got {self.precisions}")

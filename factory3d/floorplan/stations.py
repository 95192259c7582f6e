"""What a floor plan is made of, before any parsing or planning: the AMR's footprint, the
station kinds and the :class:`Station` dataclass, and the scenario constants a floor plan may
set in ``<custom>`` (with their ranges). Every other floor-plan module builds on this one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AMR_HALF",
    "AMR_RADIUS",
    "APPROACH",
    "CONSTANTS",
    "KEEPOUT",
    "LANE_HALF",
    "MAX_EXTENT",
    "STATION_KINDS",
    "Station",
]

AMR_HALF = (0.45, 0.3)
AMR_RADIUS = math.hypot(*AMR_HALF)  # circumscribed radius of the 0.9 m x 0.6 m footprint
APPROACH = 1.3  # m, straight drive-through segment before and after a station
KEEPOUT = AMR_HALF[1] + AMR_RADIUS + 0.12  # m, a docked AMR's half-width, a passing one, margin
LANE_HALF = 0.2  # m either side of a station along its direction: the keep-out's segment
MAX_EXTENT = 1000.0  # m, larger sizes are rejected as nonsense

# key: (default, minimum, maximum, integer?, description)
CONSTANTS: dict[str, tuple[float, float, float, bool, str]] = {
    "n_amrs": (6, 1, 256, True, "AMRs in the factory (at most the number of spawn poses)"),
    "warehouse_capacity": (2000, 1e-9, 1e9, False, "default warehouse capacity c^W_max, kg"),
    "amr_capacity": (500, 1e-9, 1e9, False, "AMR load capacity c^A_max, kg"),
    "lcd_weight": (6, 1e-9, 1e6, False, "weight of one LCD panel, kg"),
    "b_max": (200, 0, 1e9, False, "b_max of the intake b ~ U(0, w_load b_max), kg per round"),
    "w_load": (1, 0, 1e3, False, "w_load of the intake b ~ U(0, w_load b_max)"),
    "outflow_mean": (300, 0, 1e9, False, "mean warehouse outflow to downstream, kg per round"),
    "outflow_std": (50, 0, 1e9, False, "std of the warehouse outflow (normal, clipped at 0)"),
    "tau_qual": (3, 0, 1e3, False, "tau_qual, delay of a quality-control request, rounds"),
    "round_minutes": (1, 1e-9, 1e6, False, "minutes of processing time per round"),
    "episode_rounds": (30, 1, 1e6, True, "rounds (decision steps) per episode"),
    "dwell_dock": (3, 0, 600, False, "seconds an AMR stops at a warehouse dock or bay"),
    "dwell_qc": (4, 0, 600, False, "seconds an AMR stops at the QC bay and defect point"),
    "round_timeout": (600, 1, 1e6, False, "simulated seconds before a round times out"),
    "queue_cap": (
        0,
        0,
        256,
        True,
        "robots bound for one shared station on a robot's arrival; more wait in their bays (0: any)",
    ),
}
# station kind: (what it is, an example of its <site> name)
STATION_KINDS: dict[str, tuple[str, str]] = {
    "pickup": ("pick-up dock", "pickup"),
    "warehouse": ("warehouse dock", "warehouse:W1"),
    "qc": ("quality-control bay", "qc"),
    "defect": ("defect collection point", "defect"),
    "spawn": ("AMR spawn pose", "spawn:0"),
}


@dataclass(frozen=True)
class Station:
    """A place AMRs stop at: position, drive-through heading, kind and (warehouses) capacity."""

    name: str
    kind: str  # a key of STATION_KINDS
    pos: np.ndarray
    yaw: float
    radius: float
    capacity: float = 0.0

    @property
    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.yaw), math.sin(self.yaw)])

    @property
    def entry(self) -> np.ndarray:
        """Where the straight drive-in to the station begins (behind it)."""
        return self.pos - APPROACH * self.direction

    @property
    def exit(self) -> np.ndarray:
        """Where the straight drive-out of the station ends (ahead of it)."""
        return self.pos + APPROACH * self.direction

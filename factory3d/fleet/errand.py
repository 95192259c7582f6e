"""The fleet controller's interface: an :class:`Errand` per AMR (its :class:`Stop` s in order)
goes into a round, a :class:`RoundResult` (travel times, distances, waits, contacts,
time-outs, docking orders) comes out. Plain data, shared by the controller
(:mod:`factory3d.fleet.controller`), the physics runner and the round cache
(:mod:`factory3d.rounds`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factory3d.floorplan.stations import Station

__all__ = ["Errand", "RoundResult", "Stop", "has_events"]


@dataclass
class Stop:
    """One station of an errand and how long the AMR stays there (seconds)."""

    station: Station
    dwell: float


@dataclass
class Errand:
    """The stations one AMR visits this round, in order (the last is usually its home bay)."""

    stops: list[Stop]


@dataclass
class RoundResult:
    """What the physics measured for one round, one entry per AMR."""

    travel_time: np.ndarray  # s from round start until the AMR finished its errand
    distance: np.ndarray  # m driven
    wait_time: np.ndarray  # s spent queued at docks or yielding
    robot_contacts: np.ndarray  # robot-robot contact onsets
    obstacle_contacts: np.ndarray  # robot-obstacle contact onsets
    timed_out: np.ndarray  # bool
    sim_time: float  # s simulated this round
    steps: int  # physics steps taken
    timeout_cause: str = ""
    stop_order: dict[str, list[int]] = field(default_factory=dict)  # station -> docking order
    queue_order: dict[str, list[int]] = field(default_factory=dict)  # station -> joining order


def has_events(result: RoundResult) -> bool:
    """Whether the round called ``event_callback`` (a robot-robot contact or a time-out)."""
    return bool(result.robot_contacts.any() or result.timed_out.any())

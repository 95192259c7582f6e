"""The last way out of a jam: a short manoeuvre that opens the gap between stuck robots.

Detours and back-offs (:mod:`factory3d.fleet.detours`, :mod:`factory3d.fleet.traffic`) need a
robot that can turn into a new path or reverse along its own axis when asked. Two robots that
meet at an angle, nose to flank a few centimetres apart, may do neither: pure pursuit turns
both in place towards their paths, which swings a corner into the other, so the safety
envelope brakes both, tick after tick, and the pair stands until the round's time-out (four
of the default plan's 4,096 joint errands did).

:func:`escape_command` finds the way out the envelope allows: it tries a small set of slow
unicycle commands (reversing or creeping forward, each straight or turning either way, and
turning in place), predicts each for ``HORIZON`` seconds with the other robots standing still,
keeps those whose footprint stays clear of the floor plan's obstacles and never comes nearer
any other robot than it is now, and returns the one that ends furthest from the others (the
separating direction, whatever the robot's own axis). The controller drives it for a moment
while the robots near it hold, then the ordinary rules (a detour first) take over again.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.fleet.safety import MARGIN, footprint_gap
from factory3d.floorplan.planner import OccupancyGrid
from factory3d.floorplan.stations import AMR_HALF
from factory3d.numerics import unit

__all__ = ["ESCAPE_SPEED", "HORIZON", "escape_command"]

ESCAPE_SPEED = 0.25  # m/s of an escape manoeuvre (the back-off speed)
ESCAPE_TURN = 0.6  # rad/s of its turning candidates
HORIZON = 1.5  # s an escape manoeuvre is predicted (and driven) for
SAMPLES = 6  # predicted instants over the horizon
WALL_CLEAR = 0.15  # m the footprint's outline keeps from obstacles (the grid's clearance is
# exact to about a cell, 0.1 m)
GAIN = 0.05  # m: an escape must open the smallest gap by at least this
NEARBY = 3.0  # m: robots further away do not constrain an escape

CANDIDATES = tuple(
    (s * ESCAPE_SPEED, w * ESCAPE_TURN) for s in (-1.0, 1.0) for w in (0.0, -1.0, 1.0)
) + ((0.0, -ESCAPE_TURN), (0.0, ESCAPE_TURN))
"""``(v, omega)`` tried, in this order (a tie keeps the first: reversing straight)"""

# the outline of the grown footprint in the robot's frame: corners and edge midpoints
_HX, _HY = AMR_HALF[0] + MARGIN, AMR_HALF[1] + MARGIN
_OUTLINE = np.array([complex(x * _HX, y * _HY) for x in (-1, 0, 1) for y in (-1, 0, 1)])[
    [0, 1, 2, 3, 5, 6, 7, 8]
]


def _pose(z: complex, yaw: float, v: float, w: float, t: float) -> tuple[complex, float]:
    """The unicycle's pose after driving ``(v, w)`` for ``t`` seconds from ``(z, yaw)``."""
    if abs(w) < 1e-9:
        return z + v * t * complex(math.cos(yaw), math.sin(yaw)), yaw
    end = yaw + w * t
    r = v / w
    return z + r * complex(math.sin(end) - math.sin(yaw), math.cos(yaw) - math.cos(end)), end


def _smallest_gap(z: complex, h: complex, zs: np.ndarray, hs: np.ndarray) -> float:
    return min(
        (footprint_gap(z, h, zj, hj, _HX, _HY) for zj, hj in zip(zs, hs, strict=True)),
        default=math.inf,
    )


def escape_command(
    grid: OccupancyGrid, k: int, z: np.ndarray, yaw: np.ndarray
) -> tuple[float, float] | None:
    """``(v, omega)`` that takes robot k furthest from the robots near it within ``HORIZON``
    (the others standing still), never nearer any of them than now and clear of obstacles;
    None if no candidate opens the smallest gap by ``GAIN``."""
    near = np.flatnonzero((np.abs(z - z[k]) < NEARBY) & (np.arange(z.size) != k))
    if not len(near):
        return None
    zs, hs = z[near], unit(yaw[near])
    now = _smallest_gap(z[k], complex(math.cos(yaw[k]), math.sin(yaw[k])), zs, hs)
    best, best_gap = None, now + GAIN
    for v, w in CANDIDATES:
        end_gap, ok = math.inf, True
        for s in range(1, SAMPLES + 1):
            pz, pyaw = _pose(z[k], float(yaw[k]), v, w, HORIZON * s / SAMPLES)
            ph = complex(math.cos(pyaw), math.sin(pyaw))
            gap = _smallest_gap(pz, ph, zs, hs)
            outline = pz + _OUTLINE * ph
            walls = grid.clearance_at(np.column_stack([outline.real, outline.imag]))
            if gap < now - 1e-3 or walls.min() < WALL_CLEAR:
                ok = False
                break
            end_gap = gap
        if ok and end_gap > best_gap:
            best, best_gap = (v, w), end_gap
    return best

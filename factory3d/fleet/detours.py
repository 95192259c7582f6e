"""Planned way-outs of a jam: a detour around the robots that stand on a robot's path.

Yielding (:mod:`factory3d.fleet.traffic`) is reactive: robots stop for each other, and a cycle
of robots waiting for each other is broken by one of them reversing for a moment. In open
floor that can livelock: the robot that backed off drives straight back into the same jam.
A fleet manager replans instead (as Open-RMF's negotiation proposes alternative routes, and
as prioritised planners replan a robot around the reserved space of the others): the jammed
robot gets a new path around every robot near it, rejoining its own path beyond them.

:func:`detour` plans it on the floor plan's grid (:meth:`RoutePlanner.path_around`), with the
cells within ``CLEAR`` of another robot's centre blocked (never more than the robot is away
from it now: it may always move away, and never closer), from the robot's position to the first point of
its path clear of them all. Where no such path exists (a one-lane aisle, a robot standing at
the station itself), it returns None and the reactive rules go on. :func:`way_out` plans the
same way a new route for a robot that back-offs pushed into a bay's lane, off the routes'
network, around the robots near it into its station.
"""

from __future__ import annotations

import numpy as np

from factory3d.fleet.kinematics import speed_profile
from factory3d.floorplan.planner import START_REACH, RoutePlanner
from factory3d.floorplan.stations import AMR_RADIUS, Station

__all__ = ["CLEAR", "detour", "off_lane_speeds", "way_out"]

CLEAR = 2 * AMR_RADIUS + 0.2  # m between centres that a detour keeps from every other robot
REJOIN_MARGIN = 0.4  # m further clear than CLEAR where the detour rejoins the path
REACH = 15.0  # m of path ahead searched for the robots in the way
NEARBY = 10.0  # m: robots further away are not obstacles of the detour
LONGEST = 3.0  # a detour may be this many times the path it replaces (plus SLACK)
SLACK = 8.0  # m
SMOOTH = 7  # points of the moving average that rounds the detour's corners
KEEP_OFF = 0.7  # m of clearance from obstacles a detour keeps where it can
TIGHT = 0.8  # m of clearance below which a path off the planned lanes is driven ...
TIGHT_SPEED = 0.5  # m/s ... at most this fast


def detour(
    planner: RoutePlanner, here: complex, path: np.ndarray, others: np.ndarray
) -> np.ndarray | None:
    """A new path (k, 2) from ``here`` to the end of ``path`` (the rest of the robot's leg,
    complex points from its progress point on) that keeps ``CLEAR`` from the robots at
    ``others`` (complex), or None if none of them is in the way or no detour exists."""
    if not len(others) or len(path) < 2:
        return None
    others = others[np.abs(others - here) < NEARBY]
    if not len(others):
        return None
    seg = np.abs(np.diff(path))
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    ahead = arc <= REACH
    gap = np.abs(path[:, None] - others[None, :]).min(axis=1)
    in_way = np.flatnonzero((gap < CLEAR) & ahead)
    if not len(in_way) or in_way[-1] == len(path) - 1:
        return None  # nobody on the path, or somebody at its end: no detour helps
    clear = np.flatnonzero(gap[in_way[-1] :] >= CLEAR + REJOIN_MARGIN)
    if not len(clear):
        return None
    rejoin = in_way[-1] + int(clear[0])
    blocked = _blocked(planner, here, others, path[rejoin])
    target = np.array([path[rejoin].real, path[rejoin].imag])
    start = np.array([here.real, here.imag])
    budget = LONGEST * arc[rejoin] + SLACK
    cost = 1.0 + 3.0  # the planner's step cost is at most this per metre
    way = planner.path_around(start, target, blocked, limit=cost * budget)
    if way is None:
        return None
    if np.linalg.norm(np.diff(way, axis=0), axis=1).sum() > budget:
        return None
    rest = np.column_stack([path[rejoin + 1 :].real, path[rejoin + 1 :].imag])
    pts = planner.resample(np.vstack([way, rest]))  # evenly spaced: the look-ahead counts points
    # corners rounded except at the start, along the leg's untouched end (its station
    # segments) and wherever rounding would leave the drivable cells clear of the others
    return planner.round_corners(
        pts,
        SMOOTH,
        keep_start=0.3,
        keep_end=arc[-1] - arc[rejoin],
        free=planner.drivable & ~blocked,
    )


def way_out(
    planner: RoutePlanner, here: complex, station: Station, others: np.ndarray
) -> np.ndarray | None:
    """A path (k, 2) from ``here``, a cell off the routes' network (a bay's lane, where back-offs
    pushed a robot), into ``station`` that keeps ``CLEAR`` from the robots at ``others`` (the
    cells near them blocked as for a detour) and leaves from the nearest usable cell within
    ``START_REACH``; None if there is none (a robot waiting at the station's entry, say)."""
    start = np.array([here.real, here.imag])
    entry = complex(*station.entry)
    blocked = _blocked(planner, here, others[np.abs(others - here) < NEARBY], entry)
    way = planner.path_around(start, station.entry, blocked, limit=np.inf)
    if way is None:
        return None
    return planner.drive_path(np.vstack([way, [station.pos]]))


def _blocked(
    planner: RoutePlanner, here: complex, others: np.ndarray, rejoin: complex
) -> np.ndarray:
    """Cells within ``CLEAR`` of another robot (within the distance it is now, for one
    already closer than that), and the cells closer than ``KEEP_OFF`` to an obstacle except
    within ``START_REACH`` of the robot and of the point where it rejoins its path (a detour
    keeps that margin where it can: it may lead through gaps the routes keep out of)."""
    g = planner.grid
    blocked = g.clearance < KEEP_OFF
    m = int(np.ceil(START_REACH / g.res))
    for p in (here, rejoin):
        j, i = g.cell((p.real, p.imag))
        blocked[max(0, j - m) : j + m + 1, max(0, i - m) : i + m + 1] = False
    for z in others:
        r = min(CLEAR, abs(z - here))
        if r <= 0:
            continue
        j, i = g.cell((z.real, z.imag))
        m = int(np.ceil(r / g.res)) + 1
        j0, j1, i0, i1 = max(0, j - m), min(g.ny, j + m + 1), max(0, i - m), min(g.nx, i + m + 1)
        ys = g.y0 + (np.arange(j0, j1) + 0.5) * g.res
        xs = g.x0 + (np.arange(i0, i1) + 0.5) * g.res
        d2 = (xs[None, :] - z.real) ** 2 + (ys[:, None] - z.imag) ** 2
        blocked[j0:j1, i0:i1] |= d2 < r * r
    return blocked


def off_lane_speeds(planner: RoutePlanner, pts: np.ndarray) -> np.ndarray:
    """The speed profile (:func:`speed_profile`) of a path off the planned lanes (a detour, a
    new route from where a robot stands), at most ``TIGHT_SPEED`` where it passes closer than
    ``TIGHT`` to an obstacle: such a path may squeeze through a gap the routes keep out of,
    where tracking at cruise speed would swing a corner into the obstacle."""
    v = speed_profile(pts)
    tight = planner.grid.clearance_at(pts) < TIGHT
    return np.where(tight, np.minimum(v, TIGHT_SPEED), v)

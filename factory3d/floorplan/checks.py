"""Geometry checks of a parsed floor plan: stations on the floor, clear of obstacles, with
drive-through lanes, parked AMRs apart, and every station reachable and left again.

Every problem raises :class:`ScenarioError` naming the file and the ``<site>``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.planner import RoutePlanner
from factory3d.floorplan.stations import AMR_HALF, AMR_RADIUS, APPROACH, Station

__all__ = ["FloorPlan", "one_lane_stretches", "validate_geometry"]


class FloorPlan(Protocol):
    """What the checks read of a :class:`~factory3d.floorplan.scenario.Scenario`."""

    stations: list[Station]
    spawns: list[Station]
    planner: RoutePlanner


SPAWN_GAP = 2 * AMR_HALF[1] + 0.3  # m between spawn poses: two parked AMRs side by side
# m beside a route where another AMR's centre must fit to pass one standing on it: the two
# footprints' circumscribed radii and a margin (the fleet controller's detour clearance)
PASS_OFFSET = 2 * AMR_RADIUS + 0.2
STATION_LANE = APPROACH + 0.5  # m at both ends of a leg that are a station's own lane


def validate_geometry(s: FloorPlan, where: str) -> None:
    """Raise :class:`ScenarioError` for the first station the AMRs cannot use."""
    for st in s.stations:
        _check_station(s, st, where)
    _check_spawns(s.spawns, where)
    _check_reachable(s, where)


def _label(st: Station) -> str:
    return f"<site name='{'warehouse:' if st.kind == 'warehouse' else ''}{st.name}'>"


def _check_station(s: FloorPlan, st: Station, where: str) -> None:
    grid = s.planner.grid
    label = _label(st)
    for what, p in (("position", st.pos), ("entry", st.entry), ("exit", st.exit)):
        if not grid.inside(p):
            raise ScenarioError(
                f"{where}: {label}: {what} {np.round(p, 2).tolist()} is off the floor"
            )
    checks = [("position", st.pos)]
    if st.kind != "pickup":
        checks += [("entry", st.entry), ("exit", st.exit)]
    for what, p in checks:
        if grid.clearance_at(np.asarray([p]))[0] <= grid.inflation:
            raise ScenarioError(
                f"{where}: {label}: station {what} {np.round(p, 2).tolist()} is inside or "
                f"touching {grid.blocker(p)} (an AMR needs {grid.inflation:.2f} m clearance)"
            )
    if st.kind != "pickup" and not grid.segment_clear(st.entry, st.exit, grid.inflation + 1e-9):
        raise ScenarioError(
            f"{where}: {label}: the drive-through lane along the site's x axis is blocked "
            f"near {grid.blocker(st.pos)}"
        )


def _check_spawns(spawns: list[Station], where: str) -> None:
    for a_i, a in enumerate(spawns):
        for b in spawns[a_i + 1 :]:
            d = math.dist(a.pos, b.pos)  # (no BLAS: the same verdict on every CPU)
            if d < SPAWN_GAP:
                raise ScenarioError(
                    f"{where}: <site name='{b.name}'>: overlaps <site name='{a.name}'> "
                    f"({d:.2f} m apart; parked AMRs need {SPAWN_GAP:.1f} m)"
                )


def _check_reachable(s: FloorPlan, where: str) -> None:
    planner = s.planner
    origin = s.spawns[0]
    for st in s.stations:
        if st.kind == "pickup":
            continue  # its loading bays are the spawn poses, checked like every station
        if st is not origin and not planner.reachable(origin.exit, st.entry):
            raise ScenarioError(
                f"{where}: {_label(st)}: unreachable: no drivable path from {origin.name} "
                f"(aisles must be wider than {2 * planner.grid.inflation:.2f} m)"
            )
        if not planner.reachable(st.exit, origin.entry):
            raise ScenarioError(
                f"{where}: station {st.name!r}: no drivable path back from its exit"
            )


def one_lane_stretches(s: FloorPlan, legs: list[tuple[Station, Station, np.ndarray]]) -> list[str]:
    """Warnings for the stretches of the AMRs' routes too narrow for one AMR to pass another
    that stands on the route: nowhere ``PASS_OFFSET`` to either side of the route is drivable,
    over more than an AMR's length, outside the stations' own drive-through lanes. Two AMRs
    that meet head-on there can resolve the jam only by one of them reversing out (the fleet
    controller's detours need the room), and a queue that backs up into one blocks everybody
    behind it. ``legs``: (from, to, path (k, 2)) of every route the fleet drives."""
    planner = s.planner
    grid = planner.grid
    found: dict[tuple[int, int], list] = {}
    for a, b, path in legs:
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        tangent = np.gradient(path, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        side = [path + sgn * PASS_OFFSET * normal for sgn in (1.0, -1.0)]
        passable = np.zeros(len(path), dtype=bool)
        for pts in side:
            inside = (
                (pts[:, 0] >= grid.x0)
                & (pts[:, 0] <= grid.x0 + grid.nx * grid.res)
                & (pts[:, 1] >= grid.y0)
                & (pts[:, 1] <= grid.y0 + grid.ny * grid.res)
            )
            passable |= inside & planner.drivable[grid.cells(pts)]
        lanes = (arc < STATION_LANE) | (arc > arc[-1] - STATION_LANE)
        narrow = ~passable & ~lanes
        for start, end in _runs(narrow):
            if arc[end] - arc[start] < 2 * AMR_HALF[0]:
                continue
            mid = path[(start + end) // 2]
            key = (int(round(mid[0])), int(round(mid[1])))
            entry = found.setdefault(key, [arc[end] - arc[start], mid, []])
            entry[0] = max(entry[0], arc[end] - arc[start])
            entry[2].append(f"{a.name} -> {b.name}")
    return [
        f"one-lane stretch of {length:.1f} m at ({mid[0]:.1f}, {mid[1]:.1f}) on "
        f"{len(routes)} route(s) ({', '.join(routes[:3])}{', ...' if len(routes) > 3 else ''}): "
        "an AMR cannot pass another there; a jam resolves only by reversing"
        for length, mid, routes in found.values()
    ]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) indices of the runs of True in a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1, strict=True))

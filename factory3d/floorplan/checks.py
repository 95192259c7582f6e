"""Geometry checks of a parsed floor plan: stations on the floor, clear of obstacles, with
drive-through lanes, parked AMRs apart, and every station reachable and left again.

Every problem raises :class:`ScenarioError` naming the file and the ``<site>``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.planner import RoutePlanner
from factory3d.floorplan.stations import AMR_HALF, Station

__all__ = ["FloorPlan", "validate_geometry"]


class FloorPlan(Protocol):
    """What the checks read of a :class:`~factory3d.floorplan.scenario.Scenario`."""

    stations: list[Station]
    spawns: list[Station]
    planner: RoutePlanner


SPAWN_GAP = 2 * AMR_HALF[1] + 0.3  # m between spawn poses: two parked AMRs side by side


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
            d = float(np.linalg.norm(a.pos - b.pos))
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

"""Factory scenarios authored as MJCF floor plans (convention: docs/scenarios.md).

A floor plan is an ordinary MuJoCo MJCF file. Stations are ``<site>`` elements, named:

* ``pickup`` -- the pick-up dock where process output is loaded (exactly one);
* ``warehouse:<name>`` -- an unloading dock of warehouse ``<name>`` (one or more);
* ``qc`` -- the quality-control bay; ``defect`` -- the defect collection point (one each);
* ``spawn:<k>`` -- AMR spawn/parking poses, which are also the pick-up dock's loading bays.

A station's x axis (its orientation) is its drive-through direction: AMRs enter from behind
and leave ahead. Static obstacles are the collidable geoms that do not move (world-body geoms
or geoms of joint-less bodies), except the floor plane. Scenario constants and per-warehouse
capacities are ``<numeric>`` fields of ``<custom>``: ``capacity:<name>`` and the keys of
:data:`CONSTANTS`. Every problem raises :class:`ScenarioError` naming the file and element.

This module holds the data (:class:`Scenario`, :class:`Station`, the constants); reading the
MJCF is :mod:`factory3d.floorplan.parse`, the geometry checks :mod:`factory3d.floorplan.checks`,
and the paths AMRs drive come from the planner (:meth:`RoutePlanner.drive_path`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.checks import one_lane_stretches, validate_geometry
from factory3d.floorplan.parse import parse_mjcf
from factory3d.floorplan.planner import Footprint, OccupancyGrid, RoutePlanner
from factory3d.floorplan.stations import (
    AMR_HALF,
    AMR_RADIUS,
    CONSTANTS,
    KEEPOUT,
    LANE_HALF,
    Station,
)

__all__ = [
    "AMR_HALF",
    "AMR_RADIUS",
    "ASSETS",
    "BUILTIN",
    "CONSTANTS",
    "Scenario",
    "Station",
    "builtin_path",
]

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "mjcf"
BUILTIN: dict[str, str] = {"lcd_factory": "lcd_factory.xml", "lcd_factory_xl": "lcd_factory_xl.xml"}
_PARSED: dict[tuple, Scenario] = {}  # parsed floor plans of this process (Scenario.from_mjcf)


@dataclass
class Scenario:
    """A validated floor plan: stations, obstacles, constants and the route planner."""

    path: Path
    name: str
    pickup: Station
    warehouses: list[Station]
    qc: Station
    defect: Station
    spawns: list[Station]
    constants: dict[str, float]
    bounds: tuple[float, float, float, float]
    footprints: list[Footprint]
    obstacle_names: list[str] = field(default_factory=list)
    _planner: RoutePlanner | None = field(default=None, repr=False)

    # -- loading ------------------------------------------------------------------------------
    @classmethod
    def from_mjcf(cls, path: str | Path, n_amrs: int | None = None, validate: bool = True):
        """Parse and validate a floor plan; ``n_amrs`` overrides the file's ``n_amrs``.

        A process parses each file once: the result (with its route planner, built on first
        use) is shared by every later call for the same file contents and arguments (a
        Scenario is never changed after parsing)."""
        path = Path(path)
        try:
            st = path.stat()
        except OSError:
            return cls._parse(path, n_amrs, validate)  # which says what is wrong
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size, n_amrs, validate)
        if key not in _PARSED:
            _PARSED[key] = cls._parse(path, n_amrs, validate)
        return _PARSED[key]

    @classmethod
    def _parse(cls, path: Path, n_amrs: int | None, validate: bool) -> Scenario:
        scenario = cls(**parse_mjcf(path, n_amrs))
        if validate:
            validate_geometry(scenario, str(path))
        return scenario

    @classmethod
    def builtin(cls, name: str = "lcd_factory", **kw) -> Scenario:
        return cls.from_mjcf(builtin_path(name), **kw)

    # -- derived ------------------------------------------------------------------------------
    @property
    def n_amrs(self) -> int:
        return int(self.constants["n_amrs"])

    @property
    def n_warehouses(self) -> int:
        return len(self.warehouses)

    @property
    def stations(self) -> list[Station]:
        return [self.pickup, *self.warehouses, self.qc, self.defect, *self.spawns]

    @property
    def planner(self) -> RoutePlanner:
        if self._planner is None:
            grid = OccupancyGrid(self.bounds, self.footprints, AMR_RADIUS)
            keepout = [
                (st.pos - LANE_HALF * st.direction, st.pos + LANE_HALF * st.direction, KEEPOUT)
                for st in self.stations
                if st.kind != "pickup"
            ]
            self._planner = RoutePlanner(grid, keepout=keepout)
        return self._planner

    def leg(self, a: Station | np.ndarray, b: Station) -> np.ndarray:
        """Drivable path from station ``a`` (leaving ahead) into station ``b`` (entering behind)."""
        start = [a.pos, a.exit] if isinstance(a, Station) else [np.asarray(a)]
        mid = self.planner.route(start[-1], b.entry)
        if mid is None:
            where = a.name if isinstance(a, Station) else f"point {np.round(a, 2).tolist()}"
            raise ScenarioError(f"{self.path}: no drivable path from {where} to station {b.name!r}")
        pts = np.vstack([start[:-1], mid, [b.pos]]) if len(start) > 1 else np.vstack([mid, [b.pos]])
        return self.planner.drive_path(pts)

    def errand_legs(self) -> list[tuple[Station, Station]]:
        """Every leg an errand drives (bay -> [QC bay -> defect point] -> warehouse -> bay),
        for the first ``n_amrs`` bays."""
        legs = [(self.qc, self.defect)]
        for home in self.spawns[: self.n_amrs]:
            legs.append((home, self.qc))
            for w in self.warehouses:
                legs += [(home, w), (w, home)]
        legs += [(self.defect, w) for w in self.warehouses]
        return legs

    def jam_warnings(self) -> list[str]:
        """What can be told from the plan alone about jams the fleet cannot resolve: the
        one-lane stretches of its routes (:func:`~factory3d.floorplan.checks.one_lane_stretches`)."""
        return one_lane_stretches(self, [(a, b, self.leg(a, b)) for a, b in self.errand_legs()])

    def summary(self) -> dict:
        return {
            "file": str(self.path),
            "stations": {s.name: [round(float(v), 2) for v in s.pos] for s in self.stations},
            "capacities": {w.name: w.capacity for w in self.warehouses},
            "n_amrs": self.n_amrs,
            "spawn_poses": len(self.spawns),
            "obstacles": len(self.footprints),
            "floor": [round(b, 2) for b in self.bounds],
        }


def builtin_path(name: str) -> Path:
    """Path of a built-in floor plan by name."""
    if name not in BUILTIN:
        raise ScenarioError(f"unknown scenario {name!r}; built-in: {', '.join(BUILTIN)}")
    return ASSETS / BUILTIN[name]

"""A floor plan's numbers without its geometry: what the paper's own (abstract) factory needs.

The abstract factory (``drive = "abstract"``, docs/model.md) has no routes, robots or physics:
only the number of AMRs, the warehouses with their capacities and the scenario constants (load
model, ``tau_qual``, episode length). :class:`FactoryNumbers` reads them from the same MJCF
file as :class:`~factory3d.floorplan.scenario.Scenario`, as plain XML (``<include>`` files
followed): no MuJoCo model is compiled, so an abstract environment starts in milliseconds and
never imports MuJoCo. The checks are the parser's own (:func:`read_constants`), with the same
one-line errors.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.parse import capacity, check_n_amrs, read_constants
from factory3d.floorplan.scenario import BUILTIN, builtin_path
from factory3d.floorplan.stations import Station

__all__ = ["FactoryNumbers"]

_JOINTS = ("joint", "freejoint")


@dataclass(frozen=True)
class FactoryNumbers:
    """The AMR count, warehouses (name and capacity; no position) and constants of a plan."""

    path: Path
    name: str
    warehouses: list[Station]
    constants: dict[str, float]

    @property
    def n_amrs(self) -> int:
        return int(self.constants["n_amrs"])

    @property
    def n_warehouses(self) -> int:
        return len(self.warehouses)

    @classmethod
    def load(cls, scenario: str, n_amrs: int | None = None) -> FactoryNumbers:
        """A built-in plan by name (``lcd_factory``) or an MJCF file by path."""
        path = builtin_path(scenario) if scenario in BUILTIN else Path(scenario)
        return cls.from_mjcf(path, n_amrs)

    @classmethod
    def from_mjcf(cls, path: str | Path, n_amrs: int | None = None) -> FactoryNumbers:
        path, where = Path(path), str(path)
        numerics, warehouses, spawns = [], [], 0
        for elem, moving in _elements(path, where):
            name = elem.get("name", "")
            if elem.tag == "numeric":
                numerics.append((name, _floats(elem.get("data", ""), where, name)))
            elif elem.tag == "site" and not moving:
                kind, _, label = name.partition(":")
                if kind == "warehouse" and label:
                    warehouses.append(label)
                spawns += kind == "spawn" and bool(label)
        constants, capacities = read_constants(numerics, where)
        check_n_amrs(constants, n_amrs, spawns, where)
        if not warehouses:
            raise ScenarioError(
                f"{where}: missing station: no <site name='warehouse:W1'> (warehouse dock)"
            )
        if len(set(warehouses)) < len(warehouses):
            dup = next(w for w in warehouses if warehouses.count(w) > 1)
            raise ScenarioError(
                f"{where}: <site name='warehouse:{dup}'>: duplicate station name {dup!r}"
            )
        stations = [
            Station(
                w, "warehouse", np.zeros(2), 0.0, 0.0, capacity(w, capacities, constants, where)
            )
            for w in warehouses
        ]
        if capacities:
            extra = next(iter(capacities))
            raise ScenarioError(
                f"{where}: <numeric name='capacity:{extra}'>: no <site name='warehouse:{extra}'>"
            )
        return cls(path, path.stem, stations, constants)


def _elements(path: Path, where: str, moving: bool = False, depth: int = 0):
    """Every element of the MJCF file in document order, ``<include>`` files expanded, with
    whether it sits in a body that moves (has a joint): such sites are robot parts."""
    if depth > 16:
        raise ScenarioError(f"{where}: <include> nested more than 16 deep")
    if not path.is_file():
        raise ScenarioError(f"{path}: floor plan file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ScenarioError(f"{path}: malformed XML: {exc}") from None
    yield from _walk(root, path.parent, where, moving, depth)


def _walk(elem, folder: Path, where: str, moving: bool, depth: int):
    if elem.tag == "include":
        yield from _elements(folder / elem.get("file", ""), where, moving, depth + 1)
        return
    if elem.tag == "body":
        moving = moving or any(child.tag in _JOINTS for child in elem)
    yield elem, moving
    for child in elem:
        yield from _walk(child, folder, where, moving, depth)


def _floats(text: str, where: str, name: str) -> list[float]:
    try:
        return [float(v) for v in text.split()]
    except ValueError:
        raise ScenarioError(
            f"{where}: <numeric name='{name}'>: data must be numbers, got {text!r}"
        ) from None

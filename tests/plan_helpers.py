"""Helpers shared by tests: mutated copies of the default floor plan."""

from __future__ import annotations

from pathlib import Path

from factory3d.floorplan.scenario import ASSETS

DEFAULT = ASSETS / "lcd_factory.xml"


def mutated_plan(tmp_path: Path, old: str, new: str, name: str = "plan.xml") -> Path:
    """Copy of the default floor plan with ``old`` replaced by ``new`` (must occur)."""
    text = DEFAULT.read_text()
    assert old in text, f"{old!r} not in the default floor plan"
    out = tmp_path / name
    out.write_text(text.replace(old, new, 1))
    return out

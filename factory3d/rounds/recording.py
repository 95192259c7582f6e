"""Physics rounds recorded bit for bit, and a controller checked against a recording.

Every round is a seeded random joint errand (per AMR a uniformly drawn warehouse, quality
control with probability 1/2, then home; round ``i`` of a configuration draws from
``default_rng([seed, i])``), after one hand-made jam (every AMR to the first warehouse with
QC, which queues and may time out). For each round the recording keeps every
:class:`~factory3d.fleet.errand.RoundResult` field in an exact form (arrays as dtype, shape and
the SHA-256 of their bytes; floats as ``float.hex``) and the SHA-256 of every control tick's
``ctrl`` vector (the runner's ``control_log``), so a comparison names the first tick at which
two controllers differ. ``qmarl physics record|compare`` is the command line.

A configuration is ``plan:drive:amrs:rounds`` (e.g. ``lcd_factory:wheels:6:8``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.scenario import BUILTIN, Scenario
from factory3d.rounds.errands import jam_errands, random_errands
from factory3d.rounds.physics import PhysicsRunner

__all__ = [
    "DEFAULT_CONFIGS",
    "RoundConfig",
    "compare_recording",
    "record_rounds",
    "recorded_round",
]

DEFAULT_CONFIGS = (
    "lcd_factory:planar:6:16",
    "lcd_factory:wheels:6:8",
    "lcd_factory:planar:4:3",
    "lcd_factory_xl:planar:6:8",
    "lcd_factory_xl:wheels:6:3",
    "lcd_factory_xl:planar:12:8",
    "lcd_factory_xl:planar:24:2",
)
JAMS = 1  # hand-made rounds per configuration: every AMR to the first warehouse with QC
FORMAT = 1  # of the recording file


@dataclass(frozen=True)
class RoundConfig:
    """One recorded configuration: floor plan, drive, AMR count and seeded rounds."""

    plan: str
    drive: str
    n_amrs: int
    rounds: int

    @classmethod
    def parse(cls, spec: str) -> RoundConfig:
        """``plan:drive:amrs:rounds``; a malformed one is refused in one line."""
        parts = spec.split(":")
        if len(parts) != 4 or parts[1] not in ("planar", "wheels"):
            raise ScenarioError(
                f"round configuration {spec!r}: expected plan:drive:amrs:rounds with drive "
                "planar or wheels (e.g. lcd_factory:wheels:6:8)"
            )
        try:
            n, rounds = int(parts[2]), int(parts[3])
        except ValueError:
            raise ScenarioError(
                f"round configuration {spec!r}: amrs and rounds must be integers"
            ) from None
        if n < 1 or rounds < 0:
            raise ScenarioError(f"round configuration {spec!r}: amrs >= 1 and rounds >= 0")
        return cls(parts[0], parts[1], n, rounds)

    def __str__(self) -> str:
        return f"{self.plan}:{self.drive}:{self.n_amrs}:{self.rounds}"


def _exact(value) -> object:
    """A JSON-able form of a result field that differs whenever a bit of it differs."""
    if isinstance(value, np.ndarray):
        return [str(value.dtype), list(value.shape), hashlib.sha256(value.tobytes()).hexdigest()]
    if isinstance(value, float):
        return float.hex(value)
    if isinstance(value, dict):
        return {k: [type(x).__name__ + repr(x) for x in v] for k, v in value.items()}
    return [type(value).__name__, value]


def recorded_round(runner: PhysicsRunner, errands: list) -> dict:
    """Simulate one round (never from the cache) and return its exact record."""
    runner.control_log = []
    try:
        res = runner.run_round(errands)
        log = runner.control_log
    finally:
        runner.control_log = None
    fields = {name: _exact(getattr(res, name)) for name in res.__dataclass_fields__}
    ticks = [hashlib.sha256(c.tobytes()).hexdigest()[:16] for c in log]
    return {"fields": fields, "ticks": ticks, "timed_out": bool(res.timed_out.any())}


def _simulate(config: RoundConfig, seed: int) -> list[dict]:
    n, plan = config.n_amrs, config.plan
    sc = Scenario.builtin(plan, n_amrs=n) if plan in BUILTIN else Scenario.from_mjcf(plan, n_amrs=n)
    runner = PhysicsRunner(sc, drive=config.drive)
    out = [recorded_round(runner, jam_errands(sc, runner)) for _ in range(JAMS)]
    for i in range(config.rounds):
        errands = random_errands(sc, runner, np.random.default_rng([seed, i]))
        out.append(recorded_round(runner, errands))
    return out


def record_rounds(
    path: str | os.PathLike,
    configs: Iterable[str] = DEFAULT_CONFIGS,
    seed: int = 13,
    progress: Callable[[str, list[dict]], None] | None = None,
) -> dict:
    """Record every configuration into ``path`` (JSON, written to a temporary file and
    renamed: an existing recording is replaced whole or not at all); ``progress(spec,
    rounds)`` after each. Returns the recording."""
    parsed = [RoundConfig.parse(c) for c in configs]
    data = {"format": FORMAT, "seed": seed, "configs": {}}
    for config in parsed:
        data["configs"][str(config)] = rounds = _simulate(config, seed)
        if progress is not None:
            progress(str(config), rounds)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)
    return data


def _differences(spec: str, want: list[dict], got: list[dict]) -> list[str]:
    problems = []
    for i, (w, g) in enumerate(zip(want, got, strict=True)):
        for name, value in w["fields"].items():
            if g["fields"].get(name) != value:
                problems.append(f"{spec} round {i}: field {name} differs")
        if w["ticks"] != g["ticks"]:
            first = next(
                (t for t, (a, b) in enumerate(zip(w["ticks"], g["ticks"], strict=False)) if a != b),
                min(len(w["ticks"]), len(g["ticks"])),
            )
            problems.append(
                f"{spec} round {i}: controls differ from tick {first} "
                f"({len(w['ticks'])} -> {len(g['ticks'])} ticks)"
            )
    return problems


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(
            f"{path}: no such recording (make one with qmarl physics record)"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScenarioError(f"{path}: not a round recording ({exc})") from None
    ok = isinstance(data, dict) and isinstance(data.get("configs"), dict)
    if not ok or not isinstance(data.get("seed"), int):
        raise ScenarioError(f"{path}: not a round recording (no seed and configs)")
    return data


def compare_recording(
    path: str | os.PathLike, progress: Callable[[str, list[str]], None] | None = None
) -> tuple[int, list[str]]:
    """Simulate again every configuration stored in ``path``: ``(rounds compared,
    differences)``, each difference a line naming the round and the field or first tick;
    ``progress(spec, differences)`` after each configuration."""
    data = _read(Path(path))
    problems, total = [], 0
    for spec, want in data["configs"].items():
        got = _simulate(RoundConfig.parse(spec), data["seed"])
        if len(got) != len(want):
            found = [f"{spec}: {len(want)} rounds recorded, {len(got)} simulated"]
        else:
            found = _differences(spec, want, got)
        problems += found
        total += len(want)
        if progress is not None:
            progress(spec, found)
    return total, problems

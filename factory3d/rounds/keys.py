"""Where a physics round is filed: the cache file, the model digest and the errand key.

A round's :class:`~factory3d.fleet.errand.RoundResult` is a pure function of the model
digest (:func:`model_digest`) and the joint errand (:func:`errand_key`), so a
:class:`~factory3d.rounds.cache.RoundCache` stores it under those two; see
:mod:`factory3d.rounds.cache` for what is in the digest and why.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numba
import numpy as np

__all__ = [
    "CACHE_ENV",
    "CACHE_FILE",
    "default_cache_path",
    "errand_key",
    "model_digest",
    "resolve_cache_path",
]

CACHE_ENV = "QMARL_PHYSICS_CACHE"
"""environment variable naming the cache file (or ``off``) when no path is given"""
CACHE_FILE = "physics-rounds.sqlite"
SCHEMA = 1  # bump when the stored format of a RoundResult changes
APP = "qmarl-factory physics rounds"
# the code that decides a round's result (paths relative to the package; a folder: its *.py)
_SOURCES = ("numerics.py", "floorplan", "fleet", "rounds")


def default_cache_path() -> Path:
    """``$XDG_CACHE_HOME/qmarl-factory/physics-rounds.sqlite`` (``~/.cache`` without XDG)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "qmarl-factory" / CACHE_FILE


def resolve_cache_path(spec: str | os.PathLike | None) -> Path | None:
    """The cache file for ``spec``: None -> ``$QMARL_PHYSICS_CACHE`` or the user cache dir;
    ``"off"`` -> None (no cache); a directory -> ``DIR/physics-rounds.sqlite``; else the file."""
    if spec is None:
        spec = os.environ.get(CACHE_ENV) or None
        if spec is None:
            return default_cache_path()
    text = os.fspath(spec)
    if text.strip().lower() == "off":
        return None
    path = Path(text).expanduser()
    return path / CACHE_FILE if path.is_dir() else path


def model_digest(model: mujoco.MjModel, drive: str) -> str:
    """SHA-256 of everything a round's result depends on except the joint errand and the
    runner's control rate and time-out (those are part of :meth:`PhysicsRunner.round_key`)."""
    from importlib import metadata

    try:
        version = metadata.version("qmarl-factory")
    except metadata.PackageNotFoundError:
        version = "unknown"
    h = hashlib.sha256()
    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    h.update(buf.tobytes())
    for name, text in _SOURCE_BYTES:
        h.update(name.encode() + b"\0" + text)
    facts = [APP, SCHEMA, version, mujoco.__version__, np.__version__, numba.__version__, drive]
    h.update(json.dumps(facts).encode())
    return h.hexdigest()


def _source_files() -> list[tuple[str, bytes]]:
    """``(path, bytes)`` of every source file in ``_SOURCES``, in a fixed order."""
    root = Path(__file__).resolve().parents[1]
    files = []
    for name in _SOURCES:
        path = root / name
        files += sorted(path.glob("*.py")) if path.is_dir() else [path]
    return [(f.relative_to(root).as_posix(), f.read_bytes()) for f in files]


# read once, when the package is imported: the code this process runs, not whatever is on
# disk when a later environment is built (an edit meanwhile would file this process's results
# under the edited code's digest)
_SOURCE_BYTES = _source_files()


def errand_key(errands: Sequence) -> str:
    """Canonical text of a joint errand: per AMR, its stops as ``station@dwell``."""
    return "|".join(
        ">".join(f"{s.station.name}@{float(s.dwell)!r}" for s in e.stops) for e in errands
    )

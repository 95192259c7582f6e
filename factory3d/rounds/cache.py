"""An exact memo of physics rounds: look a round up instead of simulating it, same bits.

Every round starts with every AMR docked in its bay at rest (:meth:`PhysicsRunner.dock`), so
its :class:`~factory3d.fleet.errand.RoundResult` is a pure function of

* the **model digest** (:func:`model_digest`): the compiled MuJoCo model (floor plan, AMRs,
  drive, timestep, in MuJoCo's binary form), the source of the modules whose constants and
  code decide the result (controller, planner, scenario parser, composition), the control
  rate and round time-out, and the versions of this package, MuJoCo and NumPy;
* the **joint errand** (:func:`errand_key`): every AMR's stations and dwell times in order
  (for the environment: destination and QC request per AMR; the conveyed quantity does not
  change the driving).

A :class:`RoundCache` keeps results in a per-process dict and, unless disabled, in an SQLite
file (WAL mode, so several processes or Ray tasks can read and write it at once). Where it
lives (:func:`resolve_cache_path`): an explicit path, else ``$QMARL_PHYSICS_CACHE``, else
``$XDG_CACHE_HOME/qmarl-factory/physics-rounds.sqlite`` (``~/.cache/...`` without XDG);
``"off"`` disables the cache and never touches the disk. Delete the file to clear it.

Nothing in the file is trusted: a file that is not SQLite, is truncated, or was written by
another schema is moved aside (``<name>.bad``) with a one-line warning and rebuilt; every row
carries a SHA-256 of its key and value, and a row that fails it is ignored (and rewritten).
Results are stored as JSON (floats round-trip exactly), never pickled.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numba
import numpy as np

from factory3d.fleet.errand import RoundResult

__all__ = [
    "CACHE_ENV",
    "CACHE_FILE",
    "RoundCache",
    "default_cache_path",
    "errand_key",
    "model_digest",
    "resolve_cache_path",
]

log = logging.getLogger("factory3d")

CACHE_ENV = "QMARL_PHYSICS_CACHE"
"""environment variable naming the cache file (or ``off``) when no path is given"""
CACHE_FILE = "physics-rounds.sqlite"
SCHEMA = 1  # bump when the stored format of a RoundResult changes
APP = "qmarl-factory physics rounds"
MEMORY_LIMIT = 200_000  # results kept in the per-process dict (oldest dropped first)
# the code that decides a round's result (paths relative to the package; a folder: its *.py)
_SOURCES = ("numerics.py", "floorplan", "fleet", "rounds")
_ARRAYS = (
    "travel_time",
    "distance",
    "wait_time",
    "robot_contacts",
    "obstacle_contacts",
    "timed_out",
)

_memory: dict[tuple[str, str], str] = {}  # (digest, errand key) -> stored JSON, per process
_memory_lock = threading.Lock()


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


def _encode(result) -> str:
    d = {
        k: {"dtype": getattr(result, k).dtype.str, "v": getattr(result, k).tolist()}
        for k in _ARRAYS
    }
    d["sim_time"] = float(result.sim_time)
    d["steps"] = int(result.steps)
    d["timeout_cause"] = result.timeout_cause
    d["stop_order"] = result.stop_order
    d["queue_order"] = result.queue_order
    return json.dumps(d, separators=(",", ":"))


def _decode(text: str, n: int):
    d = json.loads(text)
    arrays = {}
    for k in _ARRAYS:
        a = np.array(d[k]["v"], dtype=np.dtype(d[k]["dtype"]))
        if a.shape != (n,):
            raise ValueError(f"{k} has shape {a.shape}, expected ({n},)")
        arrays[k] = a
    return RoundResult(
        **arrays,
        sim_time=float(d["sim_time"]),
        steps=int(d["steps"]),
        timeout_cause=str(d["timeout_cause"]),
        stop_order={str(k): [int(i) for i in v] for k, v in d["stop_order"].items()},
        queue_order={str(k): [int(i) for i in v] for k, v in d["queue_order"].items()},
    )


def _check(digest: str, key: str, value: str) -> str:
    return hashlib.sha256(f"{digest}\0{key}\0{value}".encode()).hexdigest()


class RoundCache:
    """Round results of one model digest: a per-process dict in front of an SQLite file.

    ``path`` None keeps results in memory only.
    """

    def __init__(self, path: str | os.PathLike | None, digest: str, n_amrs: int):
        self.path = Path(path) if path is not None else None
        self.digest, self.n = digest, n_amrs
        self._db: sqlite3.Connection | None = None
        self._pid = os.getpid()
        if self.path is not None:
            self._db = self._open()

    @classmethod
    def open(cls, spec: str | os.PathLike | None, digest: str, n_amrs: int) -> RoundCache | None:
        """The cache for ``spec`` (see :func:`resolve_cache_path`), or None when ``"off"``."""
        if spec is not None and os.fspath(spec).strip().lower() == "off":
            return None
        path = resolve_cache_path(spec)
        if path is None:
            return None
        return cls(path, digest, n_amrs)

    # -- the file -----------------------------------------------------------------------------
    def _open(self) -> sqlite3.Connection | None:
        assert self.path is not None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            log.warning(
                "physics cache %s not usable (%s); keeping rounds in memory", self.path, exc
            )
            return None
        problem = None
        try:
            return self._connect()
        except (sqlite3.DatabaseError, ValueError) as exc:
            problem = exc
        aside = self.path.with_name(self.path.name + ".bad")
        log.warning(
            "physics cache %s is damaged or foreign (%s); moved to %s and rebuilt",
            self.path,
            problem,
            aside,
        )
        for suffix in ("-wal", "-shm"):
            with contextlib.suppress(OSError):
                os.remove(str(self.path) + suffix)
        try:
            os.replace(self.path, aside)
            return self._connect()
        except (OSError, sqlite3.DatabaseError, ValueError) as exc:
            log.warning(
                "physics cache %s not usable (%s); keeping rounds in memory", self.path, exc
            )
            return None

    def _connect(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
        try:
            db.execute("PRAGMA busy_timeout = 60000")
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = NORMAL")
            ok = db.execute("PRAGMA quick_check").fetchone()[0]
            if ok != "ok":
                raise ValueError(f"integrity check: {ok}")
            db.execute("BEGIN IMMEDIATE")
            db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            db.execute(
                "CREATE TABLE IF NOT EXISTS rounds (digest TEXT, errand TEXT, result TEXT, "
                "checksum TEXT, PRIMARY KEY (digest, errand)) WITHOUT ROWID"
            )
            db.execute(
                "INSERT OR IGNORE INTO meta VALUES ('app', ?), ('schema', ?)", (APP, str(SCHEMA))
            )
            meta = dict(db.execute("SELECT key, value FROM meta"))
            db.execute("COMMIT")
        except BaseException:
            db.close()
            raise
        if meta.get("app") != APP or meta.get("schema") != str(SCHEMA):
            db.close()
            raise ValueError(
                f"written by {meta.get('app')!r} schema {meta.get('schema')!r}, "
                f"expected {APP!r} schema {SCHEMA}"
            )
        return db

    def _conn(self) -> sqlite3.Connection | None:
        """The connection, reopened in a forked child (SQLite connections do not survive fork)."""
        if self._pid != os.getpid():
            self._pid = os.getpid()
            self._db = self._open() if self.path is not None else None
        return self._db

    def _disk_failed(self, exc: Exception) -> None:
        log.warning("physics cache %s failed (%s); keeping rounds in memory", self.path, exc)
        with contextlib.suppress(sqlite3.Error):
            if self._db is not None:
                self._db.close()
        self._db = None

    # -- lookups ----------------------------------------------------------------------------------
    def get(self, key: str):
        """The stored :class:`RoundResult` of joint errand ``key``, or None (a miss)."""
        mk = (self.digest, key)
        text = _memory.get(mk)
        if text is None and (db := self._conn()) is not None:
            try:
                row = db.execute(
                    "SELECT result, checksum FROM rounds WHERE digest = ? AND errand = ?",
                    (self.digest, key),
                ).fetchone()
            except sqlite3.Error as exc:
                self._disk_failed(exc)
                row = None
            if row is not None:
                if row[1] == _check(self.digest, key, row[0]):
                    text = row[0]
                else:
                    log.warning("physics cache %s: a damaged row ignored (re-simulated)", self.path)
        result = None
        if text is not None:
            try:
                result = _decode(text, self.n)
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("physics cache %s: undecodable row ignored (%s)", self.path, exc)
                _memory.pop(mk, None)
        if result is not None:
            self._remember(mk, text)
        return result

    def put(self, key: str, result) -> None:
        """Store the result of joint errand ``key`` (in memory and in the file)."""
        if not all(math.isfinite(v) for v in (*result.travel_time, *result.distance)):
            return  # never memoise a broken round
        text = _encode(result)
        self._remember((self.digest, key), text)
        if (db := self._conn()) is not None:
            try:
                db.execute(
                    "INSERT OR REPLACE INTO rounds VALUES (?, ?, ?, ?)",
                    (self.digest, key, text, _check(self.digest, key, text)),
                )
            except sqlite3.Error as exc:
                self._disk_failed(exc)

    def __len__(self) -> int:
        """Rounds stored for this digest (in the file, or in memory without one)."""
        if (db := self._conn()) is not None:
            try:
                q = "SELECT COUNT(*) FROM rounds WHERE digest = ?"
                return int(db.execute(q, (self.digest,)).fetchone()[0])
            except sqlite3.Error as exc:
                self._disk_failed(exc)
        return sum(1 for d, _ in list(_memory) if d == self.digest)

    def keys(self) -> set[str]:
        """Joint errand keys stored for this digest."""
        out = {k for d, k in list(_memory) if d == self.digest}
        if (db := self._conn()) is not None:
            try:
                q = "SELECT errand FROM rounds WHERE digest = ?"
                out |= {r[0] for r in db.execute(q, (self.digest,))}
            except sqlite3.Error as exc:
                self._disk_failed(exc)
        return out

    @staticmethod
    def _remember(mk: tuple[str, str], text: str) -> None:
        with _memory_lock:
            if mk not in _memory and len(_memory) >= MEMORY_LIMIT:
                _memory.pop(next(iter(_memory)))
            _memory[mk] = text

    def close(self) -> None:
        if self._db is not None and self._pid == os.getpid():
            with contextlib.suppress(sqlite3.Error):
                self._db.close()
        self._db = None


def clear_memory() -> None:
    """Forget the per-process results (the file is untouched); for tests and benchmarks."""
    with _memory_lock:
        _memory.clear()

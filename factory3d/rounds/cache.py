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

Nothing in the file is trusted, and nothing healthy is thrown away. Only a file that fails
SQLite's integrity check (not SQLite, truncated, malformed) is moved aside (``<name>.bad``, with
its ``-wal`` and ``-shm``; an earlier ``.bad`` is never overwritten) and rebuilt, with a
one-line warning -- and not even that while another connection has it open (a process holding
SQLite's lock on its ``-shm``, or another cache of this process): then it is left alone and this
cache keeps its rounds in memory. Another program's or schema's SQLite file is left as it is
(rounds in memory, one warning). A busy database (another writer's lock held past
:data:`BUSY_TIMEOUT_S`) or a full disk skips the write it refuses, with one warning per cache;
the round stays in memory, and later writes try again. Every row carries a SHA-256 of its key
and value, and a row that fails it is ignored (and rewritten). Results are stored as JSON
(floats round-trip exactly), never pickled.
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
from pathlib import Path

import numpy as np

from factory3d.fleet.errand import RoundResult
from factory3d.rounds.keys import (
    APP,
    CACHE_ENV,
    CACHE_FILE,
    SCHEMA,
    default_cache_path,
    errand_key,
    model_digest,
    resolve_cache_path,
)

try:
    import fcntl
except ImportError:  # (no POSIX locks: a damaged file is never taken for unused)
    fcntl = None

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

MEMORY_LIMIT = 200_000  # results kept in the per-process dict (oldest dropped first)
BUSY_TIMEOUT_S = 60.0
"""how long a statement waits for another connection's lock before it is given up (a write:
skipped, with a warning)"""
_SHM_DMS_BYTE = 128  # SQLite's unix VFS: every connection of a WAL database read-locks it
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
_open_here: dict[str, int] = {}  # real path -> connections this process has open to it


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


class _Damaged(Exception):
    """The file fails SQLite's integrity check."""


class _Foreign(Exception):
    """A healthy SQLite file, but another program's or another schema's."""


def _kind(exc: sqlite3.Error) -> str:
    """What an SQLite error means here: ``damaged`` (corrupt, not a database), ``busy`` (a lock
    held by another connection), ``full`` (the disk or the size limit) or ``failed``."""
    code = getattr(exc, "sqlite_errorcode", None)
    primary = code & 0xFF if isinstance(code, int) else None
    text = str(exc).lower()
    if primary in (sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB) or (
        primary is None and ("malformed" in text or "not a database" in text)
    ):
        return "damaged"
    if primary in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED) or (
        primary is None and ("locked" in text or "busy" in text)
    ):
        return "busy"
    if primary == sqlite3.SQLITE_FULL or (primary is None and "full" in text):
        return "full"
    return "failed"


class RoundCache:
    """Round results of one model digest: a per-process dict in front of an SQLite file.

    ``path`` None keeps results in memory only. ``refused`` says why a file given was not used
    (damaged and open elsewhere, another program's, not usable now), else None.
    """

    def __init__(self, path: str | os.PathLike | None, digest: str, n_amrs: int):
        self.path = Path(path) if path is not None else None
        self.digest, self.n = digest, n_amrs
        self.refused: str | None = None
        self._db: sqlite3.Connection | None = None
        self._warned: set[str] = set()  # the kinds of trouble already reported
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
            return self._in_memory(f"not usable ({exc})")
        try:
            return self._registered(self._connect())
        except _Foreign as exc:
            return self._in_memory(
                f"is not this version's physics cache ({exc}); left as it is (delete it or "
                "choose another file)"
            )
        except _Damaged as exc:
            problem = str(exc)
        except sqlite3.Error as exc:
            if _kind(exc) != "damaged":
                return self._in_memory(f"not usable now ({exc}); left as it is")
            problem = str(exc)
        return self._set_aside(problem)

    def _in_memory(self, why: str) -> None:
        """Keep this cache's rounds in memory, saying why in one line."""
        self.refused = why
        log.warning("physics cache %s %s; keeping rounds in memory", self.path, why)
        return None

    def _set_aside(self, problem: str) -> sqlite3.Connection | None:
        """Move a damaged file (and its -wal, -shm) aside and start an empty one, unless another
        connection has it open: a file in use is never moved, its WAL files never touched."""
        assert self.path is not None
        if _open_here.get(_real(self.path)):
            return self._in_memory(f"is damaged ({problem}) but in use here; left as it is")
        with _unused(self.path) as unused:
            if not unused:
                return self._in_memory(
                    f"is damaged ({problem}) but in use by another process; left as it is"
                )
            aside = _free_name(self.path)
            try:
                for suffix in ("-wal", "-shm"):  # beside it, so SQLite finds them with it
                    if os.path.exists(f"{self.path}{suffix}"):
                        os.replace(f"{self.path}{suffix}", f"{aside}{suffix}")
                os.replace(self.path, aside)
            except OSError as exc:
                return self._in_memory(f"is damaged ({problem}) and cannot be moved ({exc})")
        log.warning(
            "physics cache %s is damaged (%s); moved to %s and rebuilt", self.path, problem, aside
        )
        try:
            return self._registered(self._connect())
        except (_Damaged, _Foreign, sqlite3.Error) as exc:
            return self._in_memory(f"not usable ({exc})")

    def _connect(self) -> sqlite3.Connection:
        """A connection to the file, checked (integrity, then ownership) before anything is
        written to it; the tables are created in a new or empty file."""
        db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        try:
            db.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            ok = db.execute("PRAGMA quick_check").fetchone()[0]
            if ok != "ok":
                raise _Damaged(f"integrity check: {ok}")
            q = "SELECT name FROM sqlite_master WHERE type = 'table'"
            tables = {r[0] for r in db.execute(q)}
            if tables and "meta" not in tables:
                raise _Foreign(f"its tables are {', '.join(sorted(tables))}")
            if "meta" in tables:
                self._check_meta(db)
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = NORMAL")
            if "rounds" not in tables:
                db.execute("BEGIN IMMEDIATE")
                db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
                db.execute(
                    "CREATE TABLE IF NOT EXISTS rounds (digest TEXT, errand TEXT, result TEXT, "
                    "checksum TEXT, PRIMARY KEY (digest, errand)) WITHOUT ROWID"
                )
                db.execute(
                    "INSERT OR IGNORE INTO meta VALUES ('app', ?), ('schema', ?)",
                    (APP, str(SCHEMA)),
                )
                db.execute("COMMIT")
                self._check_meta(db)
        except BaseException:
            db.close()
            raise
        return db

    @staticmethod
    def _check_meta(db: sqlite3.Connection) -> None:
        try:
            meta = dict(db.execute("SELECT key, value FROM meta"))
        except (sqlite3.OperationalError, ValueError, TypeError) as exc:
            raise _Foreign(f"its meta table is not ours ({exc})") from None
        if meta.get("app") != APP or meta.get("schema") != str(SCHEMA):
            raise _Foreign(
                f"written by {meta.get('app')!r} schema {meta.get('schema')!r}, "
                f"expected {APP!r} schema {SCHEMA}"
            )

    def _registered(self, db: sqlite3.Connection) -> sqlite3.Connection:
        key = _real(self.path)
        _open_here[key] = _open_here.get(key, 0) + 1
        return db

    def _conn(self) -> sqlite3.Connection | None:
        """The connection, reopened in a forked child (SQLite connections do not survive fork)."""
        if self._pid != os.getpid():
            self._pid = os.getpid()
            self._db = self._open() if self.path is not None else None
        return self._db

    def _disk_failed(self, exc: sqlite3.Error, what: str) -> None:
        """An SQLite error of ``what``: a damaged file is no longer used (rounds in memory);
        busy or full skips this one statement (one warning per kind); the file is never moved
        or deleted here, since other processes may have it open."""
        kind = _kind(exc)
        if kind == "damaged":
            log.warning("physics cache %s failed (%s); keeping rounds in memory", self.path, exc)
            self._drop()
            return
        if kind not in self._warned:
            self._warned.add(kind)
            state = {"busy": "is busy", "full": "is full"}.get(kind, "failed")
            log.warning(
                "physics cache %s %s (%s): %s skipped, the round kept in memory (later ones "
                "are tried again, without another warning)",
                self.path,
                state,
                exc,
                what,
            )

    def _drop(self) -> None:
        """Close the connection (the file stays as it is)."""
        if self._db is not None and self._pid == os.getpid():
            with contextlib.suppress(sqlite3.Error):
                self._db.close()
            key = _real(self.path)
            _open_here[key] = max(0, _open_here.get(key, 0) - 1)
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
                self._disk_failed(exc, "a lookup")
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
                self._disk_failed(exc, "a write")

    def __len__(self) -> int:
        """Rounds stored for this digest (in the file, or in memory without one)."""
        if (db := self._conn()) is not None:
            try:
                q = "SELECT COUNT(*) FROM rounds WHERE digest = ?"
                return int(db.execute(q, (self.digest,)).fetchone()[0])
            except sqlite3.Error as exc:
                self._disk_failed(exc, "a count")
        return sum(1 for d, _ in list(_memory) if d == self.digest)

    def keys(self) -> set[str]:
        """Joint errand keys stored for this digest."""
        out = {k for d, k in list(_memory) if d == self.digest}
        if (db := self._conn()) is not None:
            try:
                q = "SELECT errand FROM rounds WHERE digest = ?"
                out |= {r[0] for r in db.execute(q, (self.digest,))}
            except sqlite3.Error as exc:
                self._disk_failed(exc, "a listing")
        return out

    @staticmethod
    def _remember(mk: tuple[str, str], text: str) -> None:
        with _memory_lock:
            if mk not in _memory and len(_memory) >= MEMORY_LIMIT:
                _memory.pop(next(iter(_memory)))
            _memory[mk] = text

    def close(self) -> None:
        self._drop()


def _real(path: Path) -> str:
    return os.path.realpath(path)


@contextlib.contextmanager
def _unused(path: Path):
    """Yields whether no other process has the database ``path`` open, holding (while the
    ``with`` lasts) the lock that a connection opening it would need.

    A connection to a WAL database read-locks byte 128 of its ``-shm`` file as long as it is
    open (SQLite's unix VFS); the write lock taken here fails while any does. Call only when
    this process has no connection to ``path`` (closing this descriptor would drop its
    locks). No ``-shm``: no WAL connection is open."""
    shm = f"{path}-shm"
    if fcntl is None:
        yield False
        return
    try:
        fd = os.open(shm, os.O_RDWR)
    except FileNotFoundError:
        yield True
        return
    except OSError:
        yield False  # cannot tell: treat it as in use
        return
    try:
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, _SHM_DMS_BYTE)
        except OSError:
            yield False
            return
        yield True
    finally:
        os.close(fd)  # (releases the lock)


def _free_name(path: Path) -> Path:
    """``<name>.bad``, or ``<name>.bad.2``, ... : never a file set aside before."""
    aside = path.with_name(path.name + ".bad")
    k = 2
    while aside.exists():
        aside = path.with_name(f"{path.name}.bad.{k}")
        k += 1
    return aside


def clear_memory() -> None:
    """Forget the per-process results (the file is untouched); for tests and benchmarks."""
    with _memory_lock:
        _memory.clear()

"""A run directory and a physics cache are data from elsewhere: nothing in them runs, nothing a
resume does mixes two configurations, and nothing healthy is thrown away.

* a checkpoint loads with ``torch.load(weights_only=True)``: a crafted pickle never runs, an
  old or malformed checkpoint is refused in one line naming the file (and the entry);
* ``train --resume`` refuses a config that differs from the checkpoint's (naming the key);
  extending ``--updates`` is allowed and gives the run a fresh run of its config.toml gives;
* the physics cache moves a file aside only when it fails its integrity check, never when it
  is busy or the disk is full, and never deletes the WAL files of a database in use;
* a full disk ends a run with one line, the files written before intact.
"""

import builtins
import errno
import json
import logging
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import tiny_train

from factory3d.fleet.errand import RoundResult
from factory3d.rounds import cache as rcache
from factory3d.rounds.cache import CACHE_FILE, RoundCache, clear_memory
from qmarl.cli import main
from qmarl.config import TrainConfig
from qmarl.errors import CheckpointError
from qmarl.run.rundir import RunDir, load_checkpoint

# the paper's own factory (no physics): each command below takes a second or two
FAST = ("--drive", "abstract", "--physics-cache", "off")


def _cli(capfd, *args) -> tuple[int, str]:
    """Exit code and stderr of ``qmarl ARGS`` run in this process."""
    capfd.readouterr()
    code = main([str(a) for a in args])
    return code, capfd.readouterr().err


def _one_line(err: str) -> str:
    """The single line of a whole stderr (nothing before or after it, no traceback)."""
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n") and "Traceback" not in err, err
    return lines[0]


def _files(folder: Path) -> dict:
    """Every file below ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _train(out: Path, *extra: str, updates: int = 2) -> Path:
    args = tiny_train("comp2", out, *FAST, *extra)
    args[args.index("--updates") + 1] = str(updates)
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    """A finished two-update run (comp2, the tuned config: teacher, prior)."""
    return _train(tmp_path_factory.mktemp("runs") / "good")


def _copy(run: Path, tmp: Path, name: str) -> Path:
    dst = tmp / name
    shutil.copytree(run, dst)
    return dst


# -- 1. nothing in a checkpoint runs -------------------------------------------------------------
class _System:
    """Unpickling this calls ``os.system(command)``."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


class _Exec:
    """Unpickling this runs Python code (``builtins.exec``)."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return builtins.exec, (self.code,)


def _craft(run: Path, payload) -> Path:
    """Replace ``run``'s checkpoint by one whose ``config`` entry unpickles ``payload``."""
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save(state | {"config": payload}, run / "checkpoint.pt")
    return run / "checkpoint.pt"


def _entry_points(run: Path, tmp: Path):
    """Every command that reads a run's checkpoint, as (name, call returning (code, stderr))."""
    from qmarl.cli.serve import load_served

    def library(fn):
        def call(capfd):
            with pytest.raises(CheckpointError) as info:
                fn()
            return 2, f"{info.value}\n"

        return call

    return [
        ("evaluate", lambda capfd: _cli(capfd, "evaluate", run, "--episodes", "1")),
        ("train --resume", lambda capfd: _cli(capfd, "train", "--out", run, "--resume", "--quiet")),
        ("render", lambda capfd: _cli(capfd, "render", run, "--out", tmp / "v.mp4")),
        ("serve", library(lambda: load_served(str(run)))),
        ("reproduce", library(lambda: RunDir(run).load_checkpoint())),
    ]


@pytest.mark.parametrize("how", ["os.system", "exec"])
def test_a_crafted_checkpoint_never_runs_its_code(capfd, good_run, tmp_path, how):
    run = _copy(good_run, tmp_path, "crafted")
    marker = tmp_path / "pwned"
    if how == "os.system":
        payload = _System(f"touch {marker}")
    else:
        payload = _Exec(f"open({str(marker)!r}, 'w').close()")
    checkpoint = _craft(run, payload)
    before = _files(run)
    for name, call in _entry_points(run, tmp_path):
        code, err = call(capfd)
        assert not marker.exists(), f"{name} ran the checkpoint's code"
        line = _one_line(err)
        assert code == 2 and str(checkpoint) in line and "not unpickled" in line, (name, line)
        assert _files(run) == before, name


def test_an_old_checkpoint_of_python_objects_is_refused_in_one_line(capfd, good_run, tmp_path):
    # as an older version might have stored it: the config as a dataclass, sizes as an array
    run = _copy(good_run, tmp_path, "old")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    cfg = TrainConfig.from_dict(state["config"], "test")
    torch.save(state | {"config": cfg, "sizes": np.array(state["sizes"])}, run / "checkpoint.pt")
    code, err = _cli(capfd, "evaluate", run, "--episodes", "1")
    line = _one_line(err)
    assert code == 2 and str(run / "checkpoint.pt") in line and "not unpickled" in line, line


def _without(key):
    return lambda s: {k: v for k, v in s.items() if k != key}


MALFORMED = {
    "no config": (_without("config"), "'config'"),
    "config not a table": (lambda s: s | {"config": "lr = 1"}, "'config'"),
    "no sizes": (_without("sizes"), "'sizes'"),
    "sizes of two": (lambda s: s | {"sizes": [6, 8]}, "'sizes'"),
    "actor not weights": (lambda s: s | {"actor": [1.0, 2.0]}, "'actor'"),
    "update a string": (lambda s: s | {"update": "two"}, "'update'"),
    "no generator": (_without("generator"), "'generator'"),
    "not a dict": (lambda s: [s], "not a qmarl checkpoint"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_a_missing_or_malformed_entry_is_refused_in_one_line(capfd, good_run, tmp_path, case):
    edit, names = MALFORMED[case]
    run = _copy(good_run, tmp_path, "bad")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save(edit(state), run / "checkpoint.pt")
    for args in (("evaluate", run, "--episodes", "1"), ("train", "--out", run, "--resume")):
        before = _files(run)
        code, err = _cli(capfd, *args, *(("--quiet",) if args[0] == "train" else ()))
        line = _one_line(err)
        assert code == 2 and str(run / "checkpoint.pt") in line and names in line, (args, line)
        assert _files(run) == before, args


@pytest.mark.parametrize("scheme", ["proposed", "comp1", "comp2", "comp3", "comp4", "rule"])
def test_every_checkpoint_the_project_writes_loads_with_weights_only(tmp_path, scheme):
    args = tiny_train(scheme, tmp_path / scheme, *FAST, "--teacher", "none")
    assert main(args) == 0
    state = torch.load(tmp_path / scheme / "checkpoint.pt", weights_only=True)
    assert state["scheme"] == scheme and state["update"] == 1
    assert load_checkpoint(tmp_path / scheme / "checkpoint.pt")["sizes"] == state["sizes"]


# -- 2. a resume never mixes two configurations ---------------------------------------------------
def _edit(run: Path, key: str, value: str) -> None:
    """Set ``key = value`` in ``run``'s config.toml (the first such line)."""
    path = run / "config.toml"
    text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", path.read_text(), count=1)
    assert n == 1, key
    path.write_text(text)


CHANGES = {
    "actor_lr in config.toml": ({"actor_lr": "0.5"}, (), "train.actor_lr"),
    "seed in config.toml": ({"seed": "7"}, (), "train.seed"),
    "gamma in config.toml": ({"gamma": "0.5"}, (), "train.gamma"),
    "all three": ({"actor_lr": "0.5", "seed": "7", "gamma": "0.5"}, (), "train."),
    "--envs 3": ({}, ("--envs", "3"), "train.envs"),
    "--seed 5": ({}, ("--seed", "5"), "train.seed"),
    "an [env] value": ({"w_d": "0.5"}, (), "env.w_d"),
    "a [model] option": ({"prior_weight": "1.0"}, (), "model.comp2.prior_weight"),
    "fewer updates than done": ({}, ("--updates", "1"), "train.updates"),
}


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_resume_refuses_a_config_that_differs_from_the_checkpoints(
    capfd, good_run, tmp_path, change
):
    edits, flags, key = CHANGES[change]
    run = _copy(good_run, tmp_path, "edited")
    for k, v in edits.items():
        _edit(run, k, v)
    before = _files(run)
    code, err = _cli(capfd, "train", "--out", run, "--resume", "--quiet", *flags)
    line = _one_line(err)
    assert code == 2 and f"'{key}" in line and str(run / "checkpoint.pt") in line, line
    assert _files(run) == before  # config.toml, metrics.csv, checkpoint: untouched


def test_resume_with_more_updates_equals_a_fresh_run(capfd, good_run, tmp_path):
    run = _copy(good_run, tmp_path, "longer")
    code, err = _cli(capfd, "train", "--out", run, "--resume", "--quiet", "--updates", "3")
    assert code == 0, err
    fresh = _train(tmp_path / "fresh", updates=3)
    assert (run / "metrics.csv").read_bytes() == (fresh / "metrics.csv").read_bytes()
    assert (run / "config.toml").read_bytes() == (fresh / "config.toml").read_bytes()
    assert load_checkpoint(run / "checkpoint.pt")["update"] == 3


def test_extending_keeps_the_teachers_episodes(capfd, tmp_path):
    # 1 update x 10 envs: the teacher plays 5 % of 10 episodes (at least 1); extended to 3
    # updates the default would be 5 % of 30 (2): the run keeps the demonstrations it learnt on
    run = _train(tmp_path / "run", "--envs", "10", updates=1)
    demos = (run / "teacher.npz").read_bytes()
    code, err = _cli(capfd, "train", "--out", run, "--resume", "--quiet", "--updates", "3")
    assert code == 0, err
    assert (run / "teacher.npz").read_bytes() == demos
    assert "teacher_episodes = 1\n" in (run / "config.toml").read_text()
    # the run is the one its config.toml describes
    code, err = _cli(capfd, "train", "--config", run / "config.toml", "--out", tmp_path / "again",
                     "--quiet")  # fmt: skip
    assert code == 0, err
    assert (run / "metrics.csv").read_bytes() == (tmp_path / "again" / "metrics.csv").read_bytes()


def test_extending_a_decaying_learning_rate_is_refused(capfd, tmp_path):
    config = tmp_path / "decay.toml"
    comp2 = Path(__file__).parents[1] / "configs" / "comp2.toml"
    config.write_text(f"extends = {json.dumps(str(comp2))}\n[train]\nlr_decay = true\n")
    run = _train(tmp_path / "run", "--config", str(config), updates=1)
    before = _files(run)
    code, err = _cli(capfd, "train", "--out", run, "--resume", "--quiet", "--updates", "3")
    line = _one_line(err)
    assert code == 2 and "'train.updates'" in line and "lr_decay" in line, line
    assert _files(run) == before


# -- 3. the physics cache throws nothing healthy away ---------------------------------------------
DIGEST = "d" * 64


def _result(k: int) -> RoundResult:
    x = np.array([k, k + 0.1, k / 7])
    return RoundResult(x, x * 2, x / 3, np.array([0, k % 2, k % 2]), np.zeros(3, int),
                       np.zeros(3, bool), float(k), k * 10)  # fmt: skip


@pytest.fixture
def filled(tmp_path):
    """A healthy cache file holding rounds ``errand0`` .. ``errand9``."""
    clear_memory()
    path = tmp_path / CACHE_FILE
    cache = RoundCache(path, DIGEST, 3)
    for k in range(10):
        cache.put(f"errand{k}", _result(k))
    cache.close()
    clear_memory()
    yield path
    clear_memory()


def _rows(path: Path) -> set[str]:
    """The errand keys in the file, read by a connection of SQLite's own."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return {r[0] for r in db.execute("SELECT errand FROM rounds")}
    finally:
        db.close()


def _warnings(caplog) -> list[str]:
    lines = [r.getMessage() for r in caplog.records if r.name == "factory3d"]
    assert all("\n" not in w for w in lines), lines
    return lines


def _inodes(path: Path) -> dict:
    """The inode of the database file and of its -wal and -shm files, those that exist."""
    names = (str(path), f"{path}-wal", f"{path}-shm")
    return {n: os.stat(n).st_ino for n in names if os.path.exists(n)}


def _asides(path: Path) -> list[Path]:
    return sorted(path.parent.glob(path.name + ".bad*"))


def test_a_busy_cache_is_kept_and_the_write_skipped_with_one_warning(filled, caplog, monkeypatch):
    monkeypatch.setattr(rcache, "BUSY_TIMEOUT_S", 0.05, raising=False)
    holder = sqlite3.connect(filled, isolation_level=None)
    holder.execute("SELECT COUNT(*) FROM rounds").fetchone()  # in use: -wal and -shm exist
    holder.execute("BEGIN EXCLUSIVE")  # and its write lock held
    inodes = _inodes(filled)
    assert len(inodes) == 3
    try:
        with caplog.at_level(logging.WARNING, logger="factory3d"):
            cache = RoundCache(filled, DIGEST, 3)
            for k in range(10, 13):
                cache.put(f"errand{k}", _result(k))  # each waits, then is skipped
            served = [cache.get(f"errand{k}") for k in range(13)]
        assert all(r is not None for r in served)  # the file's rows and the skipped (memory)
        assert _inodes(filled) == inodes  # the database, its -wal and -shm: the same files
    finally:
        holder.execute("ROLLBACK")
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "busy" in warnings[0], warnings
    assert not _asides(filled) and _rows(filled) == {f"errand{k}" for k in range(10)}
    cache.put("errand13", _result(13))  # the lock is free again: written
    assert "errand13" in _rows(filled)
    cache.close()
    holder.close()


def test_a_full_disk_at_open_keeps_the_file(filled, caplog, monkeypatch):
    connect = sqlite3.connect

    class Full:
        """A connection whose every write (and the switch to WAL) finds the disk full."""

        def __init__(self, *args, **kwargs):
            self.db = connect(*args, **kwargs)

        def execute(self, sql, *params):
            if re.match(r"\s*(PRAGMA journal_mode|BEGIN|INSERT|CREATE|UPDATE)", sql, re.I):
                raise sqlite3.OperationalError("database or disk is full")
            return self.db.execute(sql, *params)

        def close(self):
            self.db.close()

    monkeypatch.setattr(sqlite3, "connect", Full)
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        cache = RoundCache(filled, DIGEST, 3)
        cache.put("errand10", _result(10))
    monkeypatch.setattr(sqlite3, "connect", connect)
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "full" in warnings[0], warnings
    assert not _asides(filled) and _rows(filled) == {f"errand{k}" for k in range(10)}
    assert cache.get("errand10") is not None  # kept in memory
    cache.close()


def test_a_full_disk_while_writing_skips_the_write_and_keeps_the_file(filled, caplog):
    cache = RoundCache(filled, DIGEST, 3)
    pages = cache._db.execute("PRAGMA page_count").fetchone()[0]
    cache._db.execute(f"PRAGMA max_page_count = {pages}")  # not one page more: disk full
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        for k in range(10, 60):
            cache.put(f"errand{k:04d}-" + "x" * 500, _result(k))
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "full" in warnings[0], warnings
    clear_memory()
    assert all(cache.get(f"errand{k}") is not None for k in range(10))  # still read from disk
    cache.close()
    assert not _asides(filled) and {f"errand{k}" for k in range(10)} <= _rows(filled)


HOLD = """
import sqlite3, sys
db = sqlite3.connect(sys.argv[1])
db.execute("SELECT COUNT(*) FROM rounds").fetchone()
print("open", flush=True)
sys.stdin.read()
"""


def _garble(path: Path) -> None:
    with open(path, "r+b") as fh:
        fh.write(b"this is no SQLite header" * 4)


def test_a_damaged_cache_open_in_another_process_is_left_alone(filled, caplog):
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(filled)], stdin=subprocess.PIPE, stdout=subprocess.PIPE
    )
    try:
        assert holder.stdout.readline().strip() == b"open"
        inodes = _inodes(filled)
        assert len(inodes) == 3  # the database, its -wal and -shm
        _garble(filled)
        with caplog.at_level(logging.WARNING, logger="factory3d"):
            cache = RoundCache(filled, DIGEST, 3)
        assert _inodes(filled) == inodes and not _asides(filled)  # the same files, in place
        warnings = _warnings(caplog)
        assert len(warnings) == 1 and "in use" in warnings[0], warnings
        cache.put("errand10", _result(10))  # in memory
        assert cache.get("errand10") is not None
        cache.close()
    finally:
        holder.stdin.close()
        holder.wait(60)


def test_a_damaged_cache_open_in_this_process_is_left_alone(filled, caplog):
    first = RoundCache(filled, DIGEST, 3)
    first.get("errand0")
    inodes = _inodes(filled)
    assert len(inodes) == 3
    _garble(filled)
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        second = RoundCache(filled, DIGEST, 3)
    assert _inodes(filled) == inodes and not _asides(filled)
    assert len(_warnings(caplog)) == 1
    second.close()
    first.close()


def test_a_garbage_file_is_still_moved_aside_and_never_over_an_earlier_one(filled, caplog):
    _garble(filled)
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        cache = RoundCache(filled, DIGEST, 3)
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "damaged" in warnings[0] and ".bad" in warnings[0], warnings
    aside = filled.with_name(filled.name + ".bad")
    assert aside.read_bytes().startswith(b"this is no SQLite header")
    cache.put("errand10", _result(10))
    assert _rows(filled) == {"errand10"}  # rebuilt
    cache.close()
    _garble(filled)  # damaged again: the first file set aside is not overwritten
    RoundCache(filled, DIGEST, 3).close()
    mains = [p for p in _asides(filled) if not p.name.endswith(("-wal", "-shm"))]
    assert len(mains) == 2 and aside.read_bytes().startswith(b"this is no SQLite")


def test_a_foreign_sqlite_file_is_left_as_it_is(tmp_path, caplog):
    path = tmp_path / "theirs.sqlite"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE notes (body TEXT)")
        db.execute("INSERT INTO notes VALUES ('precious')")
    db.close()
    before = path.read_bytes()
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        cache = RoundCache(path, DIGEST, 3)
    cache.put("errand0", _result(0))
    cache.close()
    assert path.read_bytes() == before and not _asides(path)
    assert cache.refused and len(_warnings(caplog)) == 1


# -- 4. a full disk ends a run with one line ---------------------------------------------------------
@pytest.mark.parametrize("target", ["curves.png", "checkpoint.pt"])
def test_a_full_disk_at_the_end_of_a_run_is_one_line(capfd, tmp_path, monkeypatch, target):
    out = tmp_path / "run"
    replace = os.replace
    seen = []

    def full(src, dst, **kw):  # the last write of ``target`` finds the disk full
        if Path(dst).name == target:
            seen.append(dst)
            if target == "curves.png" or len(seen) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return replace(src, dst, **kw)

    monkeypatch.setattr(os, "replace", full)
    args = tiny_train("comp2", out, *FAST)
    args[args.index("--updates") + 1] = "2"
    code, err = _cli(capfd, *args)
    monkeypatch.setattr(os, "replace", replace)
    line = _one_line(err)
    assert code == 2 and target in line and "No space left on device" in line, line
    assert not list(out.glob(".*.tmp*")) and not list(out.glob("*.tmp*"))  # no half files
    state = load_checkpoint(out / "checkpoint.pt")  # the last good checkpoint, whole
    assert state["update"] == (2 if target == "curves.png" else 1)
    rows = RunDir(out).read_metrics()
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert "updates = 2" in (out / "config.toml").read_text()
    code, err = _cli(capfd, "train", "--out", out, "--resume", "--quiet")  # and it resumes
    assert code == 0, err
    assert load_checkpoint(out / "checkpoint.pt")["update"] == 2 and (out / "curves.png").exists()


def test_a_rename_is_followed_by_a_directory_fsync(tmp_path, monkeypatch):
    from qmarl.io import atomic_write_bytes

    events = []
    fsync, replace = os.fsync, os.replace

    def record_fsync(fd):
        events.append(("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file",))
        return fsync(fd)

    def record_replace(src, dst, **kw):
        events.append(("replace", Path(dst).name))
        return replace(src, dst, **kw)

    monkeypatch.setattr(os, "fsync", record_fsync)
    monkeypatch.setattr(os, "replace", record_replace)
    atomic_write_bytes(tmp_path / "x.bin", b"data")
    assert events == [("fsync-file",), ("replace", "x.bin"), ("fsync-dir",)], events


def test_curves_go_through_the_atomic_writer(tmp_path, monkeypatch, good_run):
    import qmarl.run.rundir as runlog

    written = []
    real = runlog.atomic_write_bytes

    def record(path, data):
        written.append(Path(path).name)
        return real(path, data)

    monkeypatch.setattr(runlog, "atomic_write_bytes", record)
    runlog.plot_curves(RunDir(good_run).read_metrics(), tmp_path / "curves.png", title="t")
    assert written == ["curves.png"]
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.png"]

"""``qmarl physics merge``: rounds simulated on another node become hits here, bit for bit;
rows of another model digest, damaged rows and foreign files are refused; nothing of either
file is lost."""

import hashlib
import sqlite3

import numpy as np
import pytest

import factory3d
from factory3d.rounds.cache import clear_memory
from qmarl.cli import main

SMALL = ["--scenario", "lcd_factory", "--n-amrs", "2"]


def _env(path):
    return factory3d.make_env("lcd_factory", n_amrs=2, physics_cache=str(path))


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def caches(tmp_path):
    """Ours with joint errand 0; theirs with 0, 1, 2 (2 damaged) and a row of another digest."""
    ours, theirs = tmp_path / "ours.sqlite", tmp_path / "theirs.sqlite"
    env = _env(ours)
    env.run_errand(*env.joint_errand(0))
    env.close()
    env = _env(theirs)
    keys = [env.round_key(*env.joint_errand(k)) for k in range(3)]
    results = [env.run_errand(*env.joint_errand(k))[0] for k in range(3)]
    digest, n = env.physics.cache.digest, env.n
    env.close()
    other = factory3d.RoundCache(theirs, "f" * 64, n)  # another plan or code version
    other.put(keys[1], results[1])
    other.close()
    with sqlite3.connect(theirs) as db:  # a flipped digit: its checksum no longer holds
        db.execute(
            "UPDATE rounds SET result = replace(result, '\"steps\":', '\"steps\":1') "
            "WHERE digest = ? AND errand = ?",
            (digest, keys[2]),
        )
    db.close()
    clear_memory()  # every lookup below comes from a file
    return ours, theirs, keys, results, digest, n


def test_merge_copies_verified_rows_and_refuses_foreign_and_damaged_ones(caches, capfd):
    ours, theirs, keys, results, digest, n = caches
    before = _sha(theirs)
    capfd.readouterr()
    assert main(["physics", "merge", str(theirs), "--physics-cache", str(ours), *SMALL]) == 0
    out = capfd.readouterr().out
    assert "1 rounds added, 1 damaged rows refused" in out, out
    assert _sha(theirs) == before  # the other file is only read
    clear_memory()
    merged = factory3d.RoundCache(ours, digest, n)
    assert merged.keys() == {keys[0], keys[1]}  # 0 was ours, 1 came in, 2 was damaged
    got = merged.get(keys[1])
    for field in ("travel_time", "distance", "wait_time", "timed_out"):
        a, b = getattr(got, field), getattr(results[1], field)
        assert a.dtype == b.dtype and np.array_equal(a, b)  # the same bits
    assert got.steps == results[1].steps and got.sim_time == results[1].sim_time
    merged.close()
    foreign = factory3d.RoundCache(ours, "f" * 64, n)
    assert len(foreign) == 0  # the other digest's row stayed out
    foreign.close()
    # merging again adds nothing; a round merged in is a hit for the environment
    capfd.readouterr()
    assert main(["physics", "merge", str(theirs), "--physics-cache", str(ours), *SMALL]) == 0
    assert "0 rounds added" in capfd.readouterr().out
    clear_memory()
    env = _env(ours)
    result, cached = env.run_errand(*env.joint_errand(1))
    env.close()
    assert cached and np.array_equal(result.travel_time, results[1].travel_time)


@pytest.mark.parametrize("content", [b"not a database at all, just bytes" * 100, "other-app"])
def test_a_foreign_file_is_refused_in_one_line_and_nothing_is_lost(
    caches, tmp_path, capfd, content
):
    ours, *_ = caches
    bad = tmp_path / "foreign.sqlite"
    if content == "other-app":  # SQLite, but another program's (or schema's) file
        with sqlite3.connect(bad) as db:
            db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
            db.execute("INSERT INTO meta VALUES ('app', 'someone else'), ('schema', '7')")
        db.close()
    else:
        bad.write_bytes(content)
    mine, theirs = _sha(ours), _sha(bad)
    capfd.readouterr()
    code = main(["physics", "merge", str(bad), "--physics-cache", str(ours), *SMALL])
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(bad) in err[0], err
    assert "not a physics cache" in err[0]
    assert _sha(bad) == theirs and _sha(ours) == mine
    assert not bad.with_name(bad.name + ".bad").exists()

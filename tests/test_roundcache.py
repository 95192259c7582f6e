"""The physics-round cache: rounds are pure functions, and a memoised round is the same bits."""

import logging
import multiprocessing as mp
import sqlite3

import numpy as np
import pytest

import factory3d
from factory3d import Errand, PhysicsRunner, RoundCache, Stop, load_scenario
from factory3d.rounds.cache import CACHE_FILE, clear_memory
from factory3d.rounds.physics import RoundResult


@pytest.fixture(autouse=True)
def _fresh_memory():
    """Each test starts without rounds memoised in this process by earlier tests."""
    clear_memory()


def assert_same(a: RoundResult, b: RoundResult) -> None:
    """Bit for bit: every array (values and dtype) and every other field."""
    for k in ("travel_time", "distance", "wait_time", "robot_contacts", "obstacle_contacts"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), (k, x, y)
    assert a.timed_out.dtype == b.timed_out.dtype and np.array_equal(a.timed_out, b.timed_out)
    assert (a.sim_time, a.steps, a.timeout_cause) == (b.sim_time, b.steps, b.timeout_cause)
    assert a.stop_order == b.stop_order and a.queue_order == b.queue_order


def recording(env):
    """Make ``env`` record the RoundResult of every round it drives."""
    seen = []
    run = env.physics.run_round

    def wrapped(errands, frame_callback=None):
        seen.append(run(errands, frame_callback))
        return seen[-1]

    env.physics.run_round = wrapped
    return seen


def actions_of(env, dest, qc, level=0):
    return {a: env.encode_action(int(dest[k]), level, int(qc[k])) for k, a in enumerate(env.agents)}


def test_same_joint_errand_is_bit_identical_at_any_round_episode_and_seed():
    dest, qc = np.array([0, 1, 1, 0, 1, 0]), np.array([1, 0, 1, 0, 0, 1])
    other = (np.array([1, 1, 0, 0, 1, 1]), np.array([0, 0, 0, 1, 1, 0]))
    results = []
    for seed, episodes in ((1, (3, 5)), (7, (11,))):
        env = factory3d.make_env("lcd_factory", seed=seed, physics_cache="off")
        seen = recording(env)
        for ep in episodes:
            env.reset(seed=ep)
            for t in range(3):
                # the errand in a different round each episode, after different others
                if t == ep % 3:
                    env.step(actions_of(env, dest, qc, level=t % 2))
                    results.append(seen[-1])
                else:
                    env.step(actions_of(env, *other))
    assert len(results) == 3
    assert not any(r.timed_out.any() for r in results)
    for r in results[1:]:
        assert_same(results[0], r)


@pytest.mark.parametrize(
    "name,drive,rounds",
    [
        ("lcd_factory", "planar", 3),
        ("lcd_factory_xl", "planar", 2),
        ("lcd_factory", "wheels", 1),
        ("lcd_factory_xl", "wheels", 1),
    ],
)
def test_cached_round_equals_simulated_round_bit_for_bit(tmp_path, name, drive, rounds):
    path = tmp_path / "c.sqlite"
    plain = factory3d.make_env(name, drive=drive, physics_cache="off", seed=0)
    writer = factory3d.make_env(name, drive=drive, physics_cache=str(path), seed=0)
    rng = np.random.default_rng(13)
    errands = [
        (rng.integers(plain.m, size=plain.n), rng.integers(2, size=plain.n)) for _ in range(rounds)
    ]
    truth = [plain.run_errand(d, q) for d, q in errands]
    assert not any(cached for _, cached in truth)  # "off" never caches
    first = [writer.run_errand(d, q) for d, q in errands]
    assert not any(cached for _, cached in first)  # a cold cache simulates
    writer.close()
    clear_memory()  # the next lookups must come from the file
    reader = factory3d.make_env(name, drive=drive, physics_cache=str(path), seed=5)
    for (d, q), (want, _), (sim, _) in zip(errands, truth, first, strict=True):
        got, cached = reader.run_errand(d, q)
        assert cached
        assert_same(want, sim)
        assert_same(want, got)


def test_repeated_joint_errands_hit_and_infos_do_not_say_so(tmp_path, caplog):
    env = factory3d.make_env("lcd_factory", physics_cache=str(tmp_path / "c.sqlite"), seed=0)
    env.reset(seed=0)
    # rounds 2 and 3 repeat round 0's joint errand with other quantities: hits
    plans = [(0, 0), (1, 1), (0, 1), (0, 0)]  # (errand, level)
    errand = [(np.zeros(6, int), np.zeros(6, int)), (np.ones(6, int), np.ones(6, int))]
    cached, facts = [], []
    for e, level in plans:
        _, _, _, _, infos = env.step(actions_of(env, *errand[e], level=level))
        cached.append(env.physics.last_cached)
        facts.append(infos["amr_0"]["factory"])
    assert cached == [False, False, True, True]
    # how a round was computed is not a result: infos are the same either way
    assert not any("cache" in key for f in facts for key in f)
    physics = ("sim_time", "timed_out", "timeout_cause", "robot_contacts", "obstacle_contacts")
    assert [facts[3][k] for k in physics] == [facts[0][k] for k in physics]
    with caplog.at_level("INFO", logger="factory3d"):
        env.close()  # it goes to the log instead
    assert "2 round(s) simulated, 2 from the cache" in caplog.text


def test_changed_floor_plan_drive_fleet_or_timeout_misses(tmp_path):
    sc = load_scenario("lcd_factory")
    digests = {
        PhysicsRunner(sc, drive="planar").digest,
        PhysicsRunner(sc, drive="wheels").digest,
        PhysicsRunner(load_scenario("lcd_factory", n_amrs=5), drive="planar").digest,
        PhysicsRunner(load_scenario("lcd_factory_xl"), drive="planar").digest,
    }
    assert len(digests) == 4
    assert PhysicsRunner(sc, drive="planar").digest in digests  # deterministic
    # the same plan with one machine moved by 10 cm
    text = factory3d.builtin_path("lcd_factory").read_text()
    old = 'name="color_filter_process" class="machine" pos="-3.5 7 0.9"'
    assert old in text
    plan = tmp_path / "edited.xml"
    plan.write_text(text.replace(old, old.replace("-3.5", "-3.4")))
    assert PhysicsRunner(load_scenario(str(plan)), drive="planar").digest not in digests
    # a warm cache for the default plan does not answer the wheels drive or a new time-out
    path = str(tmp_path / "c.sqlite")
    planar = factory3d.make_env("lcd_factory", physics_cache=path)
    dest, qc = np.zeros(6, int), np.zeros(6, int)
    planar.run_errand(dest, qc)
    assert planar.run_errand(dest, qc)[1]
    wheels = factory3d.make_env("lcd_factory", drive="wheels", physics_cache=path, n_amrs=1)
    assert not wheels.run_errand(dest[:1], qc[:1])[1]
    planar.physics.timeout = 500.0
    assert not planar.run_errand(dest, qc)[1]


def _fill(tmp_path, n=2):
    """A cache file with ``n`` simulated rounds of the 2-AMR default plan; their results."""
    path = tmp_path / CACHE_FILE
    env = factory3d.make_env("lcd_factory", n_amrs=2, physics_cache=str(path))
    errands = [(np.array([k % 2, 1]), np.array([0, k // 2])) for k in range(n)]
    results = [env.run_errand(d, q)[0] for d, q in errands]
    env.close()
    clear_memory()
    return path, errands, results


@pytest.mark.parametrize("damage", ["truncated", "text", "foreign sqlite", "old schema"])
def test_damaged_file_is_moved_aside_and_rebuilt_a_foreign_one_left_alone(tmp_path, caplog, damage):
    path, errands, results = _fill(tmp_path)
    if damage == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
    elif damage == "text":
        path.write_text("not a database\n" * 100)
    elif damage == "foreign sqlite":
        path.unlink()
        db = sqlite3.connect(path)
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
        db.execute("INSERT INTO meta VALUES ('app', 'somebody else')")
        db.commit()
        db.close()
    else:
        db = sqlite3.connect(path)
        db.execute("UPDATE meta SET value = '0' WHERE key = 'schema'")
        db.commit()
        db.close()
    damaged = damage in ("truncated", "text")  # fails SQLite's integrity check
    before = path.read_bytes()
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        env = factory3d.make_env("lcd_factory", n_amrs=2, physics_cache=str(path))
    warnings = [r.getMessage() for r in caplog.records if "physics cache" in r.getMessage()]
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert ("is damaged" if damaged else "not this version's") in warnings[0]
    assert (tmp_path / (CACHE_FILE + ".bad")).exists() == damaged
    for (d, q), want in zip(errands, results, strict=True):
        got, cached = env.run_errand(d, q)
        assert not cached  # nothing was taken from the refused file
        assert_same(want, got)
    env.close()
    clear_memory()
    again = factory3d.make_env("lcd_factory", n_amrs=2, physics_cache=str(path))
    for (d, q), want in zip(errands, results, strict=True):
        got, cached = again.run_errand(d, q)
        assert cached == damaged  # the rebuilt file serves them; a foreign one is never used
        assert_same(want, got)
    again.close()
    if not damaged:
        assert path.read_bytes() == before  # another program's (or version's) file: untouched


def test_tampered_row_is_ignored_and_resimulated(tmp_path, caplog):
    path, errands, results = _fill(tmp_path, n=1)
    db = sqlite3.connect(path)
    text = db.execute("SELECT result FROM rounds").fetchone()[0]
    db.execute("UPDATE rounds SET result = ?", (text.replace('"travel_time"', '"travel_time" '),))
    db.commit()
    db.close()
    env = factory3d.make_env("lcd_factory", n_amrs=2, physics_cache=str(path))
    with caplog.at_level(logging.WARNING, logger="factory3d"):
        got, cached = env.run_errand(*errands[0])
    assert not cached and "damaged row" in caplog.text
    assert_same(results[0], got)
    clear_memory()
    assert env.run_errand(*errands[0])[1]  # rewritten with the simulated result


def _writer(path: str, digest: str, offset: int, count: int, barrier) -> None:
    cache = RoundCache(path, digest, 3)
    barrier.wait()
    for k in range(offset, offset + count):
        cache.put(f"errand{k}", _synthetic(k))
    cache.close()


def _synthetic(k: int) -> RoundResult:
    x = np.array([k, k + 0.1, k / 7])
    return RoundResult(x, x * 2, x / 3, np.array([0, k % 2, k % 2]), np.zeros(3, int),
                       np.zeros(3, bool), float(k), k * 10)  # fmt: skip


def test_two_processes_writing_one_cache_lose_nothing(tmp_path):
    path, digest = str(tmp_path / CACHE_FILE), "d" * 64
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(2)
    # overlapping ranges: 0..399 and 200..599, written at the same time
    procs = [ctx.Process(target=_writer, args=(path, digest, o, 400, barrier)) for o in (0, 200)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
        assert p.exitcode == 0
    clear_memory()
    cache = RoundCache(path, digest, 3)
    assert len(cache) == 600
    for k in (0, 199, 200, 399, 400, 599):
        assert_same(cache.get(f"errand{k}"), _synthetic(k))


def test_off_never_touches_the_disk(tmp_path, monkeypatch):
    home, xdg = tmp_path / "home", tmp_path / "xdg"
    home.mkdir()
    xdg.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_CACHE_HOME", str(xdg))
    monkeypatch.delenv(factory3d.CACHE_ENV, raising=False)
    for kwargs in ({"physics_cache": "off"}, {}):
        if not kwargs:
            monkeypatch.setenv(factory3d.CACHE_ENV, "off")
        env = factory3d.make_env("lcd_factory", n_amrs=2, seed=0, **kwargs)
        assert env.physics.cache is None
        env.reset(seed=0)
        for _ in range(2):
            env.step({a: 0 for a in env.agents})
            assert env.physics.last_cached is False
        env.close()
    assert list(home.iterdir()) == [] and list(xdg.iterdir()) == []
    # the default, for contrast, is the user cache dir
    monkeypatch.delenv(factory3d.CACHE_ENV)
    assert factory3d.resolve_cache_path(None) == xdg / "qmarl-factory" / CACHE_FILE
    env = factory3d.make_env("lcd_factory", n_amrs=2)
    env.run_errand([0, 0], [0, 0])
    assert (xdg / "qmarl-factory" / CACHE_FILE).exists()


def test_rendering_and_replayed_debug_events_bypass_the_cache(tmp_path):
    sc = load_scenario("lcd_factory", n_amrs=2)
    runner = PhysicsRunner(sc, drive="planar", frame_interval=1.0)
    runner.cache = RoundCache(tmp_path / CACHE_FILE, runner.digest, 2)
    errands = [Errand([Stop(sc.warehouses[0], 3.0), Stop(h, 3.0)]) for h in runner.homes]
    truth = runner.run_round(errands)
    frames = []
    again = runner.run_round(errands, frames.append)  # rendering: simulated, frames drawn
    assert not runner.last_cached and len(frames) > 10
    assert_same(truth, again)
    runner.run_round(errands)
    assert runner.last_cached
    # a stored round with a collision is looked up and reported as cached to the debug hook;
    # with replay_events it re-runs the physics once to report its events as they happen
    fake = _synthetic(1)
    fake.robot_contacts = np.array([1, 1])
    for k in ("travel_time", "distance", "wait_time", "obstacle_contacts", "timed_out"):
        setattr(fake, k, getattr(fake, k)[:2])
    runner.cache.put(runner.round_key(errands), fake)
    events = []
    runner.event_callback = lambda *a: events.append(a)
    assert runner.run_round(errands) is not None and runner.last_cached
    assert [e[:2] for e in events] == [("cached", [0, 1])]
    runner.run_round(errands)  # reported once per distinct round
    assert len(events) == 1 and runner.last_cached
    runner.reported.clear()
    runner.replay_events = True
    got = runner.run_round(errands)
    assert not runner.last_cached
    assert_same(truth, got)
    runner.event_callback = None
    assert_same(truth, runner.run_round(errands))  # the simulated result replaced the fake
    assert runner.last_cached


def test_warm_cli_fills_the_cache_and_training_then_only_hits(tmp_path, monkeypatch, capsys):
    from qmarl.cli import main

    monkeypatch.setenv(factory3d.CACHE_ENV, "off")  # restored after the CLI exports its flag
    path = str(tmp_path / "c.sqlite")
    small = ["--n-amrs", "2", "--physics-cache", path]
    assert main(["physics", "warm", *small, "--workers", "2", "--quiet"]) == 0
    assert "simulating 16 with 2 worker(s)" in capsys.readouterr().out
    assert main(["physics", "warm", *small, "--quiet"]) == 0  # nothing left to simulate
    assert "16 already in" in capsys.readouterr().out and len(_cache_rows(path)) == 16
    out = tmp_path / "run"
    argv = ["train", "--scheme", "comp4", "--updates", "2", "--episode-rounds", "3"]
    assert main([*argv, *small, "--out", str(out), "--no-debug-images"]) == 0
    # 2 updates x 2 environments x 3 rounds: each environment logs its 6 rounds as hits
    err = capsys.readouterr().err
    assert err.count("physics: 0 round(s) simulated, 6 from the cache") == 2, err
    assert "cache" not in (out / "metrics.csv").read_text()  # how, not what: not a result
    # the XL plan's space is refused with what to do instead; a --limit sample is not
    assert main(["physics", "warm", "--scenario", "lcd_factory_xl", "--physics-cache", path]) == 2
    err = capsys.readouterr().err
    assert "6^12 = 2,176,782,336 joint errands" in err and "--limit" in err
    assert "on demand" in err and len(err.strip().splitlines()) == 1
    xl = ["physics", "warm", "--scenario", "lcd_factory_xl", "--limit", "2", "--quiet"]
    assert main([*xl, "--physics-cache", path]) == 0
    assert len(_cache_rows(path)) == 18


def _cache_rows(path):
    db = sqlite3.connect(path)
    try:
        return db.execute("SELECT errand FROM rounds").fetchall()
    finally:
        db.close()


def test_a_time_out_is_imaged_once_then_looked_up(tmp_path, caplog):
    env = factory3d.make_env(
        "lcd_factory",
        n_amrs=2,
        debug_dir=str(tmp_path / "debug"),
        physics_cache=str(tmp_path / "c.sqlite"),
    )
    env.reset(seed=0)
    env.physics.timeout = 3.0  # every round times out: an event with a debug image
    cached = []
    for _ in range(4):
        _, _, _, _, infos = env.step({a: 0 for a in env.agents})
        assert infos["amr_0"]["factory"]["timed_out"]
        cached.append(env.physics.last_cached)
    # simulated once (its debug image drawn, the result stored), then a hit every time
    assert cached == [False, True, True, True]
    assert env.physics.rounds_simulated == 1 and env.physics.event_callback is not None
    assert len(env.debug_images) == 1 and "timeout" in env.debug_images[0]
    # another distinct round with a time-out still gets its own image
    env.step({a: 1 for a in env.agents})
    assert len(env.debug_images) == 2 and env.physics.rounds_simulated == 2
    env.close()
    # a later run on the warm cache looks both up, logging each once, and draws no image;
    # with debug_replay it simulates each once more to draw its image
    for replay, simulated in ((False, 0), (True, 2)):
        again = factory3d.make_env(
            "lcd_factory",
            n_amrs=2,
            debug_dir=str(tmp_path / f"debug{replay}"),
            physics_cache=str(tmp_path / "c.sqlite"),
            debug_replay=replay,
        )
        again.reset(seed=0)
        again.physics.timeout = 3.0
        with caplog.at_level("WARNING", logger="factory3d"):
            caplog.clear()
            for a in (0, 1, 0, 1):
                again.step({agent: a for agent in again.agents})
        assert again.physics.rounds_simulated == simulated
        assert len(again.debug_images) == simulated
        assert caplog.text.count("from the physics cache (no debug image") == 2 - simulated


def test_debug_images_stop_at_their_limit(tmp_path):
    env = factory3d.make_env(
        "lcd_factory", n_amrs=2, debug_dir=str(tmp_path / "debug"), max_debug_images=1
    )
    env.reset(seed=0)
    env.physics.timeout = 3.0
    for a in (0, 1, 4):  # three distinct joint errands (QC, another warehouse), each timing out
        env.step({agent: a for agent in env.agents})
    assert len(env.debug_images) == 1 and env.physics.event_callback is None


def test_the_digest_hashes_the_code_this_process_imported_not_the_files_on_disk_now(monkeypatch):
    # an edit of the controller while a run goes on must not file the run's rounds (computed by
    # the code it imported) under the edited code's digest
    from pathlib import Path

    import factory3d.rounds.keys as cache

    runner = PhysicsRunner(load_scenario("lcd_factory"), drive="planar")
    before = cache.model_digest(runner.model, "planar")
    names = [name for name, _ in cache._SOURCE_BYTES]
    assert "fleet/controller.py" in names and "floorplan/planner.py" in names

    def edited(self):
        return b"# edited\n"

    monkeypatch.setattr(Path, "read_bytes", edited)
    assert cache._source_files()[0][1] == b"# edited\n"  # what the disk would say now
    assert cache.model_digest(runner.model, "planar") == before

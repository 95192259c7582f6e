"""Reliability: SIGKILL at any moment loses nothing, SIGTERM stops cleanly, fuzzed floor plans
either load valid or fail with ScenarioError."""

import csv
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from factory3d import ScenarioError
from factory3d.floorplan.scenario import ASSETS, Scenario
from qmarl.run.rundir import load_checkpoint

CONFIG = (
    '[train]\nscheme = "comp2"\nupdates = 6\ncheckpoint_every = 2\nseed = 3\n'
    "[env]\nepisode_rounds = 2\n"
)


def _train(out: Path, config: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "qmarl",
            "train",
            "--config",
            str(config),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _whole_rows(path: Path) -> list[list[str]]:
    text = path.read_text()
    assert text.endswith("\n"), "metrics.csv ends in a partial row"
    rows = list(csv.reader(text.splitlines()))
    assert all(len(r) == len(rows[0]) for r in rows)
    return rows


def _rows(path: Path) -> int:
    """Whole data rows of a metrics.csv (0 while it does not exist)."""
    if not path.exists():
        return 0
    return max(0, path.read_text().count("\n") - 1)


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_uninterrupted(tmp_path):
    """Default checkpointing, a kill at a random moment (before the first row, between rows,
    before the first checkpoint of a rarely-checkpointing run), always followed by --resume."""
    config = tmp_path / "c.toml"
    config.write_text(CONFIG.replace("checkpoint_every = 2\n", "").replace("= 6", "= 4"))
    rare = tmp_path / "rare.toml"  # checkpoints after 100 updates: only metrics when killed
    rare.write_text(
        CONFIG.replace("checkpoint_every = 2", "checkpoint_every = 100").replace("= 6", "= 4")
    )
    ref = _train(tmp_path / "ref", config)
    assert ref.wait(300) == 0, ref.stderr.read()
    expected = (tmp_path / "ref" / "metrics.csv").read_text()
    assert _rows(tmp_path / "ref" / "metrics.csv") == 4
    rng = random.Random(15)
    kills = [(config, 0), (config, 1), (config, rng.randint(2, 3)), (rare, rng.randint(1, 3))]
    for k, (cfg, rows) in enumerate(kills):
        out = tmp_path / f"killed{k}"
        proc = _train(out, cfg)
        while _rows(out / "metrics.csv") < rows and proc.poll() is None:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        got = _rows(out / "metrics.csv")
        if got:
            _whole_rows(out / "metrics.csv")
        checkpoint = out / "checkpoint.pt"
        had_checkpoint = checkpoint.exists()
        assert had_checkpoint or cfg is rare or got <= 1, "no checkpoint after whole updates"
        if had_checkpoint:
            done = load_checkpoint(checkpoint)["update"]  # never a corrupt checkpoint
            assert cfg is rare or done >= got - 1, "more than one update of work lost"
        out.mkdir(exist_ok=True)
        (out / ".checkpoint.pt.cut.tmp").write_bytes(b"half a checkpoint")  # as a kill mid-write
        resumed = _train(out, cfg, "--resume")
        stdout, stderr = resumed.communicate(timeout=300)
        assert resumed.returncode == 0, stderr
        if not had_checkpoint:
            assert "starting from update 0" in stdout, (k, got, stdout)
        assert (out / "metrics.csv").read_text() == expected, (k, got)
        assert not list(out.glob(".*.tmp"))  # no temp files left behind


@pytest.mark.slow
def test_sigterm_stops_after_a_checkpoint_and_says_how_to_resume(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text(CONFIG.replace("updates = 6", "updates = 200"))
    proc = _train(tmp_path / "run", config)
    metrics = tmp_path / "run" / "metrics.csv"
    for _ in range(600):  # wait until training runs (the handler is installed), however slow
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert "Resume with: qmarl train --out" in out + err
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    rows = _whole_rows(tmp_path / "run" / "metrics.csv")
    assert 1 <= state["update"] < 200 and len(rows) - 1 == state["update"]


BASE = (ASSETS / "lcd_factory.xml").read_text()
SITES = re.findall(r'<site name="([^"]+)"[^>]*/>', BASE)
GEOMS = re.findall(
    r'<geom name="((?:column|w1_rack|w2_rack|qc_bench|defect_bin|module)[^"]*)"[^>]*/>', BASE
)


def _mutate(text: str, ops) -> str:
    for op, name, x, y, cap in ops:
        if op == "move_site" and name in SITES:
            text = re.sub(
                rf'(<site name="{re.escape(name)}"[^>]*?pos=")[^"]+(")',
                rf"\g<1>{x:.2f} {y:.2f} 0.01\2",
                text,
                count=1,
            )
        elif op == "delete_site" and name in SITES:
            text = re.sub(rf'<site name="{re.escape(name)}"[^>]*/>', "", text, count=1)
        elif op == "duplicate_site" and name in SITES:
            line = re.search(rf'<site name="{re.escape(name)}"[^>]*/>', text)
            if line:
                text = text.replace(line.group(0), line.group(0) * 2, 1)
        elif op == "move_geom" and name in GEOMS:
            text = re.sub(
                rf'(<geom name="{re.escape(name)}"[^>]*?pos=")([^ ]+) ([^ ]+)',
                rf"\g<1>{x:.2f} {y:.2f}",
                text,
                count=1,
            )
        elif op == "delete_geom" and name in GEOMS:
            text = re.sub(rf'<geom name="{re.escape(name)}"[^>]*/>', "", text, count=1)
        elif op == "capacity":
            text = re.sub(
                r'(<numeric name="capacity:W1" data=")[^"]+', rf"\g<1>{cap:g}", text, count=1
            )
    return text


MUTATION = st.tuples(
    st.sampled_from(
        ["move_site", "delete_site", "duplicate_site", "move_geom", "delete_geom", "capacity"]
    ),
    st.sampled_from(SITES + GEOMS),
    st.floats(-16, 16),
    st.floats(-11, 11),
    st.floats(-500, 3000),
)


@pytest.mark.slow
@settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(ops=st.lists(MUTATION, min_size=1, max_size=3))
def test_fuzzed_floor_plans_load_valid_or_raise_scenario_error(tmp_path, ops):
    path = tmp_path / f"fuzz{random.random()}.xml"
    path.write_text(_mutate(BASE, ops))
    try:
        sc = Scenario.from_mjcf(path)
    except ScenarioError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return
    finally:
        os.unlink(path)
    planner, home = sc.planner, sc.spawns[0]
    for st_ in sc.stations:
        if st_.kind != "pickup" and st_ is not home:
            assert planner.reachable(home.exit, st_.entry) and planner.reachable(
                st_.exit, home.entry
            )

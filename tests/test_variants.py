"""The default plan's variants (``assets/mjcf/variants/``) and ``qmarl evaluate --scenario``:
each variant is the default plan with one stated change, the fleet finishes its rounds there,
a trained policy plays it, and a plan with another fleet or warehouses is refused in one line."""

import json
from pathlib import Path

import numpy as np
import pytest

from factory3d import PhysicsRunner, load_scenario
from factory3d.rounds.errands import jam_errands, random_errands
from qmarl.cli import main

VARIANTS = Path(__file__).resolve().parents[1] / "assets" / "mjcf" / "variants"
NAMES = ("door_closed", "columns_moved", "capacities", "warehouse_moved", "qc_moved")


def _footprints(sc) -> dict[str, tuple]:
    return {f.name: f.bounds() for f in sc.footprints}


@pytest.fixture(scope="module")
def default():
    return load_scenario("lcd_factory")


@pytest.mark.parametrize("name", NAMES)
def test_each_variant_is_the_default_plan_with_its_one_change(default, name):
    sc = load_scenario(str(VARIANTS / f"{name}.xml"))
    assert (sc.n_amrs, sc.n_warehouses) == (default.n_amrs, default.n_warehouses) == (6, 2)
    own, base = _footprints(sc), _footprints(default)
    moved = {g for g in own.keys() & base.keys() if not np.allclose(own[g], base[g])}
    added, removed = own.keys() - base.keys(), base.keys() - own.keys()
    changed = {k for k in sc.constants if sc.constants[k] != default.constants[k]}
    changed |= {
        w.name
        for w, b in zip(sc.warehouses, default.warehouses, strict=True)
        if w.capacity != b.capacity
    }
    w2 = {s.name: s.pos for s in sc.warehouses}["W2"]
    w2_base = {s.name: s.pos for s in default.warehouses}["W2"]
    want = {
        "door_closed": (set(), {"door_north_closed"}, set(), set()),
        "columns_moved": (
            {"column_a1", "column_a2", "column_b1", "column_b2"},
            set(),
            set(),
            set(),
        ),
        "capacities": (set(), set(), set(), {"W1", "W2", "amr_capacity"}),
        "warehouse_moved": ({"w2_rack_a", "w2_rack_b"}, set(), set(), set()),
        "qc_moved": ({"qc_bench", "defect_bin"}, set(), {"b_rack_south"}, set()),
    }[name]
    assert (moved, added, removed, changed) == want
    assert np.allclose(w2, w2_base) == (name != "warehouse_moved")
    for station in ("qc", "defect"):
        same = np.allclose(getattr(sc, station).pos, getattr(default, station).pos)
        assert same == (name != "qc_moved")


@pytest.mark.parametrize("name", NAMES)
def test_the_fleet_finishes_a_jam_and_a_random_round_on_each_variant(name):
    sc = load_scenario(str(VARIANTS / f"{name}.xml"))
    runner = PhysicsRunner(sc, drive="planar")
    for errands in (jam_errands(sc, runner), random_errands(sc, runner, np.random.default_rng(1))):
        res = runner.run_round(errands)
        assert not res.timed_out.any(), res.timeout_cause
        assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("variants") / "run"
    args = ["train", "--scheme", "proposed", "--drive", "abstract", "--updates", "2"]
    assert main([*args, "--teacher", "none", "--out", str(out), "--quiet"]) == 0
    return out


def _evaluate(run, capsys, *extra) -> dict:
    argv = ["evaluate", str(run), "--episodes", "2", "--mode", "greedy", "--json", *extra]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_a_run_is_evaluated_on_a_variant_with_the_variants_own_numbers(run, capsys):
    own = _evaluate(run, capsys)
    other = _evaluate(run, capsys, "--scenario", str(VARIANTS / "capacities.xml"))
    assert own["scenario"] == "lcd_factory" and other["scenario"].endswith("capacities.xml")
    # the same policy and seeds; the variant's smaller W1 and AMRs change what happens
    assert own["metrics"]["total_reward"]["mean"] != other["metrics"]["total_reward"]["mean"]
    again = _evaluate(run, capsys, "--scenario", str(VARIANTS / "capacities.xml"))
    assert again == other


def test_a_plan_with_other_warehouses_is_refused_in_one_line(run, capsys):
    assert main(["evaluate", str(run), "--episodes", "1", "--scenario", "lcd_factory_xl"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--scenario lcd_factory_xl" in err and "as many AMRs and warehouses" in err
    assert main(["evaluate", str(run), "--episodes", "1", "--scenario", "missing.xml"]) == 2
    assert "missing.xml" in capsys.readouterr().err

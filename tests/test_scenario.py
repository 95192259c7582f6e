"""Scenario parsing and validation: good plans load, each bad plan names file and element."""

import numpy as np
import pytest
from plan_helpers import mutated_plan

from factory3d import ScenarioError, list_scenarios, load_scenario
from factory3d.floorplan.scenario import Scenario


@pytest.mark.parametrize(
    "name,m,n,poses", [("lcd_factory", 2, 6, 6), ("lcd_factory_xl", 3, 12, 24)]
)
def test_builtin_plans_load_with_their_stations(name, m, n, poses):
    sc = load_scenario(name)
    assert name in list_scenarios()
    assert (sc.n_warehouses, sc.n_amrs, len(sc.spawns)) == (m, n, poses)
    assert {s.kind for s in sc.stations} == {"pickup", "warehouse", "qc", "defect", "spawn"}
    assert all(w.capacity > 0 for w in sc.warehouses)
    x0, y0, x1, y1 = sc.bounds
    assert 25 <= x1 - x0 <= 45 and 15 <= y1 - y0 <= 30


def test_default_plan_constants_and_capacities():
    sc = load_scenario("lcd_factory")
    assert [w.capacity for w in sc.warehouses] == [2000.0, 2000.0]
    assert sc.constants["amr_capacity"] == 500 and sc.constants["lcd_weight"] == 6
    assert sc.constants["episode_rounds"] == 30 and sc.constants["tau_qual"] == 3


BAD = {
    "malformed XML": ("</worldbody>", "</worldbdy>", "malformed XML"),
    "missing QC bay": (
        '<site name="qc" class="station" pos="-5 -6.9 0.01" euler="0 0 0" rgba="0.8 0.3 0.8 0.6"/>',
        "",
        "no <site name='qc'>",
    ),
    "duplicate name (MuJoCo)": ('<site name="defect"', '<site name="qc"', "repeated name 'qc'"),
    "duplicate station name": (
        '<site name="defect"',
        '<site name="warehouse:qc" ',
        "duplicate station name 'qc'",
    ),
    "unknown station kind": (
        '<site name="defect"',
        '<site name="charger:1"',
        "unknown station kind 'charger'",
    ),
    "station in an obstacle": (
        '<site name="qc" class="station" pos="-5 -6.9 0.01"',
        '<site name="qc" class="station" pos="-10.5 7 0.01"',
        "<site name='qc'>.*inside or touching geom 'tft_array_process'",
    ),
    "unreachable dock": (
        '<geom name="lane_marking"',
        '<geom name="fence" class="wall" pos="12.3 1.8 1" size="2.6 0.1 1"/><geom name="fence2" class="wall" pos="12.3 6.6 1" size="2.6 0.1 1"/><geom name="fence3" class="wall" pos="9.8 4.2 1" size="0.1 2.3 1"/><geom name="lane_marking"',
        "<site name='warehouse:W2'>: unreachable",
    ),
    "overlapping spawn poses": (
        '<site name="spawn:1" class="station" pos="-10.25 0 0.01"',
        '<site name="spawn:1" class="station" pos="-11.5 0 0.01"',
        "<site name='spawn:1'>: overlaps <site name='spawn:0'>",
    ),
    "more AMRs than spawns": (
        '<numeric name="n_amrs" data="6"/>',
        '<numeric name="n_amrs" data="8"/>',
        "n_amrs = 8 but the floor plan has only 6",
    ),
    "zero capacity": (
        '<numeric name="capacity:W1" data="2000"/>',
        '<numeric name="capacity:W1" data="0"/>',
        "capacity:W1.*must be positive",
    ),
    "negative capacity": (
        '<numeric name="capacity:W2" data="2000"/>',
        '<numeric name="capacity:W2" data="-5"/>',
        "capacity:W2.*must be positive",
    ),
    "capacity of no warehouse": (
        '<numeric name="capacity:W2" data="2000"/>',
        '<numeric name="capacity:W2" data="2000"/><numeric name="capacity:W9" data="10"/>',
        "capacity:W9.*no <site name='warehouse:W9'>",
    ),
    "unknown constant": (
        '<numeric name="b_max" data="200"/>',
        '<numeric name="b_mx" data="200"/>',
        "b_mx.*unknown scenario constant",
    ),
    "constant out of range": (
        '<numeric name="episode_rounds" data="30"/>',
        '<numeric name="episode_rounds" data="0"/>',
        "episode_rounds.*must be an integer in",
    ),
    "huge obstacle": (
        '<geom name="column_a1" class="column" pos="-8 -4.5 1.5" size="0.3 1.5"/>',
        '<geom name="column_a1" class="column" pos="-8 -4.5 1.5" size="1e6 1.5"/>',
        "column_a1.*beyond",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_floor_plans_raise_scenario_error_naming_the_element(tmp_path, case):
    old, new, pattern = BAD[case]
    path = mutated_plan(tmp_path, old, new)
    with pytest.raises(ScenarioError, match=pattern) as err:
        Scenario.from_mjcf(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message


def test_n_amrs_override_and_its_bounds():
    assert load_scenario("lcd_factory", n_amrs=2).n_amrs == 2
    with pytest.raises(ScenarioError, match="n_amrs = 7"):
        load_scenario("lcd_factory", n_amrs=7)
    with pytest.raises(ScenarioError, match="n_amrs must be an integer"):
        load_scenario("lcd_factory", n_amrs=0)


def test_missing_file_and_unknown_name():
    with pytest.raises(ScenarioError, match="not found"):
        Scenario.from_mjcf("/nonexistent/plan.xml")
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        load_scenario("nope")


def test_the_documented_minimal_plan_is_valid(tmp_path):
    import re
    from pathlib import Path

    doc = (Path(__file__).parent.parent / "docs" / "scenarios.md").read_text()
    xml = re.search(r"```xml\n(.*?)```", doc, re.S).group(1)
    path = tmp_path / "tiny.xml"
    path.write_text(xml)
    sc = Scenario.from_mjcf(path)
    assert (sc.n_amrs, sc.n_warehouses, sc.warehouses[0].capacity) == (2, 1, 1500.0)


def test_mesh_obstacles_use_their_trimesh_footprint(tmp_path):
    # a mesh prism of 2 m x 2 m around the QC bay: its footprint must block the station
    verts = " ".join(
        f"{x} {y} {z}" for z in (0, 1) for x, y in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    )
    old = '<geom name="lane_marking"'
    new = '<geom name="crate" type="mesh" mesh="crate" pos="-5 -6.9 0"/><geom name="lane_marking"'
    path = mutated_plan(tmp_path, old, new)
    text = path.read_text().replace("<asset>", f'<asset><mesh name="crate" vertex="{verts}"/>', 1)
    path.write_text(text)
    with pytest.raises(ScenarioError, match="<site name='qc'>.*touching geom 'crate'"):
        Scenario.from_mjcf(path)
    sc = Scenario.from_mjcf(path, validate=False)
    crate = next(f for f in sc.footprints if f.name == "crate")
    lo, hi = crate.polygon.min(0), crate.polygon.max(0)
    assert np.allclose(lo, [-6, -7.9], atol=1e-6) and np.allclose(hi, [-4, -5.9], atol=1e-6)

"""The paper's own factory (``drive = "abstract"``): the same env, eq. 3's delay, no MuJoCo."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from factory3d import ActionError, ScenarioError, make_env
from factory3d.floorplan.numbers import FactoryNumbers
from factory3d.floorplan.scenario import Scenario
from qmarl.cli import main

CASES = [("lcd_factory", {}), ("lcd_factory_xl", {}), ("lcd_factory", {"observation": "paper"})]


@pytest.mark.parametrize("scenario,kw", CASES)
def test_pettingzoo_suites(scenario, kw):
    parallel_api_test(make_env(scenario, drive="abstract", episode_rounds=4, **kw), num_cycles=4)
    parallel_seed_test(
        lambda: make_env(scenario, drive="abstract", episode_rounds=3, **kw), num_cycles=3
    )


def test_an_episode_and_a_frame_never_import_mujoco():
    code = """
import json, sys
import factory3d
env = factory3d.make_env("lcd_factory_xl", drive="abstract", seed=0, render_mode="rgb_array")
env.reset(seed=1)
while env.agents:
    env.step({a: 5 for a in env.agents})
frame = env.render()
heavy = sorted(m for m in ("mujoco", "dm_control") if m in sys.modules)
print(json.dumps([heavy, list(frame.shape)]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    heavy, shape = json.loads(out.stdout.splitlines()[-1])
    assert heavy == [] and shape == [480, 640, 3]


def test_delay_is_exactly_eq3_and_a_round_is_one_time_step():
    env = make_env("lcd_factory", drive="abstract", seed=3)
    env.reset(seed=3)
    qc = np.array([1, 0, 1, 0, 0, 1])
    actions = {a: env.encode_action(k % 2, 1, int(qc[k])) for k, a in enumerate(env.agents)}
    _, _, _, _, infos = env.step(actions)
    u_d = np.array([infos[a]["u_d"] for a in env.possible_agents])
    assert np.array_equal(u_d, -(1.0 + 3.0 * qc))  # eq. 3, tau_qual = 3, bit for bit
    assert infos["amr_0"]["factory"]["processing_time"] == 6 + 3 * 3  # minutes, one per step
    assert infos["amr_0"]["factory"]["sim_time"] == 0.0  # nothing was simulated


def test_same_seed_same_load_dynamics_as_the_physics_factory():
    # the drive changes only the round's trips: loads, precisions and the other utilities
    # follow the same draws; the reward differs by w_d times the delay difference only
    abstract = make_env("lcd_factory", drive="abstract", n_amrs=3, seed=7)
    planar = make_env("lcd_factory", drive="planar", n_amrs=3, seed=7)
    for env in (abstract, planar):
        env.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(3):
        acts = {a: int(rng.integers(abstract.n_actions)) for a in abstract.agents}
        (_, ra, _, _, ia), (_, rp, _, _, ip) = abstract.step(acts), planar.step(acts)
        for key in ("amr_load", "warehouse_load", "precision", "warehouse_underflow"):
            assert ia["amr_0"]["factory"][key] == ip["amr_0"]["factory"][key]
        delay = sum(ia[a]["u_d"] - ip[a]["u_d"] for a in abstract.agents)
        assert ra["amr_0"] - rp["amr_0"] == pytest.approx(0.1 * delay, abs=1e-9)
        assert delay > 0  # a physical trip costs more than the paper's one step


def test_paper_observation_has_table_ii_sizes_and_is_a_subset_of_the_full_one():
    paper = make_env("lcd_factory", drive="abstract", observation="paper", seed=1)
    full = make_env("lcd_factory", drive="abstract", seed=1)
    assert paper.observation_space("amr_0").shape == (6,)  # Table II: observation 6
    assert paper.state_space.shape == (8,)  # Table II: state 8
    zp, _ = paper.reset(seed=2)
    zf, _ = full.reset(seed=2)
    assert np.array_equal(zp["amr_4"], zf["amr_4"][:6])
    s = full.state()
    assert np.array_equal(paper.state(), np.concatenate([s[:6], s[12:14]]))


def test_readings_change_the_utilities_as_documented():
    def round_terms(**kw):
        env = make_env("lcd_factory", drive="abstract", seed=5, **kw)
        env.reset(seed=5)
        _, _, _, _, infos = env.step({a: env.encode_action(0, 1, 0) for a in env.agents})
        return infos

    base, literal, kg = (
        round_terms(),
        round_terms(precision_utility="paper"),
        round_terms(balance_units="kg"),
    )
    for a in base:
        assert literal[a]["u_q"] == pytest.approx(base[a]["u_q"] + 1.0)  # eq. 2 unshifted
        if base[a]["amr_underflow"] > 0:  # asked to convey 180 kg with less on board
            assert kg[a]["u_b"] == pytest.approx(base[a]["u_b"] * 500.0)  # kg, not capacities
            assert kg[a]["u_b"] == pytest.approx(-base[a]["amr_underflow"])
    assert any(base[a]["amr_underflow"] > 0 for a in base)
    assert literal["amr_0"]["factory"]["reward"] > base["amr_0"]["factory"]["reward"]


def test_numbers_match_the_compiled_plan_and_bad_files_get_one_line(tmp_path):
    for name in ("lcd_factory", "lcd_factory_xl"):
        nums, plan = FactoryNumbers.load(name), Scenario.builtin(name)
        assert nums.constants == plan.constants
        assert [(w.name, w.capacity) for w in nums.warehouses] == [
            (w.name, w.capacity) for w in plan.warehouses
        ]
    # an <include> is followed, like MuJoCo does
    (tmp_path / "consts.xml").write_text(
        '<mujoco><custom><numeric name="n_amrs" data="2"/><numeric name="capacity:A" data="900"/>'
        "</custom></mujoco>"
    )
    main_xml = tmp_path / "plan.xml"
    main_xml.write_text(
        '<mujoco><include file="consts.xml"/><worldbody><site name="warehouse:A"/>'
        '<site name="spawn:0"/><site name="spawn:1"/>'
        '<body><freejoint/><site name="warehouse:robotpart"/></body></worldbody></mujoco>'
    )
    nums = FactoryNumbers.from_mjcf(main_xml)
    assert nums.n_amrs == 2 and [(w.name, w.capacity) for w in nums.warehouses] == [("A", 900)]
    one = '<numeric name="n_amrs" data="1"/>'
    spawn = '<site name="spawn:0"/>'
    bad = {
        "<mujoco><worldbody>": "malformed XML",
        f'<mujoco><custom>{one}<numeric name="speed" data="1"/></custom></mujoco>': "unknown "
        "scenario constant",
        f'<mujoco><custom>{one}<numeric name="capacity:X" data="5"/></custom><worldbody>{spawn}'
        '<site name="warehouse:A"/></worldbody></mujoco>': "no <site name='warehouse:X'>",
        f"<mujoco><custom>{one}</custom><worldbody>{spawn}</worldbody></mujoco>": "missing station",
        '<mujoco><custom><numeric name="tau_qual" data="x"/></custom></mujoco>': "must be numbers",
    }
    for k, (text, why) in enumerate(bad.items()):
        f = tmp_path / f"bad{k}.xml"
        f.write_text(text)
        with pytest.raises(ScenarioError, match=why) as exc:
            make_env(str(f), drive="abstract")
        assert str(f) in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(ScenarioError, match="n_amrs = 9 but the floor plan has only 2"):
        make_env(str(main_xml), drive="abstract", n_amrs=9)


def test_physics_only_methods_and_options_are_refused_in_one_line():
    env = make_env("lcd_factory", drive="abstract")
    for call in (
        lambda: env.joint_errands([0] * 6, [0] * 6),
        lambda: env.run_errand([0] * 6, [0] * 6),
    ):
        with pytest.raises(ActionError, match="abstract factory has no errands"):
            call()
    with pytest.raises(ScenarioError, match="only its schematic view"):
        env.make_renderer(camera="top")
    with pytest.raises(ScenarioError, match="drive must be one of planar, wheels, abstract"):
        make_env("lcd_factory", drive="teleport")
    with pytest.raises(ScenarioError, match="balance_units must be one of capacity, kg"):
        make_env("lcd_factory", drive="abstract", balance_units="lcd")


def test_schematic_shows_the_decisions_and_keeps_its_text_inside_the_frame():
    env = make_env("lcd_factory", drive="abstract", seed=0, render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    env.step({a: env.encode_action(1, 0, 1) for a in env.agents})  # all to W2 through QC
    renderer = env.make_renderer(800, 450)
    after = renderer.frame(env)
    assert after.shape == (450, 800, 3) and before.shape == (480, 640, 3)
    view = after[:, : renderer.view_width]
    qc_x = int(0.51 * renderer.view_width)  # the arrows bend through the QC bay
    column = view[:, qc_x - 2 : qc_x + 3].reshape(-1, 3).astype(int)
    colors = {tuple(int(255 * v) for v in c[:3]) for c in renderer.colors}
    assert sum(tuple(px) in colors for px in column) > 0
    texts = [b[4] for b in renderer.label_boxes]
    assert "W2" in texts and "QC" in texts and any("round 2/30" in t for t in texts)
    for x0, y0, x1, y1, _ in renderer.label_boxes:
        assert 0 <= x0 <= x1 <= 800 and 0 <= y0 <= y1 <= 450


def test_cli_trains_evaluates_and_renders_the_abstract_factory(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--scheme", "proposed", "--drive", "abstract", "--updates", "2"]
    assert main([*args, "--out", str(run), "--quiet"]) == 0
    assert 'drive = "abstract"' in (run / "config.toml").read_text()
    assert main(["evaluate", str(run), "--episodes", "2"]) == 0
    video = tmp_path / "abstract.mp4"
    assert main(["render", str(run), "--out", str(video), "--rounds", "3"]) == 0
    assert video.stat().st_size > 1000
    assert "rounds of the abstract factory" in capsys.readouterr().out


def test_the_learner_tells_the_paper_observation_from_the_full_one_by_the_state_size(
    tmp_path, capsys
):
    from qmarl.errors import ConfigError
    from qmarl.models.codec import FactoryLayout

    # 12 AMRs, 3 warehouses: the paper's z (4 + 1 + 3 = 8) is as long as a full z with one
    # warehouse; the state (15 against 29) tells them apart
    paper = FactoryLayout.from_sizes(12, 8, 12, 15)
    assert (paper.full, paper.n_warehouses, paper.n_levels) == (False, 3, 2)
    assert FactoryLayout.from_sizes(12, 10, 12, 29).full
    with pytest.raises(ConfigError, match="no precision entry"):
        _ = paper.precision
    run = tmp_path / "paper_obs"
    argv = ["train", "--scheme", "proposed", "--drive", "abstract", "--updates", "1"]
    cfg = tmp_path / "paper_obs.toml"
    head = 'extends = "%s"\n[env]\nobservation = "paper"\n' % (
        Path(__file__).parents[1] / "configs" / "proposed.toml"
    )
    # the CLI default's tuned rule (prior and teacher's base) reads the precision: refused in a
    # line that names the fix, before anything is written
    cfg.write_text(head)
    assert main([*argv, "--config", str(cfg), "--out", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "observation = 'paper'" in err and 'prior = "rule"' in err and "\n" not in err
    cfg.write_text(head + '[model.proposed]\nprior = "rule"\n[model.planner]\nbase = "rule"\n')
    assert main([*argv, "--config", str(cfg), "--out", str(run), "--quiet", "--force"]) == 0
    assert 'observation = "paper"' in (run / "config.toml").read_text()

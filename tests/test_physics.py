"""Physics rounds in MuJoCo: AMRs really drive, queue at docks, never collide in these cases."""

import math

import numpy as np
import pytest

from factory3d import Errand, PhysicsError, PhysicsRunner, Stop, load_scenario
from factory3d.floorplan.planner import path_length
from factory3d.rounds.physics import CRUISE, free_flow_time


@pytest.fixture(scope="module")
def default():
    return load_scenario("lcd_factory")


@pytest.mark.parametrize("drive", ["planar", "wheels"])
def test_single_amr_round_trip_time_matches_path_length_over_cruise(default, drive):
    runner = PhysicsRunner(default, n_amrs=1, drive=drive)
    home, w1 = runner.homes[0], default.warehouses[0]
    res = runner.run_round([Errand([Stop(w1, 3.0), Stop(home, 3.0)])])
    out, back = default.leg(home, w1), default.leg(w1, home)
    length = path_length(out) + path_length(back)
    driving = res.travel_time[0] - 6.0
    assert not res.timed_out[0]
    # the planner's free-flow prediction (speed profile with acceleration and curve limits)
    assert abs(driving - (free_flow_time(out) + free_flow_time(back))) <= 0.10 * driving
    # and length / cruise speed: this 19 m trip starts and stops twice and turns 180 degrees
    # twice around the bay row, which alone costs ~17 % over constant cruise
    assert abs(driving - length / CRUISE) <= 0.22 * length / CRUISE
    assert abs(res.distance[0] - length) < 0.1 * length
    pose = runner.poses()[0]
    assert np.linalg.norm(pose[:2] - home.pos) < 0.3  # parked back in its bay


@pytest.mark.parametrize("drive", ["planar", "wheels"])
def test_six_amrs_to_one_dock_queue_in_order_without_contact(default, drive):
    runner = PhysicsRunner(default, drive=drive)
    w1 = default.warehouses[0]
    res = runner.run_round([Errand([Stop(w1, 3.0), Stop(h, 3.0)]) for h in runner.homes])
    assert not res.timed_out.any()
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert sorted(res.stop_order["W1"]) == list(range(6))
    assert res.stop_order["W1"] == res.queue_order["W1"]  # FIFO: docked in joining order
    assert res.wait_time.max() > 10  # somebody really waited in the queue


def test_same_seed_same_round_is_identical(default):
    def run():
        runner = PhysicsRunner(default, drive="planar")
        errands = [
            Errand([Stop(default.warehouses[k % 2], 3.0), Stop(h, 3.0)])
            for k, h in enumerate(runner.homes)
        ]
        return runner.run_round(errands)

    a, b = run(), run()
    assert np.array_equal(a.travel_time, b.travel_time)
    assert np.array_equal(a.distance, b.distance)


@pytest.mark.parametrize("name", ["lcd_factory", "lcd_factory_xl"])
@pytest.mark.parametrize("drive", ["planar", "wheels"])
def test_both_drive_models_reach_every_station(name, drive):
    sc = load_scenario(name, n_amrs=1)
    runner = PhysicsRunner(sc, n_amrs=1, drive=drive)
    stops = [Stop(s, 0.5) for s in (sc.qc, sc.defect, *sc.warehouses)] + [
        Stop(runner.homes[0], 0.5)
    ]
    res = runner.run_round([Errand(stops)])
    assert not res.timed_out[0], res.timeout_cause
    assert set(res.stop_order) == {s.station.name for s in stops}


def test_every_round_starts_docked_at_rest_with_a_fresh_clock(default):
    runner = PhysicsRunner(default, drive="planar")
    errands = [
        Errand([Stop(default.warehouses[k % 2], 3.0), Stop(h, 3.0)])
        for k, h in enumerate(runner.homes)
    ]
    first = runner.run_round(errands)
    # the robots end near, not exactly in, their bays; displace and spin one on top
    runner.data.qpos[runner.fm.qpos_adr[2]] += 0.3
    runner.data.qvel[runner.fm.qvel_adr[2] + 2] = 1.0
    second = runner.run_round(errands)
    assert second.sim_time == first.sim_time and second.steps == first.steps
    for k in ("travel_time", "distance", "wait_time"):
        assert getattr(first, k).tobytes() == getattr(second, k).tobytes()
    runner.dock()
    assert runner.sim_time == 0.0 and not runner.data.qvel.any()
    assert np.allclose(runner.poses(), [[*h.pos, h.yaw] for h in runner.homes])


def test_time_out_is_reported_with_its_cause(default):
    runner = PhysicsRunner(default, n_amrs=1, drive="planar")
    runner.timeout = 5.0
    res = runner.run_round([Errand([Stop(default.warehouses[1], 3.0), Stop(runner.homes[0], 3.0)])])
    assert res.timed_out[0] and "amr_0 driving to W2" in res.timeout_cause
    assert np.linalg.norm(runner.poses()[0, :2] - runner.homes[0].pos) < 1e-6  # recovered


def after_docking(runner, fault):
    """Inject ``fault(runner)`` right after the round's docking (which resets the state)."""
    dock = runner.dock

    def faulty():
        dock()
        fault(runner)

    runner.dock = faulty


def test_nan_state_raises_physics_error_naming_robot_and_time(default):
    runner = PhysicsRunner(default, n_amrs=2, drive="planar")
    after_docking(runner, lambda r: r.data.qpos.__setitem__(r.fm.qpos_adr[1], math.nan))
    errands = [Errand([Stop(default.warehouses[0], 1.0), Stop(h, 1.0)]) for h in runner.homes]
    with pytest.raises(PhysicsError, match=r"amr_1 at t = \d+\.\d+ s"):
        runner.run_round(errands)


def test_tipped_over_robot_raises(default):
    runner = PhysicsRunner(default, n_amrs=1, drive="wheels")
    a = runner.fm.qpos_adr[0]

    def roll(r):
        r.data.qpos[a + 2] = 0.4
        r.data.qpos[a + 3 : a + 7] = [math.cos(0.8), math.sin(0.8), 0, 0]  # rolled 92 degrees

    after_docking(runner, roll)
    with pytest.raises(PhysicsError, match="amr_0 tipped over"):
        runner.run_round([Errand([Stop(default.warehouses[0], 1.0), Stop(runner.homes[0], 1.0)])])


def test_reference_time_is_the_free_flow_trip(default):
    runner = PhysicsRunner(default, n_amrs=1, drive="planar")
    res = runner.run_round([Errand([Stop(default.warehouses[0], 3.0), Stop(runner.homes[0], 0.0)])])
    assert abs(res.travel_time[0] - runner.tau_ref()) < 0.2 * runner.tau_ref()


@pytest.mark.parametrize("n", [1, 24])
def test_composition_from_one_to_twenty_four_amrs(n):
    sc = load_scenario("lcd_factory_xl", n_amrs=n)
    runner = PhysicsRunner(sc, drive="planar")
    names = {runner.model.body(int(b)).name for b in runner.fm.base_body}
    assert names == {f"amr_{k}/" for k in range(n)}  # one namespace per robot
    assert np.allclose(runner.poses()[:, :2], [s.pos for s in sc.spawns[:n]])
    res = runner.run_round([Errand([]) for _ in range(n)])  # nobody moves: an empty round
    assert res.sim_time == 0 and not res.timed_out.any()


def test_an_unknown_drive_is_refused_in_one_place_naming_the_choices(default):
    from factory3d import ScenarioError
    from factory3d.fleet.drives import DRIVES, drive_model

    assert set(DRIVES) == {"planar", "wheels"}
    with pytest.raises(ScenarioError, match=r"^unknown drive model 'tracks'; choose one of") as e:
        PhysicsRunner(default, n_amrs=1, drive="tracks")
    assert "\n" not in str(e.value) and "planar" in str(e.value) and "wheels" in str(e.value)
    assert drive_model("wheels").timestep == 0.005 and drive_model("planar").control_hz == 4.0


@pytest.mark.parametrize("drive", ["planar", "wheels"])
def test_drive_writes_and_reads_back_a_pose(default, drive):
    runner = PhysicsRunner(default, n_amrs=2, drive=drive)
    runner.motion.park(runner.data.qpos, runner.fm.qpos_adr[1], 1.5, -2.0, 2.5)
    assert np.allclose(runner.poses()[1], [1.5, -2.0, 2.5])
    assert np.allclose(runner.poses()[0], [*runner.homes[0].pos, runner.homes[0].yaw])

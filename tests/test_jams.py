"""Fleets that always finish: detours around the robots in the way, on the jams the reactive
rules alone left until the time-out, and the static warning for one-lane stretches."""

import numpy as np
import pytest
from jam_rounds import HEAD_ON, JAM_ROUNDS, errands_from_text, run_round
from plan_helpers import mutated_plan

import factory3d.fleet.controller as controller
import factory3d.fleet.jams as jams
from factory3d import PhysicsRunner, ScenarioError, load_scenario
from factory3d.fleet import escape
from factory3d.fleet.detours import CLEAR, detour, way_out
from factory3d.fleet.kinematics import CRUISE
from factory3d.fleet.safety import footprint_gap
from factory3d.fleet.traffic import Traffic
from factory3d.floorplan.stations import AMR_RADIUS
from factory3d.rounds.errands import random_errands


def _straight(x0, x1, y=0.0, step=0.2):
    xs = np.arange(x0, x1 + 1e-9, step)
    return xs + 1j * y


def test_detour_goes_around_a_robot_on_the_path_and_rejoins_it():
    planner = load_scenario("lcd_factory").planner
    path = _straight(4.5, 11.0, y=4.0)  # open floor of Site B, north of the module assembly
    other = np.array([7.5 + 4.0j])
    pts = detour(planner, path[0], path, other)
    assert pts is not None
    z = pts[:, 0] + 1j * pts[:, 1]
    assert abs(z[0] - path[0]) < 1e-9 and abs(z[-1] - path[-1]) < 1e-9
    assert np.abs(z - other[0]).min() >= CLEAR - 0.05  # keeps clear of the robot in the way
    assert np.abs(z.imag - 4.0).max() > 1.0  # ... by leaving the straight line
    assert np.all(planner.drivable[planner.grid.cells(pts)])
    length = np.abs(np.diff(z)).sum()
    assert length < 1.3 * (path[-1] - path[0]).real  # a short way round, not a tour


def test_no_detour_when_nobody_is_in_the_way_or_somebody_stands_at_the_end():
    planner = load_scenario("lcd_factory").planner
    path = _straight(4.5, 11.0, y=4.0)
    assert detour(planner, path[0], path, np.array([7.5 + 7.5j])) is None  # 3.5 m aside
    assert detour(planner, path[0], path, np.array([path[-1]])) is None  # at the path's end
    assert detour(planner, path[0], path, np.array([], complex)) is None


def test_detour_never_asks_a_robot_to_move_closer_to_the_one_beside_it():
    planner = load_scenario("lcd_factory").planner
    path = _straight(4.5, 11.0, y=4.0)
    here, other = path[0], path[0] + 0.9  # nose to nose, 0.9 m apart: closer than CLEAR
    pts = detour(planner, here, path, np.array([other]))
    assert pts is not None
    z = pts[:, 0] + 1j * pts[:, 1]
    assert np.abs(z - other).min() >= 0.9 - 0.15 - 0.1  # (the start cell's rounding)


def _run(monkeypatch, use_detours: bool, timeout: float = 200.0):
    sc = load_scenario("lcd_factory")
    runner = PhysicsRunner(sc, drive="planar")
    runner.timeout = timeout
    planned = []

    def counted(*args):
        pts = detour(*args) if use_detours else None
        planned.append(pts is not None)
        return pts

    monkeypatch.setattr(jams, "detour", counted)
    return runner.run_round(errands_from_text(sc, runner, HEAD_ON)), planned


def test_a_head_on_jam_that_used_to_time_out_finishes_by_a_detour(monkeypatch):
    res, planned = _run(monkeypatch, use_detours=True)
    assert not res.timed_out.any(), res.timeout_cause
    assert res.robot_contacts.sum() == 0
    assert sum(planned) >= 1  # a detour resolved it
    assert res.sim_time < 120  # a minute and a half of driving, not ten minutes


def test_without_detours_the_jam_resolves_by_one_robot_making_room(monkeypatch):
    # the old back-off (reverse for 1.5 s, then everybody drives on) livelocked here; making
    # room reverses and then waits while the others, given the right of way, pass
    made_room = []
    make_room = Traffic._make_room

    def counted(self, k, others, now):
        made_room.append((k, list(others)))
        make_room(self, k, others, now)

    monkeypatch.setattr(Traffic, "_make_room", counted)
    res, planned = _run(monkeypatch, use_detours=False)
    assert not res.timed_out.any(), res.timeout_cause
    assert res.robot_contacts.sum() == 0
    assert planned and not any(planned)  # detours were asked for, and none was planned
    assert (4, [2]) in made_room  # amr_4 backed out of the way of amr_2, which went first


# default plan, planar, 6 AMRs, joint errand 1050 on the controller before the escapes: amr_1
# (to W2) and amr_4 (to W1) met at an angle north of the bays and stood nose to flank until the
# time-out: pure pursuit turned both in place towards their paths, which swung a corner into
# the other, so the safety envelope braked both, tick after tick (here: their poses at t = 30 s)
STUCK = (np.array([-6.2505 + 3.5656j, -5.3388 + 3.9443j]), np.radians([38.56, 147.87]))


def _pair_gap(z, yaw) -> float:
    from factory3d.fleet.escape import _HX, _HY

    return footprint_gap(z[0], np.exp(1j * yaw[0]), z[1], np.exp(1j * yaw[1]), _HX, _HY)


def test_escape_takes_the_way_out_that_opens_the_gap_of_a_pair_stuck_at_an_angle_most():
    grid = load_scenario("lcd_factory").planner.grid
    z, yaw = STUCK
    before = _pair_gap(z, yaw)
    assert abs(before) < 0.01  # the footprints, grown by the margin, touch
    for k in (0, 1):
        ends = {}
        for v, w in escape.CANDIDATES:
            pz, pyaw = escape._pose(z[k], yaw[k], v, w, escape.HORIZON)
            moved_z, moved_yaw = z.copy(), yaw.copy()
            moved_z[k], moved_yaw[k] = pz, pyaw
            ends[v, w] = _pair_gap(moved_z, moved_yaw)
        cmd = escape.escape_command(grid, k, z, yaw)
        assert ends[cmd] >= before + escape.GAIN
        assert cmd[0] < 0 and ends[0.25, 0.0] < before  # it backs away: creeping on closes it


def test_escape_has_no_command_alone_or_when_every_way_out_is_blocked():
    grid = load_scenario("lcd_factory").planner.grid
    z, yaw = STUCK
    assert escape.escape_command(grid, 0, z[:1], yaw[:1]) is None  # nobody near
    # boxed in on four sides at 2 cm: no slow manoeuvre opens the smallest gap
    ring = z[0] + np.array([0.0, 0.98 * np.exp(1j * yaw[0]), -0.98 * np.exp(1j * yaw[0]),
                            0.68j * np.exp(1j * yaw[0]), -0.68j * np.exp(1j * yaw[0])])  # fmt: skip
    assert escape.escape_command(grid, 0, ring, np.full(5, yaw[0])) is None


def _joint_round(index: int, drive: str = "planar"):
    """The env's joint errand ``index`` (default plan, 6 AMRs), simulated without the cache."""
    from factory3d import make_env

    env = make_env("lcd_factory", drive=drive, physics_cache="off")
    env.reset(seed=0)
    return env.physics.run_round(env.joint_errands(*env.joint_errand(index)))


@pytest.mark.parametrize("use_escapes", [True, False])
def test_an_escape_ends_a_jam_sooner_than_waiting_it_out(monkeypatch, use_escapes):
    # default plan, planar, joint errand 2618: amr_4 stands still for 20 s beside another
    # robot (the angled jam of joint errand 1050 that timed out before the escapes no longer
    # arises on this controller)
    escapes = []
    command = jams.escape_command

    def counted(grid, k, z, yaw):
        out = command(grid, k, z, yaw) if use_escapes else None
        escapes.append((k, out))
        return out

    monkeypatch.setattr(jams, "escape_command", counted)
    res = _joint_round(2618)
    assert not res.timed_out.any(), res.timeout_cause
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert any(k == 4 for k, _ in escapes)
    if use_escapes:
        assert any(k == 4 and cmd is not None for k, cmd in escapes)
        assert res.sim_time < 95
    else:  # the jam resolves only by the slower rules
        assert res.sim_time > 110


def test_a_robot_that_waits_for_nobody_is_never_sent_back():
    # the wheel drive's livelock (joint errand 528): a lone robot without progress was sent
    # back 1.5 s and held 4 s by the jam check, every 6 s, drifting 6 m from its bay
    grid = load_scenario("lcd_factory").planner.grid
    traffic = Traffic(2, grid, 0.25)
    z, h = np.array([7.5 + 4.0j, 11.0 + 4.0j]), np.ones(2, complex)  # open floor, both east
    assert not traffic.back_off(0, z, h, 10.0) and traffic.backing[0] == 0.0
    traffic.waits_for[0, 1] = True
    assert traffic.back_off(0, z, h, 10.0)
    assert traffic.backing[0] > 10.0 and traffic.right_of_way[1] > traffic.backing[0]


@pytest.mark.parametrize("index, longest", [(656, 120), (688, 120)])
def test_a_robot_pushed_off_its_path_gets_a_new_route_and_gets_home(monkeypatch, index, longest):
    # wheel drive, joint errands 656 and 688: back-offs pushed amr_5 into the mouth of bay 3
    # (656) or behind the row of bays (688), 3-4 m from its path; following the old path led
    # across a parked robot, and both timed out after 600 s
    rerouted = []
    reroute = jams.JamResolver.reroute

    def counted(self, k):
        ok = reroute(self, k)
        rerouted.append((k, ok))
        return ok

    monkeypatch.setattr(jams.JamResolver, "reroute", counted)
    res = _joint_round(index, drive="wheels")
    assert not res.timed_out.any(), res.timeout_cause
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert (5, True) in rerouted
    assert res.sim_time < longest


def test_a_way_out_of_a_bays_lane_goes_around_the_robots_near_it():
    # where back-offs once pushed amr_5 (and where the push of the next test puts it): in the
    # mouth of bay 1, a cell no route may cross (the planner has no leg from there), with amr_1
    # waiting 1.5 m east of it
    sc = load_scenario("lcd_factory")
    here, waiting = -10.27 - 0.66j, -8.84 - 1.13j
    assert not sc.planner.drivable[sc.planner.grid.cell((here.real, here.imag))]
    home = next(s for s in sc.spawns if s.name == "spawn:5")
    with pytest.raises(ScenarioError, match="no drivable path from point"):
        sc.leg(np.array([here.real, here.imag]), home)
    pts = way_out(sc.planner, here, home, np.array([waiting]))
    assert pts is not None
    assert np.linalg.norm(pts[0] - [here.real, here.imag]) < 0.1 and np.allclose(pts[-1], home.pos)
    gap = np.abs(pts[:, 0] + 1j * pts[:, 1] - waiting)
    # it searches the cells CLEAR from amr_1; rounding its corners cuts in a little, never
    # as far as the two robots' circumscribed circles
    assert gap.min() > 2 * AMR_RADIUS
    # a robot waiting at the entry of bay 5 leaves no way in
    entry = complex(*home.entry)
    assert way_out(sc.planner, here, home, np.array([waiting, entry - 0.3j])) is None


def _pushed_round(monkeypatch, name: str, wanted):
    """Round ``name`` of ``jam_rounds`` (a robot pushed into a bay's lane) with the controller's
    rule for making way out of a lane (``wanted=None``) or a fixed answer; the result, the
    mechanism counts and the rule's answers for the pushed robot."""
    asked = []
    in_lane = jams.JamResolver.in_lane_wanted

    def answer(self, k):
        out = in_lane(self, k) if wanted is None else wanted
        asked.append((k, out))
        return out

    monkeypatch.setattr(jams.JamResolver, "in_lane_wanted", answer)
    result, counts, _ = run_round(JAM_ROUNDS[name])
    return result, counts, asked


@pytest.mark.parametrize("rule", [True, False])
def test_a_robot_pushed_into_a_bays_lane_makes_way_for_the_robot_coming_home(monkeypatch, rule):
    # wheel drive: amr_5 is pushed into the mouth of bay 1 (off the routes' network, no leg from
    # there) while amr_1 comes home to it. With the rule, amr_1 drives to that bay, so amr_5
    # makes way out of the lane, around amr_1, and both get home; refused a way out, it stays
    # there and amr_1 waits for it until the time-out (as back-offs once left joint errand 2571)
    res, counts, asked = _pushed_round(
        monkeypatch, "pushed into a wanted lane (way out)", None if rule else False
    )
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert asked and all(k == 5 for k, _ in asked)
    if rule:
        assert (5, True) in asked and counts["way_out"] == 1
        assert not res.timed_out.any(), res.timeout_cause
        assert res.sim_time < 100
    else:
        assert counts["way_out"] == 0 and res.timed_out[5]


@pytest.mark.parametrize("only_wanted_lanes", [True, False])
def test_a_robot_makes_way_only_out_of_a_lane_another_robot_drives_to(
    monkeypatch, only_wanted_lanes
):
    # wheel drive: amr_5 is pushed into the lane of bay 2, amr_2 parked in it, nobody driving
    # there. A way out from there turns beside the parked robot, where the envelope vetoes the
    # turn again and again (wheel joint errand 2714 once timed out so); making way only out of
    # the lane of a station another robot drives to, amr_5 gets out by the ordinary rules first
    res, counts, asked = _pushed_round(
        monkeypatch,
        "pushed beside a parked robot (no way out)",
        None if only_wanted_lanes else True,
    )
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert not res.timed_out.any(), res.timeout_cause
    assert asked and all(k == 5 for k, _ in asked)
    if only_wanted_lanes:
        assert {out for _, out in asked} == {False} and counts["way_out"] == 0
        assert res.sim_time < 110
    else:  # ways out that cost half a minute
        assert counts["way_out"] >= 2 and res.sim_time > 120


def test_a_dock_grant_is_handed_over_to_the_queued_robot_in_the_holders_way():
    from factory3d.fleet.docks import DockQueues

    sc = load_scenario("lcd_factory")
    w1 = sc.warehouses[0]
    docks = DockQueues([w1, sc.qc], 3)
    for k in (0, 1, 2):
        docks.head_for(k, w1)
    moving = np.ones(3, bool)
    docks.hold(moving, np.full(3, 5.0))  # all within the queue radius: 0 granted, 1, 2 queue
    assert docks.occupant[0] == 0 and docks.queues[0] == [0, 1, 2]  # (the occupant leads)
    assert not docks.hand_over(1, 2)  # only the holder can hand its grant over
    assert not docks.hand_over(0, 0) and docks.occupant[0] == 0
    assert docks.hand_over(0, 2)  # robot 2 stands in robot 0's way
    assert docks.occupant[0] == 2 and docks.granted.tolist() == [False, False, True]
    assert docks.queues[0] == [2, 0, 1] and docks.seekers == [0, 1]  # 0 waits first
    assert docks.queued().tolist() == [True, True, False]


def test_a_queue_whose_holder_could_not_reach_the_dock_finishes_by_a_hand_over(monkeypatch):
    # XL plan, 12 AMRs, random round 51 of bench_fleet: amr_7 held W1's grant but amr_5, queued
    # behind it, had driven before it on the approach; both stood until the 900 s time-out
    from factory3d.fleet.docks import DockQueues

    handed = []
    hand_over = DockQueues.hand_over

    def counted(self, k, j):
        ok = hand_over(self, k, j)
        handed.append((k, j, ok))
        return ok

    monkeypatch.setattr(DockQueues, "hand_over", counted)
    sc = load_scenario("lcd_factory_xl", n_amrs=12)
    monkeypatch.setitem(sc.constants, "queue_cap", 0)  # (everybody starts at once, as then)
    runner = PhysicsRunner(sc, drive="planar")
    res = runner.run_round(random_errands(sc, runner, np.random.default_rng([0, 51])))
    assert not res.timed_out.any(), res.timeout_cause
    assert res.robot_contacts.sum() == 0 and res.obstacle_contacts.sum() == 0
    assert (7, 5, True) in handed
    assert res.sim_time < 300


def test_scenario_check_warns_about_a_one_lane_corridor(tmp_path):
    # a wall from x = -12.2 to the partition cuts the south-west corner (W1, the QC bay, the
    # defect point) off the bays but for a 1.5 m gap beside W1's rack: one AMR wide
    wall = '<geom name="jam_wall" class="wall" pos="-6.1 -3.2 1" size="6.1 0.1 1"/>\n    '
    anchor = "<!-- quality control"
    sc = load_scenario(str(mutated_plan(tmp_path, anchor, wall + anchor)))
    where = [_location(w) for w in sc.jam_warnings()]
    assert any(abs(x + 13.0) < 1.0 and abs(y + 3.2) < 1.0 for x, y in where), where
    assert all(
        abs(x + 13.0) >= 1.0 or abs(y + 3.2) >= 1.0
        for x, y in map(_location, load_scenario("lcd_factory").jam_warnings())
    )


def _location(warning: str) -> tuple[float, float]:
    x, y = warning.split(" at (")[1].split(")")[0].split(", ")
    return float(x), float(y)


@pytest.mark.parametrize("name", ["lcd_factory", "lcd_factory_xl"])
def test_built_in_plans_have_only_short_one_lane_stretches(name):
    for w in load_scenario(name).jam_warnings():
        length = float(w.split("of ")[1].split(" m")[0])
        assert length < 2.5, w


def test_qmarl_scenario_check_prints_the_one_lane_warnings(tmp_path, capsys):
    from qmarl.cli import main

    wall = '<geom name="jam_wall" class="wall" pos="-6.1 -3.2 1" size="6.1 0.1 1"/>\n    '
    anchor = "<!-- quality control"
    plan = mutated_plan(tmp_path, anchor, wall + anchor)
    assert main(["scenario", "check", str(plan)]) == 0
    out = capsys.readouterr().out
    assert f"{plan}: valid" in out
    warnings = [line for line in out.splitlines() if line.strip().startswith("warning:")]
    assert any("at (-13.0, -3.7)" in w and "reversing" in w for w in warnings), warnings


def test_a_detour_keeps_off_the_obstacles_and_is_driven_slowly_where_it_cannot():
    from factory3d.fleet.detours import KEEP_OFF, TIGHT, TIGHT_SPEED, off_lane_speeds
    from factory3d.floorplan.planner import START_REACH

    planner = load_scenario("lcd_factory").planner
    # a path along the 1.2 m gap between column_a2 and the TFT array process, a robot on it:
    # without the margin the detour squeezes past the column at 0.63 m
    path = _straight(-9.5, -5.0, y=4.9)
    pts = detour(planner, path[0], path, np.array([-7.6 + 4.9j]))
    z = pts[:, 0] + 1j * pts[:, 1]
    inner = (np.abs(z - z[0]) > START_REACH + 0.2) & (np.abs(z - z[-1]) > START_REACH + 0.2)
    clearance = planner.grid.clearance_at(pts)
    assert inner.sum() > 10 and clearance[inner].min() >= KEEP_OFF
    # a path through the 1.2 m gap between column_a2 and the TFT array process (x -8..-7)
    gap = np.column_stack([np.linspace(-9.5, -6.0, 30), np.full(30, 4.9)])
    v = off_lane_speeds(planner, gap)
    tight = planner.grid.clearance_at(gap) < TIGHT
    assert tight.any() and v[tight].max() <= TIGHT_SPEED and v[~tight][:-1].max() > 1.0


@pytest.mark.parametrize("cap", [0, 3])
def test_robots_wait_in_their_bays_while_they_would_find_queue_cap_robots_at_their_first_stop(
    monkeypatch, cap
):
    # default plan, planar: all six AMRs to W1 (no QC); with queue_cap 3 a robot leaves its bay
    # only if, of the robots bound for W1 (driving to it, queued or docked), fewer than three
    # would be left when it arrives: one is served per SERVICE_TIME of its drive there
    starts = []
    depart = controller.FleetRound._depart

    def counted(self, k, now):
        depart(self, k, now)
        if not self.in_bay[k]:
            drive = self.runner.leg(self.here[k], self.station(k))[1][-1] / CRUISE
            ahead = int(self.docks.bound_for(self.station(k))) - 1  # (without itself)
            starts.append((k, now, ahead - int(drive / controller.SERVICE_TIME)))

    monkeypatch.setattr(controller.FleetRound, "_depart", counted)
    sc = load_scenario("lcd_factory")
    monkeypatch.setitem(sc.constants, "queue_cap", cap)
    runner = PhysicsRunner(sc, drive="planar")
    res = runner.run_round(
        errands_from_text(sc, runner, "|".join(f"W1>spawn:{k}" for k in range(6)))
    )
    assert not res.timed_out.any() and res.robot_contacts.sum() == 0
    first = {k: t for k, t, _ in starts}
    assert sorted(first) == list(range(6))
    if cap == 0:
        assert all(t == 0.0 for t in first.values())
    else:
        # the drives to W1 take 8-13 s: four robots leave at once (the fourth would find two,
        # one of the three ahead served on its way); the last two wait for the queue to shorten
        assert [k for k in range(6) if first[k] == 0.0] == [0, 1, 2, 3]
        assert all(first[k] > 5.0 for k in (4, 5))
        assert all(on_arrival < cap for _, _, on_arrival in starts)
        assert sorted(res.queue_order["W1"]) == list(range(6))

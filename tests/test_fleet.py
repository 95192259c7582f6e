"""Fleets that never touch: random traffic, zero robot-robot contacts (the safety envelope);
and the controller's behaviour pinned bit for bit on recorded rounds."""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from factory3d import PhysicsRunner, load_scenario
from factory3d.errands import jam_errands, random_errands
from factory3d.safety import SafetyEnvelope, separation


def contacts_and_timeouts(name, drive, n, rounds):
    sc = load_scenario(name, n_amrs=n)
    runner = PhysicsRunner(sc, drive=drive)
    contacts = timeouts = 0
    for i in range(rounds):
        res = runner.run_round(random_errands(sc, runner, np.random.default_rng([0, i])))
        contacts += int(res.robot_contacts.sum())
        timeouts += int(res.timed_out.any())
    return contacts, timeouts


def test_random_traffic_on_the_default_plan_never_touches():
    # the controller before the safety envelope touched in rounds 3, 5 and 7 of these
    contacts, timeouts = contacts_and_timeouts("lcd_factory", "planar", 6, 30)
    assert contacts == 0
    assert timeouts == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,drive,n,rounds",
    [
        ("lcd_factory", "wheels", 6, 40),
        ("lcd_factory_xl", "planar", 6, 40),
        ("lcd_factory_xl", "planar", 12, 25),
    ],
)
def test_random_traffic_never_touches(name, drive, n, rounds):
    contacts, _ = contacts_and_timeouts(name, drive, n, rounds)
    assert contacts == 0


def test_separation_is_the_gap_between_footprints():
    half = (0.45, 0.3)
    east, north = np.exp(0j), np.exp(0.5j * np.pi)
    assert separation(0j, east, 1.0 + 0j, east, half) == pytest.approx(0.1)  # nose to tail
    assert separation(0j, east, 0.7j, east, half) == pytest.approx(0.1)  # side by side
    assert separation(0j, east, 0.8 + 0j, north, half) == pytest.approx(0.05)  # T-bone
    assert separation(0j, east, 0.5 + 0j, east, half) < 0  # overlapping


def test_envelope_brakes_the_robot_that_would_drive_into_another():
    env = SafetyEnvelope(2, tick=0.25, dv_max=0.5)
    z = np.array([0j, 1.2 + 0j])  # robot 0 faces robot 1, 0.3 m nose to tail
    yaw, still = np.zeros(2), np.zeros(2)
    # at 1 m/s, speeding up to 1.2 would need 0.52 m to stop: braked (one step, to 0.5 m/s)
    v, _ = env.filter(z, yaw, np.array([1.2, 0.0]), still, np.array([1.0, 0.0]), [0, 1])
    assert v[0] == 0.5 and env.vetoed_by[0, 1] and not env.vetoed_by[1].any()
    # a slow approach that stops 0.18 m short is granted, and so is driving away
    v, _ = env.filter(z, yaw, np.array([0.5, 0.0]), still, still, [0, 1])
    assert v[0] == 0.5 and not env.vetoed_by.any()
    v, _ = env.filter(z, yaw, np.array([-0.25, 0.0]), still, still, [0, 1])
    assert v[0] == -0.25 and not env.vetoed_by.any()


def _pure_pursuit_numpy(look, z, h, v_des, v_now, moving, dv_max):
    """The vectorised NumPy formulation the scalar controller must reproduce bit for bit."""
    from factory3d.kinematics import MIN_TURN_SPEED, OMEGA_MAX, TURN_IN_PLACE, TURN_RATE

    local = (look - z) * np.conj(h)
    lx, ly = local.real, local.imag
    turn = np.abs(np.arctan2(ly, lx)) > TURN_IN_PLACE
    v_des = np.where(moving & ~(turn & (v_des > 0)), v_des, 0.0)
    v = np.minimum(np.maximum(v_des, v_now - dv_max), v_now + dv_max)
    curv = 2 * ly / np.maximum(lx * lx + ly * ly, 1e-6)
    omega = np.where(
        turn,
        np.sign(ly) * TURN_RATE,
        curv * np.maximum(np.abs(v), MIN_TURN_SPEED) * np.sign(v + 1e-9),
    )
    omega = np.where(moving, np.minimum(np.maximum(omega, -OMEGA_MAX), OMEGA_MAX), 0.0)
    return v, omega


def test_scalar_pure_pursuit_is_bit_identical_to_the_vectorised_one():
    from factory3d.kinematics import pure_pursuit

    rng = np.random.default_rng(5)
    edges = np.array([0.0, -0.0, 0.5, -0.5, 1.2, 1e-7, -1e-7])
    for _ in range(3000):
        n = int(rng.integers(1, 9))
        z = rng.normal(size=n) * 5 + 1j * rng.normal(size=n) * 5
        # look-ahead points near, far, behind, on the robot and straight ahead
        off = rng.normal(size=n) * rng.choice([1e-4, 0.3, 2.0], size=n)
        off = off + 1j * rng.normal(size=n) * rng.choice([0.0, 1e-4, 0.3, 2.0], size=n)
        look = z + off
        h = np.exp(1j * rng.uniform(-np.pi, np.pi, size=n))
        v_des = np.where(rng.random(n) < 0.3, rng.choice(edges, n), rng.uniform(-0.3, 1.2, n))
        v_now = np.where(rng.random(n) < 0.3, rng.choice(edges, n), rng.uniform(-0.3, 1.2, n))
        moving = rng.random(n) < 0.8
        got = pure_pursuit(look, z, h, v_des, v_now, moving, 0.5)
        want = _pure_pursuit_numpy(look, z, h, v_des, v_now, moving, 0.5)
        for g, w in zip(got, want, strict=True):
            assert g.dtype == w.dtype and g.tobytes() == w.tobytes()


def test_scalar_stopping_speed_and_alignment_are_bit_identical_to_numpy():
    from factory3d.kinematics import ACCEL, scalar_max, scalar_min, stopping_speed

    rng = np.random.default_rng(6)
    for _ in range(2000):
        n = int(rng.integers(1, 9))
        limit = rng.choice([0.0, 0.3, 1.2], n) * (rng.random(n) < 0.8) + rng.random(n) * 0.1
        dist = np.concatenate([[0.02, 0.08, -0.0, 0.0], rng.uniform(-0.5, 8.0, n)])[-n:]
        want_v = np.minimum(limit, np.sqrt(np.maximum(2 * ACCEL * (dist - 0.02), 0.0)))
        want = np.where(dist < 0.02, 0.0, np.maximum(want_v, 0.12 * (dist > 0.08)))
        assert stopping_speed(limit, dist, 0.08, 0.12).tobytes() == want.tobytes()
        # the docking alignment's heading error and clip, as the fleet computes them per robot
        dock, yaw = rng.uniform(-7, 7, n), rng.uniform(-7, 7, n)
        dock[0] = yaw[0]  # no error at all
        err = (dock - yaw + np.pi / 2) % np.pi - np.pi / 2
        turn = np.clip(2.0 * err, -1.2, 1.2)
        for k in range(n):
            e = (dock.tolist()[k] - yaw.tolist()[k] + np.pi / 2) % np.pi - np.pi / 2
            assert e == err[k] and np.signbit(e) == np.signbit(err[k])
            assert scalar_min(scalar_max(2.0 * e, -1.2), 1.2) == turn[k]


def _filter_unpruned(env, z, yaw, v, omega, v_now, order):
    """The envelope without its pruning: every pair within ``near`` with a mover is checked
    by the separating-axis test (the formulation before the pruning, for comparison)."""
    n = env.n
    vetoed = np.zeros((n, n), dtype=bool)
    rel = np.abs(z[None, :] - z[:, None])
    movers = (v != 0) | (omega != 0) | (v_now != 0)
    close = (rel < env.near) & (movers[:, None] | movers[None, :]) & ~np.eye(n, dtype=bool)
    if not close.any():
        return v, omega, vetoed
    idx = np.flatnonzero(close.any(axis=1))
    v_fb, w_fb = env.fallback(v_now[idx], env.w_cmd[idx])
    cp, ch = env.plans(z[idx], yaw[idx], v[idx], omega[idx])
    bp, bh = env.plans(z[idx], yaw[idx], v_fb, w_fb)
    pair = close[np.ix_(idx, idx)]
    head = np.exp(1j * yaw[idx])
    gap = separation(z[idx, None], head[:, None], z[None, idx], head[None, :], env.half)

    def conflicts(pa, ha, pb, hb):
        sep = separation(pa[:, None], ha[:, None], pb[None], hb[None], env.half)
        return (sep.min(axis=2) < np.minimum(gap - 1e-3, 0.0)) & pair

    cc, cb = conflicts(cp, ch, cp, ch), conflicts(cp, ch, bp, bh)
    granted = np.ones(len(idx), dtype=bool)
    decided = np.zeros(len(idx), dtype=bool)
    for k in order:
        if k not in idx:
            continue
        i = int(np.flatnonzero(idx == k)[0])
        against = np.where(decided & granted, cc[i], cb[i])
        if against.any():
            granted[i] = False
            vetoed[k, idx[against]] = True
        decided[i] = True
    v, omega = v.copy(), omega.copy()
    v[idx[~granted]], omega[idx[~granted]] = v_fb[~granted], w_fb[~granted]
    return v, omega, vetoed


def test_envelope_pruning_changes_no_decision():
    # crowded random scenes: robots side by side, nose to tail, crossing, turning in place,
    # reversing, standing; the pruned envelope must give the unpruned one's bits
    rng = np.random.default_rng(7)
    braked = 0
    for trial in range(1500):
        n = int(rng.integers(2, 7))
        env = SafetyEnvelope(n, tick=0.25, dv_max=0.5)
        env.w_cmd = rng.choice([0.0, 0.4, -1.2], n) * (rng.random(n) < 0.5)
        z = rng.uniform(0, 2.5 + n, n) + 1j * rng.uniform(0, 1.5 + n * rng.random(), n)
        yaw = rng.uniform(-np.pi, np.pi, n)
        v_now = rng.choice([0.0, 0.1, 0.5, 0.9, 1.2, -0.25], n) * (rng.random(n) < 0.7)
        v = np.clip(v_now + rng.choice([-0.5, 0.0, 0.5], n), -0.25, 1.2) * (rng.random(n) < 0.8)
        omega = rng.choice([0.0, 0.3, -0.8, 1.2, 2.0], n) * (rng.random(n) < 0.6)
        order = rng.permutation(n)
        ref = _filter_unpruned(env, z, yaw, v, omega, v_now, order)
        got_v, got_w = env.filter(z, yaw, v, omega, v_now, order)
        assert got_v.tobytes() == ref[0].tobytes() and got_w.tobytes() == ref[1].tobytes()
        assert (env.vetoed_by == ref[2]).all(), trial
        braked += bool(ref[2].any())
    assert braked > 100  # the scenes do make robots brake


def test_segment_gap_is_the_distance_between_segments():
    from factory3d.safety import segment_gap

    rng = np.random.default_rng(8)
    t = np.linspace(0, 1, 401)
    for _ in range(300):
        p0, p1, q0, q1 = rng.normal(size=4) + 1j * rng.normal(size=4)
        if rng.random() < 0.2:
            q1 = q0  # a point
        ps, qs = p0 + (p1 - p0) * t, q0 + (q1 - q0) * t
        sampled = np.abs(ps[:, None] - qs[None, :]).min()
        assert segment_gap(p0, p1, q0, q1) <= sampled + 1e-12
        assert (
            segment_gap(p0, p1, q0, q1) >= sampled - 2 * abs(p1 - p0) / 400 - 2 * abs(q1 - q0) / 400
        )


RECORDED = Path(__file__).parent / "data" / "fleet_rounds.json"


def _round_digest(runner, errands) -> list:
    """``[SHA-256, ticks]`` of one round: every RoundResult field (arrays with dtype, shape
    and bytes; other values by repr, exact for floats) and every control tick's ctrl."""
    runner.control_log = []
    res = runner.run_round(errands)
    log, runner.control_log = runner.control_log, None
    h = hashlib.sha256()
    for name in res.__dataclass_fields__:
        value = getattr(res, name)
        h.update(name.encode())
        if isinstance(value, np.ndarray):
            h.update(f"{value.dtype}{value.shape}".encode() + value.tobytes())
        else:
            h.update(repr(value).encode())
    for ctrl in log:
        h.update(ctrl.tobytes())
    return [h.hexdigest(), len(log)]


def _recorded_rounds() -> list:
    """The rounds the data file pins: default plan, planar drive, 6 AMRs; every AMR to the
    first warehouse with QC (queues at every shared dock), then random traffic."""
    sc = load_scenario("lcd_factory")
    runner = PhysicsRunner(sc, drive="planar")
    jam = jam_errands(sc, runner)
    rounds = [_round_digest(runner, jam)]
    for i in range(5):
        errands = random_errands(sc, runner, np.random.default_rng([13, i]))
        rounds.append(_round_digest(runner, errands))
    return rounds


def test_recorded_rounds_are_bit_identical():
    # recorded on the controller before its speed-ups (python tests/test_fleet.py --record),
    # x86-64 with the pinned MuJoCo and NumPy: a faster controller must drive exactly the
    # same controls to exactly the same results
    want = json.loads(RECORDED.read_text())["rounds"]
    assert _recorded_rounds() == want


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    RECORDED.write_text(json.dumps({"rounds": _recorded_rounds()}, indent=1) + "\n")

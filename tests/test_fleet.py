"""Fleets that never touch: random traffic, zero robot-robot contacts (the safety envelope);
and the controller's behaviour pinned bit for bit on recorded rounds."""

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cpu_profile import openblas_core

from factory3d import PhysicsRunner, load_scenario
from factory3d.fleet.safety import LAG, SafetyEnvelope, footprint_gap
from factory3d.rounds.errands import jam_errands, random_errands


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


def test_footprint_gap_is_the_gap_between_footprints():
    half = (0.45, 0.3)
    east, north = 1 + 0j, complex(np.cos(0.5 * np.pi), 1.0)
    assert footprint_gap(0j, east, 1.0 + 0j, east, *half) == pytest.approx(0.1)  # nose to tail
    assert footprint_gap(0j, east, 0.7j, east, *half) == pytest.approx(0.1)  # side by side
    assert footprint_gap(0j, east, 0.8 + 0j, north, *half) == pytest.approx(0.05)  # T-bone
    assert footprint_gap(0j, east, 0.5 + 0j, east, *half) < 0  # overlapping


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


# -- the compiled kernels against the vectorised NumPy formulation they replaced ------------
# (bit for bit: recorded rounds and the physics-round cache depend on it)


def _numpy_uses_fma() -> bool:
    """Whether NumPy's complex product rounds once per part (an FMA loop, as on x86-64 with
    AVX2/AVX-512), the arithmetic factory3d.numerics reproduces: the plain formula then
    differs from it in the last bit for about half of all products."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=64) + 1j * rng.normal(size=64), rng.normal(size=64) + 1j
    plain = [complex(x.real * y.real - x.imag * y.imag, x.real * y.imag + x.imag * y.real)
             for x, y in zip(a.tolist(), b.tolist(), strict=True)]  # fmt: skip
    return (a * b).tolist() != plain


needs_numpy_fma = pytest.mark.skipif(
    not _numpy_uses_fma(), reason="NumPy's complex loops here do not use FMA"
)


@needs_numpy_fma
def test_compiled_arithmetic_is_numpys():
    from factory3d.numerics import cabs, cmul, kernel, unit

    @kernel
    def apply(a, b, prod, mag, cos, sin):
        for k in range(a.size):
            prod[k] = cmul(a[k], b[k])
            mag[k] = cabs(a[k].real, a[k].imag)
            cos[k], sin[k] = np.cos(b[k].real), np.sin(b[k].real)

    rng = np.random.default_rng(4)
    for n in (1, 2, 6, 7, 64, 4000):  # NumPy's short and long (SIMD) loops
        scale = rng.choice([1e-6, 1.0, 1e3], n)
        a = rng.normal(size=n) * scale + 1j * rng.normal(size=n)
        a[: min(n, 3)] = [0j, -0.0 + 1j, 1.0][: min(n, 3)]
        b = rng.uniform(-9, 9, n) + 1j * rng.normal(size=n)
        prod, mag, cos, sin = np.empty(n, complex), np.empty(n), np.empty(n), np.empty(n)
        apply(a, b, prod, mag, cos, sin)
        assert prod.tobytes() == (a * b).tobytes()
        assert mag.tobytes() == np.abs(a).tobytes()
        # a kernel's cos and sin are the C library's (NumPy's own may use other kernels on
        # AVX-512 CPUs, which is why the controller never calls them: test_cpu_independence)
        e = unit(b.real)
        assert cos.tobytes() == np.array([math.cos(t) for t in b.real]).tobytes()
        assert cos.tobytes() == e.real.tobytes()
        assert sin.tobytes() == np.array([math.sin(t) for t in b.real]).tobytes()
        assert sin.tobytes() == e.imag.tobytes()


def _pure_pursuit_numpy(look, z, h, v_des, v_now, moving, dv_max):
    from factory3d.fleet.kinematics import MIN_TURN_SPEED, OMEGA_MAX, TURN_IN_PLACE, TURN_RATE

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


@needs_numpy_fma
def test_pure_pursuit_is_bit_identical_to_numpy():
    from factory3d.fleet.kinematics import pure_pursuit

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
        got = np.empty(n), np.empty(n)
        pure_pursuit(look, z, h, v_des, v_now, moving, 0.5, *got)
        want = _pure_pursuit_numpy(look, z, h, v_des, v_now, moving, 0.5)
        for g, w in zip(got, want, strict=True):
            assert g.tobytes() == w.tobytes()


def test_stopping_speed_and_alignment_are_bit_identical_to_numpy():
    from factory3d.fleet.kinematics import ACCEL, stopping_speed
    from factory3d.fleet.tick import align as _align

    rng = np.random.default_rng(6)
    for _ in range(2000):
        n = int(rng.integers(1, 9))
        limit = rng.choice([0.0, 0.3, 1.2], n) * (rng.random(n) < 0.8) + rng.random(n) * 0.1
        dist = np.concatenate([[0.02, 0.08, -0.0, 0.0], rng.uniform(-0.5, 8.0, n)])[-n:]
        want_v = np.minimum(limit, np.sqrt(np.maximum(2 * ACCEL * (dist - 0.02), 0.0)))
        want = np.where(dist < 0.02, 0.0, np.maximum(want_v, 0.12 * (dist > 0.08)))
        got = np.empty(n)
        stopping_speed(limit, dist, 0.08, 0.12, got)
        assert got.tobytes() == want.tobytes()
        # the docking alignment: parked robots turn to the station's heading (mod pi)
        dock, yaw = rng.uniform(-7, 7, n), rng.uniform(-7, 7, n)
        dock[0] = yaw[0]  # no error at all
        parked, omega = rng.random(n) < 0.7, rng.normal(size=n)
        err = (dock - yaw + np.pi / 2) % np.pi - np.pi / 2
        turn = np.clip(2.0 * err, -1.2, 1.2)
        want = np.where(parked & (np.abs(err) > 0.02), turn, omega)
        _align(~parked, dock, yaw, omega)
        assert omega.tobytes() == want.tobytes()


def _yield_check_numpy(z, h, v_intent, v_now, moving, docked):
    from factory3d.fleet.traffic import HORIZON, NEAR, SAFE_DISTANCE
    from factory3d.floorplan.scenario import AMR_HALF

    n = len(z)
    rel = z[None, :] - z[:, None]
    near = (np.abs(rel) < NEAR) & moving[:, None] & ~np.eye(n, dtype=bool)
    if not near.any():
        return None
    hc = np.conj(h)[:, None]
    loc = rel * hc
    fx, fy = loc.real, np.abs(loc.imag)
    turn = h[None, :] * hc
    c, sn = np.abs(turn.real), np.abs(turn.imag)
    nose = AMR_HALF[0] + (AMR_HALF[0] * c + AMR_HALF[1] * sn)
    half_width = AMR_HALF[1] + (AMR_HALF[0] * sn + AMR_HALF[1] * c) + 0.06
    front = near & (fx > 0.2) & (fy < half_width)
    touching = front & (fx < nose + 0.12)
    ahead = np.where(
        docked[None, :], touching, front & (fx < nose + 0.3 + 1.2 * np.abs(v_now)[:, None])
    )
    blocked = ahead.any(axis=1)
    speed_j = np.where(moving & ~blocked & (v_now > 0.05), v_now, 0.0)
    yielding = near & np.tri(n, n, -1, dtype=bool) & (speed_j > 0)[None, :]
    mine = h * np.where(moving, np.maximum(v_intent, 0.0), 0.0)
    dv = (h * speed_j)[None, :] - mine[:, None]
    t = np.minimum(
        np.maximum(-(rel * np.conj(dv)).real / np.maximum(np.abs(dv) ** 2, 1e-9), 0), HORIZON
    )
    conflict = yielding & (np.abs(rel + dv * t) < SAFE_DISTANCE)
    in_its_way = (fx.T > 0.0) & (fx.T < 2.5) & (fy.T < half_width.T)
    waits_for = ahead | (conflict & ~in_its_way)
    return waits_for.any(axis=1), waits_for, touching.any(axis=1)


def test_yield_check_is_numpys():
    from factory3d.fleet.traffic import yield_check

    rng = np.random.default_rng(9)
    stops = waits = 0
    for trial in range(3000):
        n = int(rng.integers(2, 9))
        z = rng.uniform(0, 1.5 + n, n) + 1j * rng.uniform(0, 1 + n * rng.random(), n)
        h = np.exp(1j * rng.choice([0.0, np.pi / 2, rng.uniform(-np.pi, np.pi)], n))
        v_now = rng.choice([0.0, 0.04, 0.3, 1.2], n) * (rng.random(n) < 0.8)
        v_intent = rng.choice([-0.25, 0.0, 0.5, 1.2], n)
        moving, docked = rng.random(n) < 0.8, rng.random(n) < 0.2
        want = _yield_check_numpy(z, h, v_intent, v_now, moving, docked)
        got = np.zeros(n, bool), np.zeros((n, n), bool), np.zeros(n, bool)
        near = yield_check(z, h, v_intent, v_now, moving, docked, *got)
        assert near == (want is not None), trial
        if near:
            for g, w in zip(got, want, strict=True):
                assert (g == w).all(), trial
            stops += int(want[0].sum())
            waits += int((want[1] & ~want[1].T).sum())
    assert stops > 1000 and waits > 500  # the scenes do make robots stop and give way


def test_waits_closure_is_the_transitive_closure():
    from factory3d.fleet.traffic import waits_closure

    rng = np.random.default_rng(10)
    for _ in range(500):
        n = int(rng.integers(1, 25))
        waits = rng.random((n, n)) < rng.choice([0.05, 0.15, 0.4])
        want = waits.copy()  # the boolean matrix powers the NumPy controller used
        for _ in range(int(np.ceil(np.log2(max(n, 2)))) + 1):
            want = want | ((want.astype(np.int32) @ want.astype(np.int32)) > 0)
        got = np.empty_like(waits)
        waits_closure(waits, got)
        assert (got == want).all()


def _separation_numpy(za, ha, zb, hb, half):
    a0, a1 = half
    d, c = zb - za, hb * np.conj(ha)
    cos, sin = np.abs(c.real), np.abs(c.imag)
    along, across = a0 + a0 * cos + a1 * sin, a1 + a0 * sin + a1 * cos
    da, db = d * np.conj(ha), d * np.conj(hb)
    gap = np.maximum(np.abs(da.real) - along, np.abs(da.imag) - across)
    return np.maximum(gap, np.maximum(np.abs(db.real) - along, np.abs(db.imag) - across))


def _plans_numpy(env, z, yaw, v1, w1):
    from factory3d.fleet.safety import SUBSTEPS

    dt = env.tick / SUBSTEPS
    loss = np.repeat(np.arange(env.ticks), SUBSTEPS) * env.dv
    v = v1[:, None]
    speed = np.maximum(np.abs(v) - loss, 0.0)
    speed *= np.sign(v)
    speed[:, :SUBSTEPS] = v
    omega = w1[:, None] * (speed / np.where(v != 0, v, 1.0))
    omega[:, :SUBSTEPS] = w1[:, None]
    turn = omega * dt
    theta = yaw[:, None] + np.cumsum(turn, axis=1)
    heading = np.exp(1j * (theta - 0.5 * turn))
    pos = z[:, None] + np.cumsum(speed * dt * heading, axis=1)
    return pos, np.exp(1j * theta)


def _filter_numpy(env, z, yaw, v, omega, v_now, order):
    """The envelope without pruning and in NumPy: every pair within ``near`` with a mover is
    checked by the separating-axis test at every sample."""
    n = env.n
    vetoed = np.zeros((n, n), dtype=bool)
    rel = np.abs(z[None, :] - z[:, None])
    movers = (v != 0) | (omega != 0) | (v_now != 0)
    close = (rel < env.near) & (movers[:, None] | movers[None, :]) & ~np.eye(n, dtype=bool)
    if not close.any():
        return v, omega, vetoed
    idx = np.flatnonzero(close.any(axis=1))
    vn = v_now[idx]
    v_fb = np.sign(vn) * np.maximum(np.abs(vn) - env.dv, 0.0)
    w_fb = env.w_cmd[idx] * np.divide(v_fb, vn, out=np.zeros_like(vn), where=vn != 0)
    cp, ch = _plans_numpy(env, z[idx], yaw[idx], v[idx], omega[idx])
    bp, bh = _plans_numpy(env, z[idx], yaw[idx], v_fb, w_fb)
    pair = close[np.ix_(idx, idx)]
    head = np.exp(1j * yaw[idx])
    gap = _separation_numpy(z[idx, None], head[:, None], z[None, idx], head[None, :], env.half)

    speed = np.maximum(np.abs(v[idx]), np.abs(v_now[idx]))
    lag = LAG * (speed[:, None] + speed[None, :])  # the gap the actuators' lag needs

    def conflicts(pa, ha, pb, hb):
        sep = _separation_numpy(pa[:, None], ha[:, None], pb[None], hb[None], env.half)
        return (sep.min(axis=2) < np.minimum(gap - 1e-3, lag)) & pair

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


def test_envelope_is_the_unpruned_numpy_envelope():
    # crowded random scenes: robots side by side, nose to tail, crossing, turning in place,
    # reversing, standing; the compiled, pruned envelope must give the NumPy one's bits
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
        ref = _filter_numpy(env, z, yaw, v, omega, v_now, order)
        got_v, got_w = env.filter(z, yaw, v, omega, v_now, order)
        assert got_v.tobytes() == ref[0].tobytes() and got_w.tobytes() == ref[1].tobytes()
        assert (env.vetoed_by == ref[2]).all(), trial
        braked += bool(ref[2].any())
    assert braked > 100  # the scenes do make robots brake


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
    # recorded with python tests/test_fleet.py --record (x86-64, the pinned MuJoCo, NumPy and
    # Numba): a faster controller must drive exactly the same controls to the same results
    want = json.loads(RECORDED.read_text())["rounds"]
    assert _recorded_rounds() == want


def _simd_loops() -> list[str]:
    """NumPy's dispatched SIMD targets in use in this process (not the ones it was started with
    ``NPY_DISABLE_CPU_FEATURES`` naming, e.g. the AVX-512 ones under tests/cpu_profile.py)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__[f]]


def _all_simd_loops() -> list[str]:
    """Every dispatched SIMD target of this CPU: the ones in use here and the ones this process
    was started with disabled (a child given only the first would turn the others back on)."""
    disabled = os.environ.get("NPY_DISABLE_CPU_FEATURES", "").replace(",", " ").split()
    return sorted(set(_simd_loops()) | set(disabled))


_PROBE = """
import json, sys
sys.path.insert(0, {tests!r})
from cpu_profile import openblas_core
from test_fleet import _recorded_rounds, _simd_loops
print(json.dumps({{"core": openblas_core(), "simd": _simd_loops(), "rounds": _recorded_rounds()}}))
"""


def test_recorded_rounds_do_not_depend_on_the_cpu():
    # an AVX2 machine drove every pinned round with other controls than an AVX-512 one: the
    # planner smoothed routes with np.convolve, a BLAS dot whose OpenBLAS kernel is chosen per
    # CPU. Replayed under OpenBLAS's oldest x86-64 kernel and with every NumPy SIMD loop
    # dispatched down to the baseline, the rounds must keep the recorded bits
    native = openblas_core()
    env = os.environ | {
        "OPENBLAS_CORETYPE": "Prescott",
        "NPY_DISABLE_CPU_FEATURES": " ".join(_all_simd_loops()),
        "NUMBA_CPU_NAME": "generic",
        "NUMBA_CACHE_DIR": str(Path(os.environ.get("TMPDIR", "/tmp")) / "qmarl-numba-generic"),
    }
    probe = _PROBE.format(tests=str(Path(__file__).parent))
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.splitlines()[-1])
    assert native is None or got["core"] != native  # another BLAS kernel did run
    assert got["simd"] == []  # and NumPy used none of its dispatched SIMD loops
    assert got["rounds"] == json.loads(RECORDED.read_text())["rounds"]


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    RECORDED.write_text(json.dumps({"rounds": _recorded_rounds()}, indent=1) + "\n")

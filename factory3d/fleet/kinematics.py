"""How one AMR moves along a path: the speed profile, free-flow times and pure pursuit.

Everything here is about a single robot and a planner path (an ``(n, 2)`` array of points
``spacing`` apart); the fleet controller (:mod:`factory3d.fleet.controller`) applies it to all robots at
once. The reference time ``tau_ref`` of the delay utility (eq. 3 with physics, see
``docs/model.md``) is the free-flow time of the reference trip.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.floorplan.scenario import Scenario
from factory3d.numerics import cmul, kernel, moving_average, np_max, np_min, np_sign

__all__ = [
    "ACCEL",
    "CRUISE",
    "LAT_ACCEL",
    "OMEGA_MAX",
    "free_flow_time",
    "pure_pursuit",
    "reference_time",
    "speed_profile",
    "stopping_speed",
]

CRUISE = 1.2  # m/s, cruise speed (the AMR's top speed is 1.5 m/s)
ACCEL = 2.0  # m/s^2, longitudinal acceleration and deceleration limit
LAT_ACCEL = 1.5  # m/s^2, lateral acceleration limit in curves
OMEGA_MAX = 2.0  # rad/s, yaw-rate limit
TURN_IN_PLACE = 1.2  # rad: a look-ahead point further off the nose than this turns in place
TURN_RATE = 1.2  # rad/s of a turn in place
MIN_TURN_SPEED = 0.25  # m/s used for the yaw rate of a curve when driving slower


def speed_profile(path: np.ndarray, v_max: float = CRUISE) -> np.ndarray:
    """Speed limit at each path point: cruise, curve (a_lat / kappa), and braking to the end."""
    n = len(path)
    v = np.full(n, v_max)
    if n >= 3:
        a, b, c = path[:-2], path[1:-1], path[2:]
        ab, bc, ac = (
            np.linalg.norm(b - a, axis=1),
            np.linalg.norm(c - b, axis=1),
            np.linalg.norm(c - a, axis=1),
        )
        cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        kappa = 2 * cross / np.maximum(ab * bc * ac, 1e-9)
        v[1:-1] = np.minimum(v_max, np.sqrt(LAT_ACCEL / np.maximum(kappa, 1e-6)))
        v = np.minimum(v, moving_average(np.pad(v, 2, mode="edge"), 5))
    ds = np.linalg.norm(np.diff(path, axis=0), axis=1)
    v[-1] = 0.0
    for k in range(n - 2, -1, -1):  # braking into the end
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * ACCEL * ds[k]))
    return v


def free_flow_time(path: np.ndarray, v_max: float = CRUISE) -> float:
    """Seconds to drive ``path`` alone from standstill to standstill under the speed profile."""
    v = speed_profile(path, v_max)
    ds = np.linalg.norm(np.diff(path, axis=0), axis=1)
    vf = np.empty_like(v)
    vf[0] = 0.0
    for k in range(len(ds)):
        vf[k + 1] = min(v[k + 1], math.sqrt(vf[k] ** 2 + 2 * ACCEL * ds[k]))
    mid = np.maximum(0.5 * (vf[:-1] + vf[1:]), 0.05)
    return float((ds / mid).sum())


def reference_time(scenario: Scenario, n_amrs: int | None = None) -> float:
    """``tau_ref``: free-flow seconds of the reference trip pick-up -> nearest warehouse ->
    pick-up with no other robots, from the planner's paths and speed profile, including the
    unloading dwell; averaged over the home bays of the first ``n_amrs`` AMRs."""
    dwell = float(scenario.constants["dwell_dock"])
    times = []
    for home in scenario.spawns[: n_amrs or scenario.n_amrs]:
        best = min(
            free_flow_time(scenario.leg(home, w)) + free_flow_time(scenario.leg(w, home))
            for w in scenario.warehouses
        )
        times.append(best + dwell)
    return float(np.mean(times))


@kernel
def stopping_speed(limit, stop_dist, stop_tol: float, creep: float, out) -> None:
    """The speed to drive now, into ``out``: the path's ``limit``, but braking at ``ACCEL``
    so as to stand still ``stop_dist`` ahead, and at least ``creep`` until within
    ``stop_tol`` of it (:mod:`factory3d.numerics`: NumPy's min/max)."""
    for k in range(limit.size):
        dist = stop_dist[k]
        if dist < 0.02:
            out[k] = 0.0
            continue
        v = np_min(limit[k], math.sqrt(np_max(2 * ACCEL * (dist - 0.02), 0.0)))
        out[k] = np_max(v, creep * (dist > stop_tol))


@kernel
def pure_pursuit(look, z, h, v_des, v_now, moving, dv_max: float, v_out, w_out) -> None:
    """Unicycle commands ``(v, omega)`` steering every robot towards its look-ahead point,
    written into ``v_out`` and ``w_out``.

    Positions ``z`` and ``look`` are complex numbers (x + iy), headings ``h = e^{i yaw}``.
    The speed ``v_des`` is reached within ``dv_max`` of the current command ``v_now``; the yaw
    rate is the pure-pursuit curvature ``2 y / (x^2 + y^2)`` of the point in the robot's frame
    times the speed, and a point far off the nose turns the robot in place. Robots that are
    not ``moving`` get zeros. The point's frame is NumPy's complex product
    (:mod:`factory3d.numerics`), so the commands are those of the vectorised NumPy
    formulation bit for bit. (The bearing test uses the C library's ``atan2``, which differs
    from NumPy's SIMD ``arctan2`` in the last bit for some inputs: only a point within that
    bit of ``TURN_IN_PLACE`` could be judged differently.)
    """
    for k in range(z.size):
        local = cmul(look[k] - z[k], h[k].conjugate())
        lx, ly = local.real, local.imag
        turn = abs(math.atan2(ly, lx)) > TURN_IN_PLACE
        go, want, now = moving[k], v_des[k], v_now[k]
        if not go or (turn and want > 0):
            want = 0.0
        v = np_min(np_max(want, now - dv_max), now + dv_max)
        v_out[k] = v
        if not go:
            w_out[k] = 0.0
            continue
        if turn:
            w = np_sign(ly) * TURN_RATE
        else:
            curv = 2 * ly / np_max(lx * lx + ly * ly, 1e-6)
            w = curv * np_max(abs(v), MIN_TURN_SPEED) * np_sign(v + 1e-9)
        w_out[k] = np_min(np_max(w, -OMEGA_MAX), OMEGA_MAX)

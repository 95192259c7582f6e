"""How one AMR moves along a path: the speed profile, free-flow times and pure pursuit.

Everything here is about a single robot and a planner path (an ``(n, 2)`` array of points
``spacing`` apart); the fleet controller (:mod:`factory3d.fleet`) applies it to all robots at
once. The reference time ``tau_ref`` of the delay utility (eq. 3 with physics, see
``docs/model.md``) is the free-flow time of the reference trip.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.scenario import Scenario

__all__ = [
    "ACCEL",
    "CRUISE",
    "LAT_ACCEL",
    "OMEGA_MAX",
    "free_flow_time",
    "pure_pursuit",
    "reference_time",
    "scalar_max",
    "scalar_min",
    "scalar_sign",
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
        v = np.minimum(v, np.convolve(np.pad(v, 2, mode="edge"), np.ones(5) / 5, "valid"))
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


def stopping_speed(limit: np.ndarray, stop_dist: np.ndarray, stop_tol: float, creep: float):
    """The speed to drive now: the path's ``limit``, but braking at ``ACCEL`` so as to stand
    still ``stop_dist`` ahead, and at least ``creep`` until within ``stop_tol`` of it."""
    out = []
    for cap, dist in zip(limit.tolist(), stop_dist.tolist(), strict=True):  # scalar: see scalar_max
        if dist < 0.02:
            out.append(0.0)
            continue
        v = scalar_min(cap, math.sqrt(scalar_max(2 * ACCEL * (dist - 0.02), 0.0)))
        out.append(scalar_max(v, creep * (dist > stop_tol)))
    return np.array(out)


def pure_pursuit(
    look: np.ndarray,
    z: np.ndarray,
    h: np.ndarray,
    v_des: np.ndarray,
    v_now: np.ndarray,
    moving: np.ndarray,
    dv_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Unicycle commands ``(v, omega)`` steering every robot towards its look-ahead point.

    Positions ``z`` and ``look`` are complex numbers (x + iy), headings ``h = e^{i yaw}``.
    The speed ``v_des`` is reached within ``dv_max`` of the current command ``v_now``; the yaw
    rate is the pure-pursuit curvature ``2 y / (x^2 + y^2)`` of the point in the robot's frame
    times the speed, and a point far off the nose turns the robot in place. Robots that are
    not ``moving`` get zeros.

    The point's frame and bearing are NumPy's (complex product, ``arctan2``); the rest is
    scalar Python, cheaper for a handful of robots and the same IEEE operations: ``scalar_max`` and
    ``scalar_min`` return what ``np.maximum`` and ``np.minimum`` return (the second argument on a
    tie, as for 0.0 and -0.0), ``scalar_sign`` what ``np.sign`` returns.
    """
    local = (look - z) * np.conj(h)
    turns = (np.abs(np.arctan2(local.imag, local.real)) > TURN_IN_PLACE).tolist()
    v_out, w_out = [], []
    for p, turn, want, now, go in zip(
        local.tolist(), turns, v_des.tolist(), v_now.tolist(), moving.tolist(), strict=True
    ):
        if not go or (turn and want > 0):
            want = 0.0
        v = scalar_min(scalar_max(want, now - dv_max), now + dv_max)
        v_out.append(v)
        if not go:
            w_out.append(0.0)
            continue
        lx, ly = p.real, p.imag
        if turn:
            w = scalar_sign(ly) * TURN_RATE
        else:
            curv = 2 * ly / scalar_max(lx * lx + ly * ly, 1e-6)
            w = curv * scalar_max(abs(v), MIN_TURN_SPEED) * scalar_sign(v + 1e-9)
        w_out.append(scalar_min(scalar_max(w, -OMEGA_MAX), OMEGA_MAX))
    return np.array(v_out), np.array(w_out)


def scalar_max(a: float, b: float) -> float:
    """``np.maximum(a, b)`` of two floats (b on a tie; NaN propagates)."""
    return a if a > b or a != a else b


def scalar_min(a: float, b: float) -> float:
    """``np.minimum(a, b)`` of two floats (b on a tie; NaN propagates)."""
    return a if a < b or a != a else b


def scalar_sign(x: float) -> float:
    """``np.sign(x)`` of a float: -1.0, 0.0 or 1.0 (NaN stays NaN)."""
    if x > 0:
        return 1.0
    if x < 0:
        return -1.0
    return x if x != x else 0.0

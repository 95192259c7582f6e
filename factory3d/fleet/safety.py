"""Safety envelopes: no command may move a robot into space another robot may still need.

The fleet's yielding rules (:mod:`factory3d.fleet.traffic`) decide who should go; this layer makes
sure that whatever they decide, robots never touch. Every control tick each robot's **plan** is
its command for the next tick followed by braking to a stop at the controller's deceleration
limit (curvature kept), predicted as a unicycle and sampled ``SUBSTEPS`` times per tick. Its
**fallback** is braking now. A plan is accepted only if its footprints (the 0.9 m x 0.6 m
chassis, each half extent grown by ``MARGIN``) come closer than ``LAG`` times the pair's
speeds (the actuators' lag: a robot told to brake rolls on for a moment), at the same sampled
instants, to no other robot's accepted plan nor to the fallback of any robot not yet decided;
robots are decided in priority order (``order``), and a robot whose plan fails brakes.

Why that never ends in a touch (up to the prediction error the margin covers): a robot's
fallback this tick is the continuation of the plan it was granted last tick, which was checked
against everybody's then-granted plans; each decided plan is checked against every later
robot's fallback, so a fallback never runs into a granted plan; and every plan ends at rest, so
checking the last sample covers the time after the horizon. Pairs already closer than the
margins (after a tracking error) may only move apart.

Cost: one compiled kernel per tick (:mod:`factory3d.numerics`). Pairs are pruned exactly
before any plan is predicted: every sample of a plan lies within its path length of where the
robot is now (speeds only fall after the first tick), and footprints whose centres are further
apart than twice the circumscribed radius cannot overlap, so a pair further apart than both
path lengths and that distance has a positive gap at every sample and cannot conflict. The
pairs left get the separating-axis test at every sample.

Positions are complex numbers (x + iy), headings angles (rad).
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.fleet.kinematics import CRUISE
from factory3d.floorplan.stations import AMR_HALF, AMR_RADIUS
from factory3d.numerics import cabs, cmul, kernel, np_max, np_min, np_sign

__all__ = ["SafetyEnvelope", "footprint_gap"]

MARGIN = 0.03  # m added to each half extent of a footprint (a gap of 2 x MARGIN is kept)
# s of motion the actuators lag behind a command: a pair keeps a further gap of LAG times the
# sum of their speeds (a robot commanded to brake still rolls on for a moment)
LAG = 0.05
SUBSTEPS = 2  # sampled instants per control tick
TOP_SPEED = CRUISE  # m/s, the fastest commanded speed: sizes the horizon


@kernel
def footprint_gap(za: complex, ha: complex, zb: complex, hb: complex, a0: float, a1: float):
    """Signed gap (m) between rectangles of half extents ``(a0, a1)`` at (za, heading ha) and
    (zb, hb): the largest gap between their projections on the four edge normals (the
    separating-axis test), negative when they overlap. Headings are unit complex numbers."""
    d, hac, hbc = zb - za, ha.conjugate(), hb.conjugate()
    c = cmul(hb, hac)
    cos, sin = abs(c.real), abs(c.imag)
    along = a0 + a0 * cos + a1 * sin  # both boxes' extents on a long axis
    across = a1 + a0 * sin + a1 * cos  # ... on a short axis
    da, db = cmul(d, hac), cmul(d, hbc)
    gap = np_max(abs(da.real) - along, abs(da.imag) - across)
    return np_max(gap, np_max(abs(db.real) - along, abs(db.imag) - across))


@kernel
def _plan(z: complex, yaw: float, v1: float, w1: float, dt: float, dv: float, pos, head):
    """Samples 1.. of driving ``(v1, w1)`` for one tick (``SUBSTEPS`` samples ``dt`` apart),
    then braking by ``dv`` per tick along the same curvature until at rest, into ``pos`` and
    ``head`` (unit headings); sample 0 is where the robot is now. The unicycle is integrated
    at each sample's mid-interval heading."""
    pos[0] = z
    head[0] = complex(math.cos(yaw), math.sin(yaw))
    sign = np_sign(v1)
    div = v1 if v1 != 0 else 1.0
    turned = 0.0
    moved = 0j
    for s in range(pos.size - 1):
        if s < SUBSTEPS:
            speed, omega = v1, w1
        else:
            speed = np_max(abs(v1) - (s // SUBSTEPS) * dv, 0.0) * sign
            omega = w1 * (speed / div)
        turn = omega * dt
        turned = turn if s == 0 else turned + turn
        theta = yaw + turned
        mid = theta - 0.5 * turn
        step = speed * dt
        d = cmul(complex(step, 0.0), complex(math.cos(mid), math.sin(mid)))
        moved = d if s == 0 else moved + d
        pos[s + 1] = z + moved
        head[s + 1] = complex(math.cos(theta), math.sin(theta))


@kernel
def _envelope(
    z,
    yaw,
    v,
    omega,
    v_now,
    w_now,
    order,
    tick,
    dv,
    ticks,
    a0,
    a1,
    contact,
    near,
    vetoed_by,
    v_out,
    w_out,
):
    """The envelope of one tick: ``v_out``/``w_out`` are ``v``/``omega`` with every unsafe
    plan replaced by its fallback, ``vetoed_by[i, j]`` whether i braked for j; returns whether
    anybody braked. ``w_now``: the yaw rates applied last tick."""
    n = z.size
    v_out[:] = v
    w_out[:] = omega
    vetoed_by[:, :] = False
    reach = np.empty(n)
    mover = np.empty(n, dtype=np.bool_)
    for k in range(n):
        mover[k] = v[k] != 0 or omega[k] != 0 or v_now[k] != 0
        speed = max(abs(v[k]), abs(v_now[k]) - dv, 0.0)
        length = speed
        for t in range(1, ticks):
            if speed > t * dv:
                length += speed - t * dv
        reach[k] = tick * length
    close = np.zeros((n, n), dtype=np.bool_)
    involved = np.zeros(n, dtype=np.bool_)
    anyone = False
    for i in range(n):
        for j in range(i + 1, n):
            if mover[i] or mover[j]:
                d = cabs(z[j].real - z[i].real, z[j].imag - z[i].imag)
                if d < near and d <= reach[i] + reach[j] + contact:
                    close[i, j] = close[j, i] = involved[i] = involved[j] = anyone = True
    if not anyone:
        return False
    samples = ticks * SUBSTEPS + 1
    pos = np.empty((2, n, samples), dtype=np.complex128)  # [plan 0 / fallback 1, robot, sample]
    head = np.empty((2, n, samples), dtype=np.complex128)
    v_fb, w_fb = np.zeros(n), np.zeros(n)
    dt = tick / SUBSTEPS
    for k in range(n):
        if not involved[k]:
            continue
        vn = v_now[k]
        v_fb[k] = np_sign(vn) * np_max(abs(vn) - dv, 0.0)  # braking now, curvature kept
        w_fb[k] = w_now[k] * (v_fb[k] / vn if vn != 0 else 0.0)
        _plan(z[k], yaw[k], v[k], omega[k], dt, dv, pos[0, k], head[0, k])
        _plan(z[k], yaw[k], v_fb[k], w_fb[k], dt, dv, pos[1, k], head[1, k])
    # conflict[r, i, j]: i's plan overlaps j's plan (r = 0) or fallback (r = 1) at a sample
    # by more than they overlap now (pairs closer than the margins may only move apart)
    conflict = np.zeros((2, n, n), dtype=np.bool_)
    anyone = False
    for i in range(n):
        for j in range(n):
            if not close[i, j]:
                continue
            now = footprint_gap(pos[0, i, 0], head[0, i, 0], pos[0, j, 0], head[0, j, 0], a0, a1)
            lag = LAG * (np_max(abs(v[i]), abs(v_now[i])) + np_max(abs(v[j]), abs(v_now[j])))
            limit = np_min(now - 1e-3, lag)
            for r in range(2):
                for s in range(1, samples):
                    gap = footprint_gap(
                        pos[0, i, s], head[0, i, s], pos[r, j, s], head[r, j, s], a0, a1
                    )
                    if gap < limit:
                        conflict[r, i, j] = anyone = True
                        break
    if not anyone:
        return False
    # grant plans in priority order: against the granted plans of the robots decided before,
    # and the fallbacks of the others
    granted = np.ones(n, dtype=np.bool_)
    decided = np.zeros(n, dtype=np.bool_)
    vetoed = False
    for t in range(order.size):
        i = order[t]
        if not involved[i]:
            continue
        for j in range(n):
            if conflict[0 if decided[j] and granted[j] else 1, i, j]:
                vetoed_by[i, j] = True
                granted[i] = False
        if not granted[i]:
            vetoed = True
            v_out[i], w_out[i] = v_fb[i], w_fb[i]
        decided[i] = True
    return vetoed


class SafetyEnvelope:
    """The safety layer of N robots controlled every ``tick`` seconds with speed steps of at
    most ``dv_max`` per tick."""

    def __init__(self, n: int, tick: float, dv_max: float):
        self.n, self.tick, self.dv = n, tick, dv_max
        self.ticks = int(math.ceil(TOP_SPEED / dv_max)) + 1  # plan horizon: until at rest
        self.half = (AMR_HALF[0] + MARGIN, AMR_HALF[1] + MARGIN)
        # footprints whose centres are further apart than this cannot overlap (twice the
        # circumscribed radius, and a centimetre that no rounding error comes near)
        # (plus the largest lag gap, which pairs that close must keep)
        self.contact = 2 * math.hypot(*self.half) + 0.01 + 2 * LAG * TOP_SPEED
        # robots further apart than this cannot meet within the horizon
        reach = TOP_SPEED * tick * self.ticks
        self.near = 2 * (reach + AMR_RADIUS + MARGIN * math.sqrt(2) + LAG * TOP_SPEED)
        self.w_cmd = np.zeros(n)  # last applied yaw rate
        self.vetoed_by = np.zeros((n, n), dtype=bool)  # [i, j]: i braked for j last tick
        self.vetoed = False  # whether anybody braked last tick

    def filter(self, z, yaw, v, omega, v_now, order) -> tuple[np.ndarray, np.ndarray]:
        """Commands ``(v, omega)`` with every unsafe plan replaced by its fallback; sets
        ``vetoed_by`` (who braked for whom, in place) and ``vetoed`` (whether anybody braked).
        ``order``: robot indices, highest priority first."""
        v_out, w_out = np.empty(self.n), np.empty(self.n)
        self.vetoed = _envelope(
            z,
            yaw,
            v,
            omega,
            v_now,
            self.w_cmd,
            np.asarray(order),
            self.tick,
            self.dv,
            self.ticks,
            *self.half,
            self.contact,
            self.near,
            self.vetoed_by,
            v_out,
            w_out,
        )
        self.w_cmd = w_out
        return v_out, w_out

"""Safety envelopes: no command may move a robot into space another robot may still need.

The fleet's yielding rules (:mod:`factory3d.traffic`) decide who should go; this layer makes
sure that whatever they decide, robots never touch. Every control tick each robot's **plan** is
its command for the next tick followed by braking to a stop at the controller's deceleration
limit (curvature kept), predicted as a unicycle and sampled ``SUBSTEPS`` times per tick. Its
**fallback** is braking now. A plan is accepted only if its footprints (the 0.9 m x 0.6 m
chassis, each half extent grown by ``MARGIN``) overlap, at the same sampled instants, with no
other robot's accepted plan nor with the fallback of any robot not yet decided; robots are
decided in priority order (``order``), and a robot whose plan fails brakes.

Why that never ends in a touch (up to the prediction error the margin covers): a robot's
fallback this tick is the continuation of the plan it was granted last tick, which was checked
against everybody's then-granted plans; each decided plan is checked against every later
robot's fallback, so a fallback never runs into a granted plan; and every plan ends at rest, so
checking the last sample covers the time after the horizon. Pairs already closer than the
margins (after a tracking error) may only move apart.

Cost: most pairs are settled without predicting any plan, by exact pruning (a pruned pair
provably has a positive gap at every sample, so the decisions are those of checking every
pair): robots further apart than both plans' path lengths and twice the footprint's
circumscribed radius, or whose swept capsules keep that far apart
(:meth:`SafetyEnvelope.candidates`); the pairs left are predicted, and only those whose sampled
centres come that close get the separating-axis test.

Positions are complex numbers (x + iy), headings angles (rad).
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.kinematics import CRUISE
from factory3d.scenario import AMR_HALF, AMR_RADIUS

__all__ = ["SafetyEnvelope", "separation"]

MARGIN = 0.03  # m added to each half extent of a footprint (a gap of 2 x MARGIN is kept)
SUBSTEPS = 2  # sampled instants per control tick
TOP_SPEED = CRUISE  # m/s, the fastest commanded speed: sizes the horizon
_any = np.logical_or.reduce


def separation(za, ha, zb, hb, half: tuple[float, float]) -> np.ndarray:
    """Signed gap (m) between rectangles of half extents ``half`` at (za, heading ha) and
    (zb, hb): the largest gap between their projections on the four edge normals (the
    separating-axis test), negative when they overlap. Headings are unit complex numbers; all
    arguments broadcast."""
    a0, a1 = half
    d = zb - za
    c = hb * np.conj(ha)
    cos, sin = np.abs(c.real), np.abs(c.imag)
    along = a0 + a0 * cos + a1 * sin  # both boxes' extents on a long axis
    across = a1 + a0 * sin + a1 * cos  # ... on a short axis
    da, db = d * np.conj(ha), d * np.conj(hb)
    gap = np.maximum(np.abs(da.real) - along, np.abs(da.imag) - across)
    return np.maximum(gap, np.maximum(np.abs(db.real) - along, np.abs(db.imag) - across))


def segment_gap(p0: complex, p1: complex, q0: complex, q1: complex) -> float:
    """Distance between the segments p0-p1 and q0-q1 (points allowed), in scalar Python."""
    dp, dq = p1 - p0, q1 - q0
    if not dq:
        return _to_segment(q0, p0, dp)
    if not dp:
        return _to_segment(p0, q0, dq)
    if (_cross(dp, q0 - p0) > 0) != (_cross(dp, q1 - p0) > 0) and (_cross(dq, p0 - q0) > 0) != (
        _cross(dq, p1 - q0) > 0
    ):
        return 0.0  # they cross
    return min(
        _to_segment(q0, p0, dp),
        _to_segment(q1, p0, dp),
        _to_segment(p0, q0, dq),
        _to_segment(p1, q0, dq),
    )


def _cross(a: complex, b: complex) -> float:
    return a.real * b.imag - a.imag * b.real


def _to_segment(x: complex, a: complex, d: complex) -> float:
    """Distance from x to the segment from a to a + d."""
    span = d.real * d.real + d.imag * d.imag
    t = 0.0 if span == 0 else min(max(((x - a) * d.conjugate()).real / span, 0.0), 1.0)
    return abs(x - a - d * t)


class SafetyEnvelope:
    """The safety layer of N robots controlled every ``tick`` seconds with speed steps of at
    most ``dv_max`` per tick."""

    def __init__(self, n: int, tick: float, dv_max: float):
        self.n, self.tick, self.dv = n, tick, dv_max
        self.ticks = int(math.ceil(TOP_SPEED / dv_max)) + 1  # plan horizon: until at rest
        self.half = (AMR_HALF[0] + MARGIN, AMR_HALF[1] + MARGIN)
        # speed lost by braking at each sample
        self.sample_loss = np.repeat(np.arange(self.ticks), SUBSTEPS) * dv_max
        self.dt = tick / SUBSTEPS
        self.brake_steps = np.arange(1, self.ticks) * dv_max  # speed lost after 1, 2, ... ticks
        self.brake_list = self.brake_steps.tolist()
        # footprints whose centres are further apart than this cannot overlap (twice the
        # circumscribed radius, and a centimetre that no rounding error comes near)
        self.contact = 2 * math.hypot(*self.half) + 0.01
        self.offdiag = ~np.eye(n, dtype=bool)
        # robots further apart than this cannot meet within the horizon
        reach = TOP_SPEED * tick * self.ticks
        self.near = 2 * (reach + AMR_RADIUS + MARGIN * math.sqrt(2))
        self.w_cmd = np.zeros(n)  # last applied yaw rate
        self.vetoed_by = np.zeros((n, n), dtype=bool)  # [i, j]: i braked for j last tick
        self.vetoed = False  # whether anybody braked last tick
        self.layouts: dict = {}  # candidate pairs -> their index arrays (see _layout)

    def plans(self, z, yaw, v1, w1) -> tuple[np.ndarray, np.ndarray]:
        """Sampled positions and unit headings (each (N, S)) of driving ``(v1, w1)`` for one
        tick, then braking by ``dv_max`` per tick along the same curvature until at rest."""
        v = v1[:, None]
        speed = np.maximum(np.abs(v) - self.sample_loss, 0.0)
        speed *= np.sign(v)
        speed[:, :SUBSTEPS] = v
        # speed / v1, and 0 where v1 = 0 (there speed is 0 after the first tick, whose
        # yaw rate is w1 itself)
        omega = w1[:, None] * (speed / np.where(v != 0, v, 1.0))
        omega[:, :SUBSTEPS] = w1[:, None]
        turn = omega * self.dt
        theta = yaw[:, None] + np.cumsum(turn, axis=1)
        heading = np.exp(1j * (theta - 0.5 * turn))  # (0.5 omega) dt = 0.5 (omega dt) exactly
        pos = z[:, None] + np.cumsum(speed * self.dt * heading, axis=1)
        return pos, np.exp(1j * theta)

    def fallback(self, v_now: np.ndarray, w_now: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Braking now: ``(v, omega)`` one speed step closer to rest, curvature kept."""
        v = np.sign(v_now) * np.maximum(np.abs(v_now) - self.dv, 0.0)
        ratio = np.divide(v, v_now, out=np.zeros_like(v), where=v_now != 0)
        return v, w_now * ratio

    def path_length(self, speed: np.ndarray) -> np.ndarray:
        """Length (m) of the plans that start at ``|speed|``: one tick at it, then braking."""
        lost = np.maximum(speed[:, None] - self.brake_steps, 0.0)
        return self.tick * (speed + lost.sum(axis=1))

    def candidates(self, z, yaw, v, omega, v_now) -> list[tuple[int, int]] | None:
        """The pairs ``(i, j)``, ``i < j``, whose plans or fallbacks might overlap this tick, at
        least one of them moving (None: no pair). Exact pruning: every sampled position of a
        plan lies within its path length of where the robot is now (speeds only fall after
        the first tick), and footprints whose centres are further apart than ``contact``
        cannot overlap, so a pair further apart than both path lengths and ``contact`` has a
        positive gap at every sample: no conflict. A pair left is pruned as well when the
        capsules holding their samples (:meth:`_sweep`) keep ``contact`` apart. (Scalar Python:
        six robots cost less than the NumPy calls; the bounds leave a centimetre, far more
        than any rounding.)"""
        vl, wl, nl = v.tolist(), omega.tolist(), v_now.tolist()
        movers = [a != 0 or b != 0 or c != 0 for a, b, c in zip(vl, wl, nl, strict=True)]
        if not any(movers):
            return None
        dv, steps, tick = self.dv, self.brake_list, self.tick
        reach = []
        for a, c in zip(vl, nl, strict=True):
            speed = max(abs(a), abs(c) - dv, 0.0)
            length = speed
            for lost in steps:
                if speed > lost:
                    length += speed - lost
            reach.append(tick * length)
        if 2 * max(reach) + self.contact > self.near - 0.02:  # speeds beyond the horizon's
            return self._candidates_far(z, v, omega, v_now)
        zl, contact, n = z.tolist(), self.contact, self.n
        pairs = []
        sweeps: dict[int, tuple | None] = {}
        w_now = self.w_cmd.tolist()
        for i in range(n):
            zi, ri, mi = zl[i], reach[i] + contact, movers[i]
            for j in range(i + 1, n):
                if (mi or movers[j]) and abs(zl[j] - zi) <= ri + reach[j]:
                    for k in (i, j):
                        if k not in sweeps:
                            motion = (vl[k], wl[k], nl[k], w_now[k])
                            sweeps[k] = self._sweep(zl[k], yaw[k], *motion)
                    a, b = sweeps[i], sweeps[j]
                    if (
                        a is None
                        or b is None
                        or segment_gap(*a[:2], *b[:2]) <= (contact + a[2] + b[2])
                    ):
                        pairs.append((i, j))
        return pairs or None

    def _sweep(self, zk, yaw, v, w, v_now, w_now) -> tuple[complex, complex, float] | None:
        """A capsule ``(start, end, radius)`` holding every sample of robot k's plan (``v``,
        ``w``) and fallback (braking from ``v_now``, its yaw rate ``w_now`` scaled down with
        the speed), or None if it bends too much to say. Each is an arc of constant curvature
        ``kappa`` and length ``L`` (:meth:`path_length`) from ``zk`` along the heading
        (backwards when reversing); the heading turns by at most ``kappa L`` on it, so for
        ``kappa L <= 1`` its samples lie within ``kappa L^2`` of the straight segment from
        ``zk`` of length ``L``. Standing (speed 0): the point ``zk``."""
        h = complex(math.cos(yaw), math.sin(yaw))
        ahead = behind = radius = 0.0
        for speed, start, turn in ((abs(v), v, w), (max(abs(v_now) - self.dv, 0.0), v_now, w_now)):
            if speed == 0:
                continue
            length = speed
            for lost in self.brake_list:
                if speed > lost:
                    length += speed - lost
            length *= self.tick
            bend = abs(turn / start) * length
            if bend > 1.0:
                return None
            radius = max(radius, bend * length)
            if start > 0:
                ahead = max(ahead, length)
            else:
                behind = max(behind, length)
        return zk - h * behind, zk + h * ahead, radius

    def _candidates_far(self, z, v, omega, v_now) -> list[tuple[int, int]] | None:
        """:meth:`candidates` for speeds whose plans reach beyond ``near`` (the prefilter of
        pairs, which then decides)."""
        movers = (v != 0) | (omega != 0) | (v_now != 0)
        rel = np.abs(z[None, :] - z[:, None])
        reach = self.path_length(np.maximum(np.abs(v), np.maximum(np.abs(v_now) - self.dv, 0.0)))
        close = (rel < self.near) & (rel <= reach[:, None] + reach[None, :] + self.contact)
        close &= (movers[:, None] | movers[None, :]) & np.triu(self.offdiag)
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(close), strict=True)] or None

    def filter(self, z, yaw, v, omega, v_now, order) -> tuple[np.ndarray, np.ndarray]:
        """Commands ``(v, omega)`` with every unsafe plan replaced by its fallback; sets
        ``vetoed_by`` (who braked for whom) and ``vetoed`` (whether anybody braked).
        ``order``: robot indices, highest priority first."""
        if self.vetoed:
            self.vetoed_by = np.zeros((self.n, self.n), dtype=bool)
            self.vetoed = False
        pairs = self.candidates(z, yaw.tolist(), v, omega, v_now)
        if pairs is None:
            self.w_cmd = omega
            return v, omega
        idx, twice, plans_of, a, b, close = self._layout(tuple(pairs))
        m = len(idx)
        v_fb, w_fb = self.fallback(v_now, self.w_cmd)
        zi, yi = z[twice], yaw[twice]
        # command plans (rows :m) and fallbacks (rows m:) in one prediction
        pos, head = self.plans(
            zi, yi, np.concatenate((v, v_fb))[plans_of], np.concatenate((omega, w_fb))[plans_of]
        )
        # exact pruning again, per sample: plans whose centres stay further apart than
        # ``contact`` at every sample cannot overlap
        if (np.abs(pos[b] - pos[a]).min(axis=1) > self.contact).all():
            self.w_cmd = omega
            return v, omega
        # sample 0: where the robots are now (the gap that tracking errors may have closed)
        pos = np.concatenate((zi[:, None], pos), axis=1)
        head = np.concatenate((np.exp(1j * yi)[:, None], head), axis=1)
        sep = separation(
            pos[None, :m, :], head[None, :m, :], pos[:, None, :], head[:, None, :], self.half
        )  # [j's plan or fallback, i's plan, sample]
        gap = sep[:m, :, 0].T
        worst = sep[:, :, 1:].min(axis=2).T  # [i, j (plans :m, fallbacks m:)]
        conflict = (worst < np.tile(np.minimum(gap - 1e-3, 0.0), 2)) & np.tile(close, 2)
        granted = self._decide(conflict[:, :m], conflict[:, m:], idx, order)
        v, omega = v.copy(), omega.copy()
        brake = idx[~granted]
        v[brake], omega[brake] = v_fb[brake], w_fb[brake]
        self.w_cmd = omega
        return v, omega

    def _layout(self, pairs: tuple[tuple[int, int], ...]):
        """Index arrays of a set of candidate pairs (memoised: the same sets recur): the
        robots ``idx``, each twice (plans, fallbacks), which command or fallback each plan
        row starts with, the rows ``a``/``b`` whose samples the circle test compares (i's plan
        against j's plan and fallback, j's plan against i's fallback) and the (M, M) pair
        mask."""
        hit = self.layouts.get(pairs)
        if hit is not None:
            return hit
        who = sorted({k for pair in pairs for k in pair})
        m, row = len(who), {k: r for r, k in enumerate(who)}
        a, b = [], []
        close = np.zeros((m, m), dtype=bool)
        for i, j in pairs:
            ri, rj = row[i], row[j]
            a += (ri, ri, rj)
            b += (rj, m + rj, m + ri)
            close[ri, rj] = close[rj, ri] = True
        idx = np.array(who)
        hit = (idx, np.concatenate((idx, idx)), np.concatenate((idx, idx + self.n)))
        hit += (np.array(a), np.array(b), close)
        if len(self.layouts) >= 4096:
            self.layouts.clear()
        self.layouts[pairs] = hit
        return hit

    def _decide(self, cc, cb, idx, order) -> np.ndarray:
        """Grant plans in priority order; (M,) bool over ``idx``: plan granted."""
        granted = np.ones(len(idx), dtype=bool)
        if not (_any(cc, axis=None) or _any(cb, axis=None)):
            return granted
        pos = {int(k): m for m, k in enumerate(idx)}
        decided = np.zeros(len(idx), dtype=bool)
        for k in order:
            i = pos.get(int(k))
            if i is None:
                continue
            against = np.where(decided & granted, cc[i], cb[i])
            if _any(against):
                granted[i] = False
                self.vetoed_by[k, idx[against]] = True
                self.vetoed = True
            decided[i] = True
        return granted

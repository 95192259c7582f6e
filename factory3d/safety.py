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


class SafetyEnvelope:
    """The safety layer of N robots controlled every ``tick`` seconds with speed steps of at
    most ``dv_max`` per tick."""

    def __init__(self, n: int, tick: float, dv_max: float):
        self.n, self.tick, self.dv = n, tick, dv_max
        self.ticks = int(math.ceil(TOP_SPEED / dv_max)) + 1  # plan horizon: until at rest
        self.half = (AMR_HALF[0] + MARGIN, AMR_HALF[1] + MARGIN)
        self.step_index = np.arange(self.ticks)
        self.dt = tick / SUBSTEPS
        # robots further apart than this cannot meet within the horizon
        reach = TOP_SPEED * tick * self.ticks
        self.near = 2 * (reach + AMR_RADIUS + MARGIN * math.sqrt(2))
        self.w_cmd = np.zeros(n)  # last applied yaw rate
        self.vetoed_by = np.zeros((n, n), dtype=bool)  # [i, j]: i braked for j last tick

    def plans(self, z, yaw, v1, w1) -> tuple[np.ndarray, np.ndarray]:
        """Sampled positions and unit headings (each (N, S)) of driving ``(v1, w1)`` for one
        tick, then braking by ``dv_max`` per tick along the same curvature until at rest."""
        speed = np.maximum(np.abs(v1)[:, None] - self.step_index * self.dv, 0.0)
        speed *= np.sign(v1)[:, None]
        speed[:, 0] = v1
        ratio = np.divide(speed, v1[:, None], out=np.zeros_like(speed), where=v1[:, None] != 0)
        omega = w1[:, None] * ratio
        omega[:, 0] = w1
        speed = np.repeat(speed, SUBSTEPS, axis=1)
        omega = np.repeat(omega, SUBSTEPS, axis=1)
        theta = yaw[:, None] + np.cumsum(omega * self.dt, axis=1)
        heading = np.exp(1j * (theta - 0.5 * omega * self.dt))
        pos = z[:, None] + np.cumsum(speed * self.dt * heading, axis=1)
        return pos, np.exp(1j * theta)

    def fallback(self, v_now: np.ndarray, w_now: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Braking now: ``(v, omega)`` one speed step closer to rest, curvature kept."""
        v = np.sign(v_now) * np.maximum(np.abs(v_now) - self.dv, 0.0)
        ratio = np.divide(v, v_now, out=np.zeros_like(v), where=v_now != 0)
        return v, w_now * ratio

    def filter(self, z, yaw, v, omega, v_now, order) -> tuple[np.ndarray, np.ndarray]:
        """Commands ``(v, omega)`` with every unsafe plan replaced by its fallback; sets
        ``vetoed_by`` (who braked for whom). ``order``: robot indices, highest priority first."""
        self.vetoed_by = np.zeros((self.n, self.n), dtype=bool)
        rel = np.abs(z[None, :] - z[:, None])
        movers = (v != 0) | (omega != 0) | (v_now != 0)
        close = (rel < self.near) & (movers[:, None] | movers[None, :])
        np.fill_diagonal(close, False)
        if not _any(close, axis=None):
            self.w_cmd = omega
            return v, omega
        idx = np.flatnonzero(_any(close, axis=1))  # the robots that can meet someone
        v_fb, w_fb = self.fallback(v_now[idx], self.w_cmd[idx])
        cp, ch = self.plans(z[idx], yaw[idx], v[idx], omega[idx])
        bp, bh = self.plans(z[idx], yaw[idx], v_fb, w_fb)
        pair = close[np.ix_(idx, idx)]
        heading = np.exp(1j * yaw[idx])
        gap = separation(z[idx, None], heading[:, None], z[None, idx], heading[None, :], self.half)
        cc = self._conflicts(cp, ch, cp, ch, pair, gap)
        cb = self._conflicts(cp, ch, bp, bh, pair, gap)
        granted = self._decide(cc, cb, idx, order)
        v, omega = v.copy(), omega.copy()
        brake = idx[~granted]
        v[brake], omega[brake] = v_fb[~granted], w_fb[~granted]
        self.w_cmd = omega
        return v, omega

    def _conflicts(self, pa, ha, pb, hb, pair, gap) -> np.ndarray:
        """(M, M) bool: plan a of i and plan b of j overlap at some sampled instant; for pairs
        already overlapping now (``gap`` < 0, after a tracking error): overlap more."""
        sep = separation(pa[:, None, :], ha[:, None, :], pb[None, :, :], hb[None, :, :], self.half)
        worst = sep.min(axis=2)
        return (worst < np.minimum(gap - 1e-3, 0.0)) & pair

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
            decided[i] = True
        return granted

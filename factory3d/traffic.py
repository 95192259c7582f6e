"""Robots giving way to each other: yielding, and breaking the blocks robots get into.

An AMR stops when another lies in the corridor ahead of it (sized by both footprints and its
speed), and gives way to a lower-index AMR whose predicted track comes too close. Robots that
wait for each other in a cycle are found on the wait-for graph; the highest index with room
behind it reverses briefly (or one behind the cycle does), and if none can, the lowest index
gets the right of way, stopping only when about to touch.

Positions ``z`` and headings ``h`` are complex numbers (x + iy, e^{i yaw}), one per robot.
"""

from __future__ import annotations

import numpy as np

from factory3d.planner import OccupancyGrid
from factory3d.scenario import AMR_HALF

__all__ = ["Traffic", "waits_closure", "yield_check"]

CORRIDOR_HALF_WIDTH = 0.85  # m: a robot's half width (0.3) + another's circumscribed radius
SAFE_DISTANCE = 1.25  # m between centres that predicted tracks must keep
HORIZON = 2.5  # s of constant-velocity prediction
NEAR = 6.0  # m: robots further apart than this never interact in one tick
BACKOFF_TIME = 1.5  # s a robot reverses to resolve a mutual block
BACKOFF_SPEED = 0.25  # m/s
BLOCKED_LONG = 1.0  # s stopped by others after which the wait-for graph is searched for cycles
STALL_MEMORY = 5.0  # s a robot whose back-off the safety envelope stopped is not asked again
STUCK_LONG = 3.0  # s blocked in a cycle nobody can back out of before right of way is given
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


def yield_check(z, h, v_intent, v_now, moving, offdiag, lower, docked):
    """Who must stop: ``(stop, waits_for, touching)``, or Nones when nobody is near.

    (1) Never drive into a robot in the corridor ahead. (2) Give way to a higher-priority
    (lower-index) robot whose constant-velocity track comes closer than ``SAFE_DISTANCE``
    within ``HORIZON``, unless already standing in its way (then it stops for us). A robot that
    stands still has no track to yield to; robot i's track uses the speed it wants, j's what it
    drives. ``waits_for[i, j]``: i is stopped because of j (cycles of it are resolved by
    :class:`Traffic`); ``touching``: robots with another one right at their nose (a stop even
    with right of way). ``offdiag`` and ``lower`` are the (N, N) masks ``i != j`` and ``j < i``.
    """
    rel = z[None, :] - z[:, None]  # rel[i, j] = z_j - z_i
    near = (np.abs(rel) < NEAR) & moving[:, None]
    near &= offdiag
    if not _any(near, axis=None):
        return None, None, None
    hc = np.conj(h)[:, None]
    loc = rel * hc  # j in i's frame: forward (real), left (imag)
    fx, fy = loc.real, np.abs(loc.imag)
    # j's footprint seen from i: half extents along and across i's heading
    turn = h[None, :] * hc
    c, sn = np.abs(turn.real), np.abs(turn.imag)
    nose = AMR_HALF[0] + (AMR_HALF[0] * c + AMR_HALF[1] * sn)  # i's half length + j's along
    half_width = AMR_HALF[1] + (AMR_HALF[0] * sn + AMR_HALF[1] * c) + 0.06  # i's, j's, margin
    front = near & (fx > 0.2) & (fy < half_width)
    touching = front & (fx < nose + 0.12)
    # robots standing at a station are kept clear by the planner's keep-out lanes: only an
    # imminent touch stops a robot passing them
    ahead = np.where(
        docked[None, :], touching, front & (fx < nose + 0.3 + 1.2 * np.abs(v_now)[:, None])
    )
    blocked = _any(ahead, axis=1)
    speed_j = np.where(moving & ~blocked & (v_now > 0.05), v_now, 0.0)
    # only a driving higher-priority robot near i can make i give way
    yielding = near & lower & (speed_j > 0)[None, :]
    if not _any(yielding, axis=None):
        return blocked, ahead, _any(touching, axis=1)
    mine = h * np.where(moving, np.maximum(v_intent, 0.0), 0.0)
    dv = (h * speed_j)[None, :] - mine[:, None]
    t = np.minimum(
        np.maximum(-(rel * np.conj(dv)).real / np.maximum(np.abs(dv) ** 2, 1e-9), 0), HORIZON
    )
    conflict = yielding & (np.abs(rel + dv * t) < SAFE_DISTANCE)
    in_its_way = (fx.T > 0.0) & (fx.T < 2.5) & (fy.T < half_width.T)
    waits_for = ahead | (conflict & ~in_its_way)
    return _any(waits_for, axis=1), waits_for, _any(touching, axis=1)


def waits_closure(waits_for: np.ndarray) -> np.ndarray:
    """(N, N) bool: i waits for j, directly or through others (transitive closure)."""
    reach = waits_for.copy()
    for _ in range(int(np.ceil(np.log2(max(len(reach), 2)))) + 1):
        reach = reach | ((reach.astype(np.int32) @ reach.astype(np.int32)) > 0)
    return reach


class Traffic:
    """Yielding and block resolution for the N robots of one round.

    Per robot it keeps how long it has been stopped by others (``blocked_for``, s) and until
    when it reverses (``backing``) or ignores yielding (``right_of_way``), in sim seconds.
    """

    def __init__(self, n: int, grid: OccupancyGrid, tick: float):
        self.n, self.grid, self.tick = n, grid, tick
        self.offdiag = ~np.eye(n, dtype=bool)
        self.lower = np.tri(n, n, -1, dtype=bool)  # lower[i, j]: j < i, so j outranks i
        self.blocked_for = np.zeros(n)
        self.backing = np.zeros(n)
        self.right_of_way = np.zeros(n)
        self.vetoes = np.zeros((n, n), dtype=bool)  # [i, j]: i's safety envelope met j's
        self.vetoed = False  # whether ``vetoes`` has any entry
        self.stalled_until = np.zeros(n)  # sim time until which a robot is not asked to back
        self.until = 0.0  # no robot backs off or has the right of way after this sim time
        self.by_index = np.arange(n)

    def priority(self, now: float) -> np.ndarray:
        """Robot indices, highest priority first: those backing off or with the right of way,
        then by index."""
        if now >= self.until:
            return self.by_index
        special = (self.backing > now) | (self.right_of_way > now)
        return np.argsort(~special, kind="stable")

    def limit(self, z, h, v_des, v_now, moving, docked, now: float):
        """``(v_des, held)``: the desired speeds after yielding (0 to stop, negative to back
        off) and which robots yielding stopped or reversed (None: nobody is near anyone)."""
        if self.n == 1:
            return v_des, None
        stop, waits_for, touching = yield_check(
            z, h, v_des, v_now, moving, self.offdiag, self.lower, docked
        )
        if stop is None:
            self.blocked_for[:] = 0.0
            return v_des, None
        blocked = stop  # (yielding stops only robots that drive)
        if self.vetoed:  # braked by the safety envelope last tick: blocked as well
            vetoed = _any(self.vetoes, axis=1)
            waits_for = waits_for | self.vetoes
            stalled = vetoed & (self.backing > now)  # a back-off that cannot be driven
            self.stalled_until = np.where(stalled, now + STALL_MEMORY, self.stalled_until)
            self.backing = np.where(stalled, now, self.backing)
            blocked = (stop | vetoed) & moving
        self.blocked_for = np.where(blocked, self.blocked_for + self.tick, 0.0)
        if _any(self.blocked_for > BLOCKED_LONG):
            self._break_deadlocks(waits_for, z, h, moving, now)
        if now >= self.until:  # nobody backs off or has the right of way
            return np.where(stop, 0.0, v_des), stop
        passing = self.right_of_way > now
        stop = np.where(passing, touching, stop)
        back = self.backing > now
        if _any(back):
            back &= self.room_behind(z, h)
            self.backing = np.where(back, self.backing, np.minimum(self.backing, now))
        v_des = np.where(back, -BACKOFF_SPEED, np.where(stop, 0.0, v_des))
        return v_des, stop | back

    def _break_deadlocks(self, waits_for: np.ndarray, z, h, moving, now: float) -> None:
        """In every cycle of robots waiting for each other, the highest index that is driving
        and has room behind it reverses for ``BACKOFF_TIME`` (or, if none has, the highest of
        the robots waiting behind the cycle); if none can, the lowest index gets the right of
        way for as long (it stops only when about to touch). A robot whose last back-off the
        safety envelope stopped is passed over for ``STALL_MEMORY``, so another one tries."""
        reach = waits_closure(waits_for)
        cyc = reach & reach.T  # i and j wait for each other: a deadlock
        stuck = np.diag(cyc) & (self.blocked_for > BLOCKED_LONG) & (self.backing <= now)
        if not stuck.any():
            return
        can_back = self.room_behind(z, h) & moving & (self.stalled_until <= now)
        done: set[int] = set()
        for i in np.flatnonzero(stuck):
            members = [int(j) for j in np.flatnonzero(cyc[i])]
            if done.intersection(members):
                continue
            done.update(members)
            # robots queued up behind the cycle may have to make room first
            upstream = [
                int(j) for j in np.flatnonzero(reach[:, members].any(axis=1)) if j not in members
            ]
            for j in sorted(members, reverse=True) + sorted(upstream, reverse=True):
                if can_back[j]:
                    self.backing[j] = now + BACKOFF_TIME
                    self.blocked_for[j] = 0.0
                    self.until = max(self.until, now + BACKOFF_TIME)
                    break
            else:  # nobody can reverse: the first of them drives on, stopping only at contact
                j = members[0]
                if self.blocked_for[j] > STUCK_LONG:
                    self.right_of_way[j] = now + BACKOFF_TIME
                    self.blocked_for[j] = 0.0
                    self.until = max(self.until, now + BACKOFF_TIME)

    def room_behind(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Robots that can reverse: no obstacle and no other robot just behind them."""
        behind = z - 0.75 * h
        room = self.grid.clearance_at(np.column_stack([behind.real, behind.imag]))
        room = room > AMR_HALF[1] + 0.05
        rel = (z[None, :] - z[:, None]) * np.conj(h)[:, None]
        near_rear = (rel.real < -0.2) & (rel.real > -1.5) & (np.abs(rel.imag) < CORRIDOR_HALF_WIDTH)
        return room & ~near_rear.any(axis=1)

"""Robots giving way to each other: yielding, and breaking the blocks robots get into.

An AMR stops when another lies in the corridor ahead of it (sized by both footprints and its
speed), and gives way to a lower-index AMR whose predicted track comes too close. Robots that
wait for each other in a cycle are found on the wait-for graph; the highest index that can be
detoured around the others (``Traffic.detour``, the controller's
:mod:`~factory3d.fleet.detours`) is, else the highest index with room behind it reverses
briefly and waits while the others pass (or one behind the cycle does), and if none can, the
lowest index gets the right of way, stopping only when about to touch.

Positions ``z`` and headings ``h`` are complex numbers (x + iy, e^{i yaw}), one per robot.
"""

from __future__ import annotations

import numpy as np

from factory3d.floorplan.planner import OccupancyGrid
from factory3d.floorplan.stations import AMR_HALF
from factory3d.numerics import cabs, cmul, kernel, np_max, np_min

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
PASS_TIME = 4.0  # s a robot that backed out of a jam waits, the others having right of way
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


@kernel
def yield_check(z, h, v_intent, v_now, moving, docked, stop, waits_for, touching) -> bool:
    """Who must stop, into ``stop`` (N,), ``waits_for`` (N, N) and ``touching`` (N,); False
    (and the outputs untouched) when nobody is near anybody.

    (1) Never drive into a robot in the corridor ahead. (2) Give way to a higher-priority
    (lower-index) robot whose constant-velocity track comes closer than ``SAFE_DISTANCE``
    within ``HORIZON``, unless already standing in its way (then it stops for us). A robot that
    stands still has no track to yield to; robot i's track uses the speed it wants, j's what it
    drives. ``waits_for[i, j]``: i is stopped because of j (cycles of it are resolved by
    :class:`Traffic`); ``touching``: robots with another one right at their nose (a stop even
    with right of way). Robots standing at a station (``docked``) are kept clear by the
    planner's keep-out lanes: only an imminent touch stops a robot passing them.
    """
    n = z.size
    near = np.zeros((n, n), dtype=np.bool_)
    anyone = False
    for i in range(n):
        if moving[i]:
            for j in range(n):
                d = z[j] - z[i]
                if j != i and cabs(d.real, d.imag) < NEAR:
                    near[i, j] = anyone = True
    if not anyone:
        return False
    # fx[i, j], fy[i, j]: j in i's frame, forward and |left|; j's footprint seen from i
    fx, fy = np.empty((n, n)), np.empty((n, n))
    half_width = np.empty((n, n))
    ahead = waits_for
    for i in range(n):
        hc = h[i].conjugate()
        touching[i] = stop[i] = False
        for j in range(n):
            loc = cmul(z[j] - z[i], hc)
            fx[i, j], fy[i, j] = loc.real, abs(loc.imag)
            turn = cmul(h[j], hc)
            c, sn = abs(turn.real), abs(turn.imag)
            nose = AMR_HALF[0] + (AMR_HALF[0] * c + AMR_HALF[1] * sn)  # i's half length + j's
            half_width[i, j] = AMR_HALF[1] + (AMR_HALF[0] * sn + AMR_HALF[1] * c) + 0.06
            front = near[i, j] and fx[i, j] > 0.2 and fy[i, j] < half_width[i, j]
            touch = front and fx[i, j] < nose + 0.12
            touching[i] |= touch
            if docked[j]:
                ahead[i, j] = touch
            else:
                ahead[i, j] = front and fx[i, j] < nose + 0.3 + 1.2 * abs(v_now[i])
            stop[i] |= ahead[i, j]
    # only a driving higher-priority robot near i can make i give way
    speed = np.zeros(n)
    for j in range(n):
        if moving[j] and not stop[j] and v_now[j] > 0.05:
            speed[j] = v_now[j]
    for i in range(n):
        mine = cmul(h[i], complex(np_max(v_intent[i], 0.0) if moving[i] else 0.0, 0.0))
        for j in range(i):
            if not (near[i, j] and speed[j] > 0):
                continue
            rel = z[j] - z[i]
            dv = cmul(h[j], complex(speed[j], 0.0)) - mine
            dd = cabs(dv.real, dv.imag)
            t = np_min(
                np_max(-cmul(rel, dv.conjugate()).real / np_max(dd * dd, 1e-9), 0.0), HORIZON
            )
            miss = rel + cmul(dv, complex(t, 0.0))
            in_its_way = fx[j, i] > 0.0 and fx[j, i] < 2.5 and fy[j, i] < half_width[j, i]
            if cabs(miss.real, miss.imag) < SAFE_DISTANCE and not in_its_way:
                waits_for[i, j] = stop[i] = True
    return True


@kernel
def waits_closure(waits_for, reach) -> None:
    """``reach[i, j]``: i waits for j, directly or through others (the transitive closure of
    ``waits_for``, Warshall's algorithm)."""
    reach[:, :] = waits_for
    n = reach.shape[0]
    for m in range(n):
        for i in range(n):
            if reach[i, m]:
                for j in range(n):
                    reach[i, j] |= reach[m, j]


@kernel
def _deadlocked(waits_for, blocked_for, backing, now: float, reach) -> bool:
    """Whether a robot blocked longer than ``BLOCKED_LONG``, and not backing off, waits for
    itself through others (a cycle); ``reach``: the closure (:func:`waits_closure`)."""
    waits_closure(waits_for, reach)
    for i in range(reach.shape[0]):
        if reach[i, i] and blocked_for[i] > BLOCKED_LONG and backing[i] <= now:
            return True
    return False


@kernel
def _limit(
    z,
    h,
    v_des,
    v_now,
    moving,
    docked,
    vetoes,
    vetoed,
    backing,
    stalled_until,
    blocked_for,
    now,
    tick,
    stop,
    waits_for,
    touching,
    v_out,
) -> int:
    """:meth:`Traffic.limit` up to the deadlock search: 0 if nobody is near anybody, else 1,
    or 2 if a robot has been blocked longer than ``BLOCKED_LONG``. Updates ``blocked_for``,
    ``backing`` and ``stalled_until`` in place; ``v_out``: ``v_des`` with the stopped at 0."""
    n = z.size
    if not yield_check(z, h, v_des, v_now, moving, docked, stop, waits_for, touching):
        blocked_for[:] = 0.0
        return 0
    status = 1
    for i in range(n):
        blocked = stop[i]  # (yielding stops only robots that drive)
        if vetoed:  # braked by the safety envelope last tick: blocked as well
            braked = False
            for j in range(n):
                if vetoes[i, j]:
                    waits_for[i, j] = braked = True
            if braked and backing[i] > now:  # a back-off that cannot be driven
                stalled_until[i] = now + STALL_MEMORY
                backing[i] = now
            blocked = (blocked or braked) and moving[i]
        blocked_for[i] = blocked_for[i] + tick if blocked else 0.0
        if blocked_for[i] > BLOCKED_LONG:
            status = 2
        v_out[i] = 0.0 if stop[i] else v_des[i]
    return status


class Traffic:
    """Yielding and block resolution for the N robots of one round.

    Per robot it keeps how long it has been stopped by others (``blocked_for``, s) and until
    when it reverses (``backing``) or ignores yielding (``right_of_way``), in sim seconds.
    """

    def __init__(self, n: int, grid: OccupancyGrid, tick: float):
        self.n, self.grid, self.tick = n, grid, tick
        self.blocked_for = np.zeros(n)
        self.backing = np.zeros(n)
        self.right_of_way = np.zeros(n)
        self.hold_until = np.zeros(n)  # a robot that backed out of a jam waits until then
        self.vetoes = np.zeros((n, n), dtype=bool)  # [i, j]: i's safety envelope met j's
        self.vetoed = False  # whether ``vetoes`` has any entry
        self.stalled_until = np.zeros(n)  # sim time until which a robot is not asked to back
        self.until = 0.0  # no robot backs off or has the right of way after this sim time
        self.by_index = np.arange(n)
        # detour(k) -> bool: replan robot k around the others (set by the controller); tried
        # on a cycle before anybody backs off
        self.detour = None
        # the yield check's outputs, overwritten every tick
        self.stop, self.touching = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        self.waits_for, self.v_out = np.zeros((n, n), dtype=bool), np.zeros(n)

    def priority(self, now: float) -> np.ndarray:
        """Robot indices, highest priority first: those backing off or with the right of way,
        then by index."""
        if now >= self.until:
            return self.by_index
        special = (self.backing > now) | (self.right_of_way > now)
        return np.argsort(~special, kind="stable")

    def limit(self, z, h, v_des, v_now, moving, docked, now: float):
        """``(v_des, held)``: the desired speeds after yielding (0 to stop, negative to back
        off) and which robots yielding stopped or reversed (None: nobody is near anyone).
        ``held`` is overwritten by the next tick."""
        if self.n == 1:
            return v_des, None
        stop, waits_for, v_out = self.stop, self.waits_for, self.v_out
        status = _limit(
            z,
            h,
            v_des,
            v_now,
            moving,
            docked,
            self.vetoes,
            self.vetoed,
            self.backing,
            self.stalled_until,
            self.blocked_for,
            now,
            self.tick,
            stop,
            waits_for,
            self.touching,
            v_out,
        )
        if status == 0:
            return v_des, None
        if status == 2:
            self._break_deadlocks(waits_for, z, h, moving, now)
        if now >= self.until:  # nobody backs off or has the right of way
            return v_out, stop
        passing = self.right_of_way > now
        stop = np.where(passing, self.touching, stop)
        back = self.backing > now
        if _any(back):
            back &= self.room_behind(z, h)
            self.backing = np.where(back, self.backing, np.minimum(self.backing, now))
        hold = (self.hold_until > now) & ~back
        stop = stop | hold
        v_des = np.where(back, -BACKOFF_SPEED, np.where(stop, 0.0, v_des))
        return v_des, stop | back

    def _break_deadlocks(self, waits_for: np.ndarray, z, h, moving, now: float) -> None:
        """In every cycle of robots waiting for each other, the highest index that a detour
        takes around the others drives it (then the robots behind the cycle, highest first);
        without one, the highest index that is driving and has room behind it makes room
        (:meth:`_make_room`: it reverses for ``BACKOFF_TIME`` and waits while the others pass;
        or, if none has room, the highest of the robots waiting behind the cycle does); if
        none can, the lowest index gets the right of way for ``BACKOFF_TIME`` (it stops only
        when about to touch). A robot whose last back-off the safety envelope stopped is
        passed over for ``STALL_MEMORY``, so another one tries."""
        reach = np.empty_like(waits_for)
        if not _deadlocked(waits_for, self.blocked_for, self.backing, now, reach):
            return
        cyc = reach & reach.T  # i and j wait for each other: a deadlock
        stuck = np.diag(cyc) & (self.blocked_for > BLOCKED_LONG) & (self.backing <= now)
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
            order = sorted(members, reverse=True) + sorted(upstream, reverse=True)
            if self.detour is not None:
                took = next((j for j in order if moving[j] and self.detour(j)), None)
                if took is not None:
                    self.blocked_for[members] = 0.0
                    continue
            for j in order:
                if can_back[j]:
                    self._make_room(j, [m for m in members if m != j], now)
                    break
            else:  # nobody can reverse: the first of them drives on, stopping only at contact
                j = members[0]
                if self.blocked_for[j] > STUCK_LONG:
                    self.right_of_way[j] = now + BACKOFF_TIME
                    self.blocked_for[j] = 0.0
                    self.until = max(self.until, now + BACKOFF_TIME)

    def back_off(self, k: int, z: np.ndarray, h: np.ndarray, now: float) -> bool:
        """Make robot k back out of the way of the robots it waits for
        (:meth:`_make_room`) if it waits for any, has room behind it and its last back-off was
        not stopped; whether it does."""
        if max(self.backing[k], self.stalled_until[k], self.right_of_way[k]) > now:
            return False  # (already backing, stalled, or the one the others make room for)
        others = np.flatnonzero(self.waits_for[k]).tolist()
        if not others:
            return False  # (alone: backing would only undo its progress, again and again)
        if not self.room_behind(z, h)[k]:
            return False
        self._make_room(k, others, now)
        return True

    def _make_room(self, k: int, others: list[int], now: float) -> None:
        """Robot k reverses for ``BACKOFF_TIME`` and then waits for ``PASS_TIME`` while
        ``others`` have the right of way (they go first, stopping only at a touch, and the
        safety envelope decides them first), so they pass instead of everybody driving back
        into the same jam."""
        passed = now + BACKOFF_TIME + PASS_TIME
        self.backing[k] = now + BACKOFF_TIME
        self.hold_until[k] = passed
        self.blocked_for[k] = 0.0
        if others:
            self.right_of_way[others] = np.maximum(self.right_of_way[others], passed)
        self.until = max(self.until, passed)

    def room_behind(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Robots that can reverse: no obstacle and no other robot just behind them."""
        behind = z - 0.75 * h
        room = self.grid.clearance_at(np.column_stack([behind.real, behind.imag]))
        room = room > AMR_HALF[1] + 0.05
        rel = (z[None, :] - z[:, None]) * np.conj(h)[:, None]
        near_rear = (rel.real < -0.2) & (rel.real > -1.5) & (np.abs(rel.imag) < CORRIDOR_HALF_WIDTH)
        return room & ~near_rear.any(axis=1)

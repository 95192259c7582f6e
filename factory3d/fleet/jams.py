"""Jams: the clocks that notice them and what the fleet does about them, for one round.

Every ``JAM_EVERY`` control ticks :meth:`JamResolver.check` updates the jam clocks
(:func:`jam_clocks`) and then, in this order, hands dock grants over, lets robots that have
stood still for ``STILL_LONG`` escape (:mod:`factory3d.fleet.escape`), and for a robot that
has made no progress for ``JAM_TIME`` tries a new route (pushed off its path), a detour
around the robots near it (:mod:`factory3d.fleet.detours`) or a back-off
(:meth:`~factory3d.fleet.traffic.Traffic.back_off`). The round's paths, positions and
phases stay in :class:`~factory3d.fleet.controller.FleetRound`; the resolver holds only the
clocks and the escapes under way.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.fleet.detours import detour, way_out
from factory3d.fleet.escape import HORIZON as ESCAPE_HORIZON
from factory3d.fleet.escape import NEARBY as ESCAPE_NEARBY
from factory3d.fleet.escape import escape_command
from factory3d.fleet.traffic import PASS_TIME
from factory3d.floorplan.stations import KEEPOUT, LANE_HALF
from factory3d.numerics import cabs, kernel

__all__ = ["JamResolver", "jam_clocks"]

JAM_EVERY = 4  # control ticks between checks for jammed robots
JAM_TIME = 6.0  # s a driving robot outside a dock queue may make no progress before it detours
PROGRESS = 0.3  # m of its path a robot must cover to count as progressing
NEAR_JAM = 6.0  # m: robots this close to one that detours wait for its detour
DETOUR_PATIENCE = 4.0  # s a detour has to show PROGRESS ...
DETOUR_PAUSE = 10.0  # s ... or the robot gets none for this long (back-offs go first)
STILL_LONG = 20.0  # s a driving robot may stand still before it escapes (queued: see below)
JAMMED, STILL = 1, 2  # flags of jam_clocks
OFF_PATH = 1.0  # m from its progress point: a jammed robot this far off its path is re-routed
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


@kernel
def jam_clocks(
    z, moving, queued, length, path_s, path_xy, prog, mark_left, mark_time, detour_due,
    detour_from, no_detour_until, still_at, still_since, now,
) -> int:  # fmt: skip
    """The jam check's clocks, updated in place: per robot what it has left to drive (the path
    beyond its progress point, plus the way back to it: a robot that reversed is behind it) and
    since when it has not shortened that by ``PROGRESS`` (``mark_left``, ``mark_time``; reset
    outside the drive phase and in a dock queue), where and since when it stands still
    (``still_at``, ``still_since``), and a detour that is due but has not moved the robot
    ``PROGRESS`` from where it began (no detour for ``DETOUR_PAUSE``). Returns flags:
    ``JAMMED`` if a robot has made no progress for ``JAM_TIME``, ``STILL`` if one has stood
    still for ``STILL_LONG``."""
    flags = 0
    for k in range(z.size):
        if now >= detour_due[k]:
            d = z[k] - detour_from[k]
            if cabs(d.real, d.imag) < PROGRESS:
                no_detour_until[k] = now + DETOUR_PAUSE
            detour_due[k] = math.inf
        p = prog[k]
        d = z[k] - path_xy[p]
        left = length[k] - path_s[p] + cabs(d.real, d.imag)
        if left < mark_left[k] - PROGRESS or not moving[k] or queued[k]:
            mark_left[k], mark_time[k] = left, now
        elif now - mark_time[k] > JAM_TIME:
            flags |= JAMMED
        d = z[k] - still_at[k]
        if cabs(d.real, d.imag) > PROGRESS or not moving[k]:
            still_at[k], still_since[k] = z[k], now
        elif now - still_since[k] > STILL_LONG:
            flags |= STILL
    return flags


class JamResolver:
    """The jam clocks of one round's robots and the mechanisms that resolve jams; ``rnd``
    is the :class:`~factory3d.fleet.controller.FleetRound` whose robots it watches."""

    def __init__(self, rnd):
        n = rnd.n
        self.rnd = rnd
        self.mark_left = np.zeros(n)  # what a robot had left to drive when it last progressed
        self.mark_time = np.zeros(n)  # ... and when (sim s)
        self.detour_due = np.full(n, math.inf)  # when a robot's detour must have progressed
        self.detour_from = np.zeros(n, complex)  # where the robot stood when it began
        self.no_detour_until = np.zeros(n)  # sim s before which a robot gets no detour
        self.still_at = np.zeros(n, complex)  # where a robot stood when it last moved PROGRESS
        self.still_since = np.zeros(n)  # ... and when (sim s)
        self.escaping_until = np.zeros(n)  # sim s until which a robot drives its escape
        self.escape_v, self.escape_w = np.zeros(n), np.zeros(n)  # ... and its command

    def new_path(self, k: int, length: float, now: float) -> None:
        """Robot k got a new path of ``length``: its progress clock starts again."""
        self.mark_left[k], self.mark_time[k] = length, now

    def detour(self, k: int) -> bool:
        """Replan robot k's leg around the robots near it (:func:`detour`); whether it did."""
        rnd = self.rnd
        now = rnd.runner.sim_time
        if not rnd.moving[k] or now < self.no_detour_until[k]:
            return False
        pts = detour(
            rnd.planner, rnd.z[k], rnd.path_xy[rnd.prog[k] : rnd.last[k] + 1],
            np.delete(rnd.z, k),
        )  # fmt: skip
        if pts is None:
            return False
        rnd.load_off_lane(k, pts)
        if self.detour_due[k] == math.inf:  # (a replanned detour keeps the first one's due)
            self.detour_due[k], self.detour_from[k] = now + DETOUR_PATIENCE, rnd.z[k]
        return True

    def reroute(self, k: int) -> bool:
        """Replan robot k's leg from where it stands if it is more than ``OFF_PATH`` from its
        progress point (back-offs and escapes pushed it off its path: following the old path
        would cut across whatever lies between, a parked robot or a bay); whether it did. From
        a bay's lane, off the routes' network, the new route is :func:`way_out`, around the
        robots near it."""
        rnd = self.rnd
        if abs(rnd.z[k] - rnd.path_xy[rnd.prog[k]]) <= OFF_PATH:
            return False
        here, station = np.array([rnd.z[k].real, rnd.z[k].imag]), rnd.station(k)
        if not rnd.planner.drivable[rnd.planner.grid.cell(here)]:
            # in a station's lane, off the routes' network: it makes way out of it, around the
            # robots near it, only for a robot that drives to that station (else it stands
            # beside a parked robot, say, where turning out may be vetoed for good)
            if not self.in_lane_wanted(k):
                return False
            pts = way_out(rnd.planner, rnd.z[k], station, np.delete(rnd.z, k))
            if pts is None:
                return False
        else:
            try:
                pts = rnd.runner.scenario.leg(here, station)
            except ScenarioError:
                return False  # (nowhere drivable from here: the reactive rules go on)
        rnd.load_off_lane(k, pts)
        return True

    def in_lane_wanted(self, k: int) -> bool:
        """Whether robot k stands in the keep-out of a station (within ``KEEPOUT`` of its
        lane) that another driving robot heads for: a bay whose robot waits to enter it, say."""
        rnd = self.rnd
        return any(
            abs(rnd.z[k] - complex(*rnd.station(int(j)).pos)) < KEEPOUT + LANE_HALF
            for j in np.flatnonzero(rnd.moving)
            if j != k
        )

    def check(self) -> None:
        """The jam check, every ``JAM_EVERY`` ticks: the clocks (:func:`jam_clocks`), dock
        hand-overs, escapes (:meth:`escape`), and for the robots that drive (outside a dock
        queue) but made no ``PROGRESS`` along their path for ``JAM_TIME``, highest index
        first, a new route, a detour or a back-off; the robots near one wait for it. A robot
        that has not moved ``PROGRESS`` from where its detour began within
        ``DETOUR_PATIENCE`` (it cannot turn into it, say, with another robot at its side) gets
        no detour for ``DETOUR_PAUSE``, so back-offs get their turn."""
        rnd = self.rnd
        now = rnd.runner.sim_time
        queued = rnd.docks.queued()
        flags = jam_clocks(
            rnd.z, rnd.moving, queued, rnd.length, rnd.path_s, rnd.path_xy, rnd.prog,
            self.mark_left, self.mark_time, self.detour_due, self.detour_from,
            self.no_detour_until, self.still_at, self.still_since, now,
        )  # fmt: skip
        if rnd.docks.occupied and self.hand_over(now):
            queued = rnd.docks.queued()
        if flags & STILL:
            self.escape(now, queued)
        if not flags & JAMMED:
            return
        for k in np.flatnonzero(now - self.mark_time > JAM_TIME)[::-1]:
            if now - self.mark_time[k] <= JAM_TIME:
                continue  # another robot's detour restarted its clock
            # a new route if back-offs and escapes pushed it off its path, else a detour, else
            # (no way round) reversing out of the way; the robots near it wait for it
            if (
                self.reroute(int(k))
                or self.detour(int(k))
                or rnd.traffic.back_off(int(k), rnd.z, rnd.h, now)
            ):
                self.mark_time[np.abs(rnd.z - rnd.z[k]) < NEAR_JAM] = now

    def escape(self, now: float, queued: np.ndarray) -> None:
        """Robots that drive but have stood within ``PROGRESS`` of one spot for ``STILL_LONG``
        escape (:func:`escape_command`), one per jam: first a robot queued for a dock that such
        a robot (outside a queue) waits for (a queue standing in the aisle), then the others,
        highest index first. The robots near it hold while it drives the manoeuvre; then a
        queued robot waits ``PASS_TIME`` while the robots that waited for it have the right of
        way, and any other robot detours."""
        long = now - self.still_since > STILL_LONG
        if not _any(long) or _any(self.escaping_until > now):
            return
        stuck = long & ~queued
        if not _any(stuck):
            return
        rnd = self.rnd
        traffic = rnd.traffic
        waits = traffic.waits_for | rnd.safety.vetoed_by
        blockers = long & queued & waits[stuck].any(axis=0)
        order = [*np.flatnonzero(blockers)[::-1], *np.flatnonzero(stuck)[::-1]]
        yaw = rnd.runner.poses()[:, 2]
        for k in order:
            self.still_since[k] = now  # (tried: the next try is STILL_LONG later)
            cmd = escape_command(rnd.planner.grid, int(k), rnd.z, yaw)
            if cmd is None:
                continue
            end = now + ESCAPE_HORIZON
            self.escaping_until[k], (self.escape_v[k], self.escape_w[k]) = end, cmd
            near = np.abs(rnd.z - rnd.z[k]) < ESCAPE_NEARBY
            near[k] = False
            traffic.hold_until[near] = np.maximum(traffic.hold_until[near], end)
            traffic.right_of_way[k] = max(traffic.right_of_way[k], end)  # decided first
            traffic.until = max(traffic.until, end)
            self.still_since[near] = now
            if queued[k]:  # it waits while the robots it blocked pass
                passed = end + PASS_TIME
                waiters = stuck & waits[:, k]
                traffic.hold_until[k] = passed
                traffic.right_of_way[waiters] = np.maximum(traffic.right_of_way[waiters], passed)
                traffic.until = max(traffic.until, passed)
            else:  # a detour as soon as the escape ends
                self.no_detour_until[k] = 0.0
                self.mark_time[k] = end - JAM_TIME
            return

    def hand_over(self, now: float) -> bool:
        """A robot granted a dock that has stood still for ``JAM_TIME`` waiting for a robot
        queued for the same dock hands its grant over to that robot (the one in its way);
        whether any did."""
        rnd = self.rnd
        handed = False
        docks, traffic = rnd.docks, rnd.traffic
        for st in list(docks.occupied):
            k = int(docks.occupant[st])
            if not rnd.moving[k] or now - self.still_since[k] <= JAM_TIME:
                continue
            if rnd.here[k].name == docks.stations[st].name:
                continue  # it is leaving the dock, not driving to it
            blockers = np.flatnonzero(traffic.waits_for[k] | rnd.safety.vetoed_by[k])
            for j in blockers:
                if docks.hand_over(k, int(j)):
                    self.still_since[[k, j]] = now
                    handed = True
                    break
        return handed

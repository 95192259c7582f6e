"""The fleet controller: every AMR's errand driven at once, one round, measured.

Interface (:mod:`factory3d.fleet.errand`): an :class:`Errand` per AMR (its :class:`Stop` s in
order) goes in, a :class:`RoundResult` (travel times, distances, waits, contacts, time-outs,
docking orders) comes out. :class:`FleetRound` holds one round's state, vectorised over the robots:

* **Path following** -- each leg is a planner path with a precomputed speed profile
  (:mod:`factory3d.fleet.kinematics`); a vectorised pure-pursuit controller turns it into
  (v, omega) for all robots at once, within speed and acceleration limits, and the drive model
  (:mod:`factory3d.fleet.drives`) turns those into actuator controls.
* **Docks** -- shared stations serve one AMR at a time (:mod:`factory3d.fleet.docks`); a
  robot that would find the plan's ``queue_cap`` robots bound for its first stop on arrival
  waits in its bay.
* **Yielding** -- robots give way to each other and back out of blocks
  (:mod:`factory3d.fleet.traffic`).
* **Re-routes** -- a jammed robot that back-offs or escapes pushed more than ``OFF_PATH`` off
  its path gets a new route from where it stands (out of a bay's lane: around the robots).
* **Detours** -- a robot in a cycle of robots waiting for each other, or one that has made no
  progress for ``JAM_TIME`` outside a dock queue, is replanned around the robots near it
  (:mod:`factory3d.fleet.detours`).
* **Escapes** -- a robot that has stood still for ``STILL_LONG`` (a jam neither a detour nor a
  back-off resolved; in a dock queue only if such a robot waits for it) drives the short
  manoeuvre that opens the gap to the robots near it most (:mod:`factory3d.fleet.escape`)
  while they hold, then detours (a queued one lets the robots it blocked pass).
* **Dock hand-overs** -- a robot granted a dock that stands behind a robot queued later for it
  hands the grant over (:meth:`~factory3d.fleet.docks.DockQueues.hand_over`).
* **Time-out** -- a round that runs past ``round_timeout`` ends with ``timed_out`` set and a
  ``timeout_cause`` naming the robots still out and what they were waiting for.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.fleet.detours import detour, off_lane_speeds, way_out
from factory3d.fleet.docks import QUEUE_RADIUS, DockQueues
from factory3d.fleet.errand import Errand, RoundResult
from factory3d.fleet.escape import HORIZON as ESCAPE_HORIZON
from factory3d.fleet.escape import NEARBY as ESCAPE_NEARBY
from factory3d.fleet.escape import escape_command
from factory3d.fleet.kinematics import ACCEL, CRUISE, TURN_RATE, pure_pursuit, stopping_speed
from factory3d.fleet.safety import SafetyEnvelope
from factory3d.fleet.traffic import PASS_TIME, Traffic
from factory3d.floorplan.stations import KEEPOUT, LANE_HALF, Station
from factory3d.numerics import cabs, cmul, kernel, np_max, np_min

__all__ = ["FleetRound"]

STOP_TOL = 0.08  # m, arrival tolerance at a station (of the remaining path)
ARRIVE_NEAR = 0.12  # m from a station within which a robot that has slowed down has arrived
ARRIVE_CHECK = 0.25  # m of path left from which arrival is checked
ARRIVE_REACH = 0.5  # m from its path's end beyond which a robot has not arrived
NEAR_END, QUEUEING = 1, 2  # flags of a control tick (see _track)
CREEP = 0.12  # m/s, the slowest speed when closing the last centimetres to a stop
HEALTH_EVERY = 5  # control ticks between full health checks
LOOK_WINDOW = 12  # path points ahead of the last progress point searched for the nearest
ALIGN_GAIN = 2.0  # 1/s: yaw rate per radian of misalignment while dwelling at a station
ALIGN_TOL = 0.02  # rad of misalignment left alone
DRIVE, DWELL, DONE = 0, 1, 2  # phases of a robot
JAM_EVERY = 4  # control ticks between checks for jammed robots
JAM_TIME = 6.0  # s a driving robot outside a dock queue may make no progress before it detours
PROGRESS = 0.3  # m of its path a robot must cover to count as progressing
NEAR_JAM = 6.0  # m: robots this close to one that detours wait for its detour
DETOUR_PATIENCE = 4.0  # s a detour has to show PROGRESS ...
DETOUR_PAUSE = 10.0  # s ... or the robot gets none for this long (back-offs go first)
STILL_LONG = 20.0  # s a driving robot may stand still before it escapes (queued: see below)
JAMMED, STILL = 1, 2  # flags of _jam_clocks
START_RECHECK = 1.0  # s between a waiting robot's tries to start
SERVICE_TIME = 10.0  # s a shared station takes per robot (approach, dwell, leaving), roughly
OFF_PATH = 1.0  # m from its progress point: a jammed robot this far off its path is re-routed
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


@kernel
def _track(
    z, yaw, moving, seeking, prog, last, path_xy, path_s, path_v, length, v_cmd, per_m, out, look, h
):  # noqa: E501
    """Progress along the paths: each robot's progress point ``prog`` (flat indices, updated)
    moves to the nearest path point in a window of ``LOOK_WINDOW`` ahead (the first nearest,
    as ``argmin``). Writes per robot its heading ``h = e^{i yaw}``, the look-ahead point
    (``per_m`` points per metre, further ahead the faster it drives) and the rows of ``out``:
    the remaining path length, the speed limit at the progress point and the speed that
    stops at the path's end (:func:`~factory3d.fleet.kinematics.stopping_speed`), and row 3 set to
    the remaining length (the distance to stop in). Returns flags: ``NEAR_END`` if a moving
    robot is within ``ARRIVE_CHECK`` of its path's end, ``QUEUEING`` if a moving robot
    ``seeking`` a shared station's dock is within ``QUEUE_RADIUS`` of it."""
    flags = 0
    for k in range(z.size):
        h[k] = complex(math.cos(yaw[k]), math.sin(yaw[k]))
        p, end = prog[k], last[k]
        best, step = np.inf, 0
        for w in range(LOOK_WINDOW):
            d = path_xy[min(p + w, end)] - z[k]
            dist = cabs(d.real, d.imag)
            if dist < best:
                best, step = dist, w
        p = prog[k] = min(p + step, end)
        out[0, k] = length[k] - path_s[p]
        out[1, k] = path_v[p]
        ahead = (0.5 + 0.5 * abs(v_cmd[k])) * per_m + 1
        look[k] = path_xy[min(p + int(ahead), end)]
        out[3, k] = out[0, k]
        if moving[k] and out[0, k] < ARRIVE_CHECK:
            flags |= NEAR_END
        if moving[k] and seeking[k] and out[0, k] <= QUEUE_RADIUS:
            flags |= QUEUEING
    stopping_speed(out[1], out[0], STOP_TOL, CREEP, out[2])
    return flags


@kernel
def _jam_clocks(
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


@kernel
def _advance(pose, z, dist) -> None:
    """The robots' positions ``z = x + iy`` after a tick (as NumPy's ``x + 1j * y``), and the
    distance each drove on it added to ``dist``."""
    for k in range(z.size):
        y = cmul(1j, complex(pose[k, 1], 0.0))
        was, z[k] = z[k], complex(pose[k, 0] + y.real, y.imag)
        d = z[k] - was
        dist[k] += cabs(d.real, d.imag)


@kernel
def _add_waits(wait, tick: float, moving, hold, stop_dist, held, vetoed_by, vetoed: bool) -> None:
    """Add ``tick`` to the wait of every moving robot that queues within 0.3 m of its hold
    point, was stopped by yielding (``held``) or braked by the safety envelope."""
    for k in range(wait.size):
        if not moving[k]:
            continue
        waits = (hold[k] >= 0 and stop_dist[k] < 0.3) or held[k]
        if vetoed and not waits:
            for j in range(wait.size):
                waits |= vetoed_by[k, j]
        if waits:
            wait[k] += tick


@kernel
def _steer(look, z, h, v_des, v_now, moving, dv_max, dock_yaw, yaw, v, omega) -> None:
    """The commands ``(v, omega)``: pure pursuit of the look-ahead points for the moving
    robots (:func:`~factory3d.fleet.kinematics.pure_pursuit`), the docking alignment
    (:func:`_align`) for the others."""
    pure_pursuit(look, z, h, v_des, v_now, moving, dv_max, v, omega)
    _align(moving, dock_yaw, yaw, omega)


@kernel
def _align(moving, dock_yaw, yaw, omega) -> None:
    """Robots dwelling at a station (or done, in their bay: not ``moving``) turn in place to
    its heading (either way round: the footprint is symmetric), as a docking station aligns
    them, so they do not stick out into the lane; ``omega`` of the others is kept."""
    for k in range(yaw.size):
        if not moving[k]:
            err = (dock_yaw[k] - yaw[k] + np.pi / 2) % np.pi - np.pi / 2
            if abs(err) > ALIGN_TOL:
                omega[k] = np_min(np_max(ALIGN_GAIN * err, -TURN_RATE), TURN_RATE)


class FleetRound:
    """One round of N robots: legs, progress, phases, docks and traffic (vectorised).

    Each robot's current leg is a row of ``path_xy`` (points as x + iy), ``path_s`` (arc
    length) and ``path_v`` (speed limit), padded with its last point up to ``capacity``; the
    rows are stored flat (row k from ``base[k] = k * capacity``), and progress (``prog``) and
    each path's last point (``last``) are flat indices into them.
    """

    def __init__(self, runner, errands: list[Errand]):
        """``runner``: the :class:`~factory3d.rounds.physics.PhysicsRunner` that steps MuJoCo
        for this round (its model, clock, legs and actuators)."""
        self.runner, self.errands = runner, errands
        n = self.n = runner.n
        self.rows = np.arange(n)
        self.spacing = runner.scenario.planner.spacing
        self.start_time = runner.sim_time
        self.travel, self.dist, self.wait = np.zeros(n), np.zeros(n), np.zeros(n)
        self.robot_hits, self.obstacle_hits = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
        self.touching: set[tuple[int, int]] = set()  # contact pairs (j = -1: an obstacle)
        self.phase = np.full(n, DRIVE)
        self.dwell_until = np.zeros(n)
        self.dock_yaw = np.array([h.yaw for h in runner.homes])  # of a robot's station
        self.stop_idx = np.zeros(n, dtype=int)
        self.here: list[Station] = list(runner.homes)
        self.order: dict[str, list[int]] = {}  # station -> robots in the order they docked
        self.docks = DockQueues(runner.shared, n)
        self.planner = runner.scenario.planner
        self.traffic = Traffic(n, self.planner.grid, runner.tick)
        self.traffic.detour = self._detour
        self.z = np.zeros(n, complex)  # the robots' positions (the run loop's array)
        self.mark_left = np.zeros(n)  # what a robot had left to drive when it last progressed
        self.mark_time = np.zeros(n)  # ... and when (sim s)
        self.detour_due = np.full(n, math.inf)  # when a robot's detour must have progressed
        self.detour_from = np.zeros(n, complex)  # where the robot stood when it began
        self.no_detour_until = np.zeros(n)  # sim s before which a robot gets no detour
        self.still_at = np.zeros(n, complex)  # where a robot stood when it last moved PROGRESS
        self.still_since = np.zeros(n)  # ... and when (sim s)
        self.escaping_until = np.zeros(n)  # sim s until which a robot drives its escape
        self.escape_v, self.escape_w = np.zeros(n), np.zeros(n)  # ... and its command
        self.safety = SafetyEnvelope(n, runner.tick, ACCEL * runner.tick)
        self.traffic.vetoes = self.safety.vetoed_by  # (updated in place every tick)
        self.dv_max, self.per_m = ACCEL * runner.tick, 1 / self.spacing
        # one tick's working arrays: remaining length, speed limit, speed, distance to stop in;
        # look-ahead points; headings
        self.out, self.look, self.h = np.empty((4, n)), np.empty(n, complex), np.empty(n, complex)
        self.no_hold, self.nobody = np.full(n, -1.0), np.zeros(n, dtype=bool)
        self.v_cmd = np.zeros(n)
        self.capacity = 64
        self.base = self.rows * self.capacity
        self.prog = self.base.copy()  # flat index of each robot's progress point on its path
        self.last = self.base.copy()  # flat index of each path's last point
        self.path_xy = np.zeros(n * self.capacity, dtype=complex)
        self.path_s = np.zeros(n * self.capacity)
        self.path_v = np.zeros(n * self.capacity)
        self.length = np.zeros(n)  # length of each robot's current path
        self.in_bay = np.zeros(n, dtype=bool)  # waiting in its bay to start (see _depart)
        self.queue_cap = int(runner.scenario.constants["queue_cap"])
        for k in range(n):
            if errands[k].stops:
                self._depart(k, self.start_time)
            else:
                self.phase[k] = DONE
        self._phases_changed()

    def _depart(self, k: int, now: float) -> None:
        """Robot k leaves its bay for its first stop, unless it would find the floor plan's
        ``queue_cap`` robots bound for that station (a shared one) when it arrives
        (:meth:`_queue_on_arrival`): then it waits in its bay, off the aisles, and tries again
        ``START_RECHECK`` later. A queue longer than the approach holds would stand in the
        aisle and block the robots that pass it (the XL plan's QC bay, at 24 AMRs)."""
        if self.queue_cap and self._queue_on_arrival(k) >= self.queue_cap:
            self.in_bay[k] = True
            self.phase[k] = DWELL
            self.dwell_until[k] = now + START_RECHECK
            return
        self.in_bay[k] = False
        self.phase[k] = DRIVE
        self._start_leg(k)

    def _queue_on_arrival(self, k: int) -> int:
        """The robots that robot k would find bound for its next stop if it left now: those
        bound for it now, less one per ``SERVICE_TIME`` of its drive there at cruise speed
        (the ones served meanwhile). A robot far from a busy station so leaves early enough
        that the station does not stand idle while it drives."""
        length = self.runner.leg(self.here[k], self._station(k))[1][-1]
        return self.docks.bound_for(self._station(k)) - int(length / CRUISE / SERVICE_TIME)

    def _phases_changed(self) -> None:
        """Masks of the phases (``done`` and ``left``, not dwelling, as lists), recomputed
        whenever a robot changes phase."""
        self.moving = self.phase == DRIVE
        self.parked = ~self.moving  # dwelling, or done in its bay
        self.done = (self.phase == DONE).tolist()
        self.left = (self.phase != DWELL).tolist()
        dwelling = self.phase == DWELL
        self.n_dwell = int(np.count_nonzero(dwelling))
        # the earliest end of a dwell (a robot departs once sim time reaches it)
        self.next_departure = float(self.dwell_until[dwelling].min()) if self.n_dwell else math.inf
        self.active = bool(self.n_dwell) or bool(_any(self.moving))

    def _station(self, k: int) -> Station:
        return self.errands[k].stops[self.stop_idx[k]].station

    def _start_leg(self, k: int) -> None:
        """Load robot k's path from where it is to its next stop into row k."""
        target = self._station(k)
        self._load(k, *self.runner.leg(self.here[k], target))
        self.docks.head_for(k, target)

    def _load(self, k: int, zpath: np.ndarray, s: np.ndarray, profile: np.ndarray) -> None:
        """Make ``zpath`` (points x + iy, arc length ``s``, speed limits ``profile``) robot k's
        path, from its first point."""
        if len(zpath) > self.capacity:
            self._grow(len(zpath) - self.capacity + 64)
        m, cap = len(zpath), self.capacity
        row = slice(k * cap, (k + 1) * cap)
        xy, ps, pv = self.path_xy[row], self.path_s[row], self.path_v[row]
        xy[:m], xy[m:] = zpath, zpath[-1]
        ps[:m], ps[m:] = s, s[-1]
        pv[:m], pv[m:] = profile, 0.0
        self.last[k] = k * cap + m - 1
        self.length[k] = s[-1]
        self.prog[k] = k * cap
        self.mark_left[k], self.mark_time[k] = s[-1], self.runner.sim_time

    def _load_off_lane(self, k: int, pts: np.ndarray) -> None:
        """Make the points ``pts`` (k, 2) of a path off the planned lanes (a detour, a new
        route) robot k's path, with their speed limits (:func:`off_lane_speeds`)."""
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self._load(k, pts[:, 0] + 1j * pts[:, 1], s, off_lane_speeds(self.planner, pts))

    def _detour(self, k: int) -> bool:
        """Replan robot k's leg around the robots near it (:func:`detour`); whether it did."""
        now = self.runner.sim_time
        if not self.moving[k] or now < self.no_detour_until[k]:
            return False
        pts = detour(
            self.planner, self.z[k], self.path_xy[self.prog[k] : self.last[k] + 1],
            np.delete(self.z, k),
        )  # fmt: skip
        if pts is None:
            return False
        self._load_off_lane(k, pts)
        if self.detour_due[k] == math.inf:  # (a replanned detour keeps the first one's due)
            self.detour_due[k], self.detour_from[k] = now + DETOUR_PATIENCE, self.z[k]
        return True

    def _reroute(self, k: int) -> bool:
        """Replan robot k's leg from where it stands if it is more than ``OFF_PATH`` from its
        progress point (back-offs and escapes pushed it off its path: following the old path
        would cut across whatever lies between, a parked robot or a bay); whether it did. From
        a bay's lane, off the routes' network, the new route is :func:`way_out`, around the
        robots near it."""
        if abs(self.z[k] - self.path_xy[self.prog[k]]) <= OFF_PATH:
            return False
        here, station = np.array([self.z[k].real, self.z[k].imag]), self._station(k)
        if not self.planner.drivable[self.planner.grid.cell(here)]:
            # in a station's lane, off the routes' network: it makes way out of it, around the
            # robots near it, only for a robot that drives to that station (else it stands
            # beside a parked robot, say, where turning out may be vetoed for good)
            if not self._in_lane_wanted(k):
                return False
            pts = way_out(self.planner, self.z[k], station, np.delete(self.z, k))
            if pts is None:
                return False
        else:
            try:
                pts = self.runner.scenario.leg(here, station)
            except ScenarioError:
                return False  # (nowhere drivable from here: the reactive rules go on)
        self._load_off_lane(k, pts)
        return True

    def _in_lane_wanted(self, k: int) -> bool:
        """Whether robot k stands in the keep-out of a station (within ``KEEPOUT`` of its
        lane) that another driving robot heads for: a bay whose robot waits to enter it, say."""
        return any(
            abs(self.z[k] - complex(*self._station(int(j)).pos)) < KEEPOUT + LANE_HALF
            for j in np.flatnonzero(self.moving)
            if j != k
        )

    def _check_jams(self) -> None:
        """The jam check, every ``JAM_EVERY`` ticks: the clocks (:func:`_jam_clocks`), dock
        hand-overs, escapes (:meth:`_escape`), and for the robots that drive (outside a dock
        queue) but made no ``PROGRESS`` along their path for ``JAM_TIME``, highest index
        first, a new route, a detour or a back-off; the robots near one wait for it. A robot
        that has not moved ``PROGRESS`` from where its detour began within
        ``DETOUR_PATIENCE`` (it cannot turn into it, say, with another robot at its side) gets
        no detour for ``DETOUR_PAUSE``, so back-offs get their turn."""
        now = self.runner.sim_time
        queued = self.docks.queued()
        flags = _jam_clocks(
            self.z, self.moving, queued, self.length, self.path_s, self.path_xy, self.prog,
            self.mark_left, self.mark_time, self.detour_due, self.detour_from,
            self.no_detour_until, self.still_at, self.still_since, now,
        )  # fmt: skip
        if self.docks.occupied and self._hand_over(now):
            queued = self.docks.queued()
        if flags & STILL:
            self._escape(now, queued)
        if not flags & JAMMED:
            return
        for k in np.flatnonzero(now - self.mark_time > JAM_TIME)[::-1]:
            if now - self.mark_time[k] <= JAM_TIME:
                continue  # another robot's detour restarted its clock
            # a new route if back-offs and escapes pushed it off its path, else a detour, else
            # (no way round) reversing out of the way; the robots near it wait for it
            if (
                self._reroute(int(k))
                or self._detour(int(k))
                or self.traffic.back_off(int(k), self.z, self.h, now)
            ):
                self.mark_time[np.abs(self.z - self.z[k]) < NEAR_JAM] = now

    def _escape(self, now: float, queued: np.ndarray) -> None:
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
        waits = self.traffic.waits_for | self.safety.vetoed_by
        blockers = long & queued & waits[stuck].any(axis=0)
        order = [*np.flatnonzero(blockers)[::-1], *np.flatnonzero(stuck)[::-1]]
        yaw = self.runner.poses()[:, 2]
        traffic = self.traffic
        for k in order:
            self.still_since[k] = now  # (tried: the next try is STILL_LONG later)
            cmd = escape_command(self.planner.grid, int(k), self.z, yaw)
            if cmd is None:
                continue
            end = now + ESCAPE_HORIZON
            self.escaping_until[k], (self.escape_v[k], self.escape_w[k]) = end, cmd
            near = np.abs(self.z - self.z[k]) < ESCAPE_NEARBY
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

    def _hand_over(self, now: float) -> bool:
        """A robot granted a dock that has stood still for ``JAM_TIME`` waiting for a robot
        queued for the same dock hands its grant over to that robot (the one in its way);
        whether any did."""
        handed = False
        docks, traffic = self.docks, self.traffic
        for st in list(docks.occupied):
            k = int(docks.occupant[st])
            if not self.moving[k] or now - self.still_since[k] <= JAM_TIME:
                continue
            if self.here[k].name == docks.stations[st].name:
                continue  # it is leaving the dock, not driving to it
            blockers = np.flatnonzero(traffic.waits_for[k] | self.safety.vetoed_by[k])
            for j in blockers:
                if docks.hand_over(k, int(j)):
                    self.still_since[[k, j]] = now
                    handed = True
                    break
        return handed

    def _grow(self, grow: int) -> None:
        """Make every path row ``grow`` points longer (padded with its last point)."""
        n, cap = self.n, self.capacity
        pad = ((0, 0), (0, grow))
        self.path_xy = np.pad(self.path_xy.reshape(n, cap), pad, mode="edge").ravel()
        self.path_s = np.pad(self.path_s.reshape(n, cap), pad, mode="edge").ravel()
        self.path_v = np.pad(self.path_v.reshape(n, cap), pad).ravel()
        self.capacity += grow
        base = self.rows * self.capacity
        self.prog += base - self.base
        self.last += base - self.base
        self.base = base

    def run(self, frame_callback) -> RoundResult:
        """Drive until every robot is done (or the time-out); ``frame_callback(sim_time)``
        every ``frame_interval`` simulated seconds."""
        runner, n = self.runner, self.n
        next_frame = runner.sim_time
        pose = runner.poses()
        z = self.z = pose[:, 0] + 1j * pose[:, 1]  # updated in place every tick
        timed_out = False
        ticks = 0
        while True:
            if (
                frame_callback is not None
                and runner.frame_interval
                and runner.sim_time >= next_frame - 1e-9
            ):
                frame_callback(runner.sim_time)
                next_frame += runner.frame_interval
            if not self.active:
                break
            moving = self.moving
            if runner.sim_time - self.start_time > runner.timeout:
                timed_out = True
                break
            remaining, near_end, v, omega = self._control(pose, z, moving)
            runner.actuate(v, omega, pose[:, 2])
            runner.step()
            ticks += 1
            if ticks % HEALTH_EVERY == 0:
                runner.check_health()
            if ticks % JAM_EVERY == 0 and n > 1:
                self._check_jams()
            if runner.data.ncon:
                self._count_contacts()
            pose = runner.poses()
            _advance(pose, z, self.dist)
            self._arrive(moving, remaining, near_end, pose, z)
        runner.actuate(np.zeros(n), np.zeros(n), pose[:, 2])
        return self._result(timed_out)

    def _control(self, pose: np.ndarray, z: np.ndarray, moving: np.ndarray):
        """One control tick: ``(remaining, near_end, v, omega)``: per robot the remaining path
        length and the commands, and whether a moving robot is near its path's end. Speeds
        follow the path's profile, brake to the leg's end or the queue's hold point, and yield
        to others."""
        runner, n, docks = self.runner, self.n, self.docks
        yaw, now = pose[:, 2], runner.sim_time
        out, look, h = self.out, self.look, self.h
        flags = _track(z, yaw, moving, docks.needs_dock, self.prog, self.last, self.path_xy,
                       self.path_s, self.path_v, self.length, self.v_cmd, self.per_m, out, look,
                       h)  # fmt: skip
        remaining, v_des = out[0], out[2]
        hold = docks.hold(moving, remaining) if flags & QUEUEING else None
        if hold is not None:  # brake to the hold point instead
            out[3] = np.where(hold >= 0, remaining - hold, remaining)
            stopping_speed(out[1], out[3], STOP_TOL, CREEP, v_des)
        v_des, held = self.traffic.limit(z, h, v_des, self.v_cmd, moving, self.parked, now)
        v, omega = np.empty(n), np.empty(n)
        _steer(look, z, h, v_des, self.v_cmd, moving, self.dv_max, self.dock_yaw, yaw, v, omega)
        if n > 1 and now < self.traffic.until:
            escaping = np.flatnonzero(self.escaping_until > now)
            for k in escaping:  # the escape manoeuvre, within the speed steps
                v[k] = min(
                    max(self.escape_v[k], self.v_cmd[k] - self.dv_max), self.v_cmd[k] + self.dv_max
                )
                omega[k] = self.escape_w[k]
        if n > 1:
            v, omega = self.safety.filter(z, yaw, v, omega, self.v_cmd, self.traffic.priority(now))
            self.traffic.vetoed = self.safety.vetoed
        _add_waits(self.wait, runner.tick, moving, hold if hold is not None else self.no_hold,
                   out[3], held if held is not None else self.nobody,
                   self.safety.vetoed_by, self.safety.vetoed)  # fmt: skip
        self.v_cmd = v
        return remaining, bool(flags & NEAR_END), v, omega

    def _arrive(self, moving, remaining, near_end: bool, pose: np.ndarray, z: np.ndarray):
        """Arrivals (start dwelling), departures (next leg or done) and freed docks;
        ``near_end``: whether a moving robot is within ``ARRIVE_CHECK`` of its path's end."""
        now = self.runner.sim_time
        changed = False
        close = moving & self.docks.granted & (remaining < ARRIVE_CHECK) if near_end else None
        if close is not None and _any(close):
            end = self.path_xy.take(self.last)
            near = np.abs(z - end) < ARRIVE_NEAR
            # (the path's end within reach: a robot that reversed out of a jam may lag behind
            # its progress point)
            done = (remaining < STOP_TOL) & (np.abs(z - end) < ARRIVE_REACH)
            at_end = close & (done | (near & (np.abs(self.v_cmd) < 0.15)))
            for k in np.flatnonzero(at_end):
                stop = self.errands[k].stops[self.stop_idx[k]]
                self.phase[k] = DWELL
                self.dwell_until[k] = now + stop.dwell
                self.dock_yaw[k] = stop.station.yaw
                self.order.setdefault(stop.station.name, []).append(int(k))
                self.docks.arrived(k)
                self.v_cmd[k] = 0.0
                changed = True
        if changed:
            self._phases_changed()
        if self.n_dwell and self.next_departure <= now:
            done = (self.phase == DWELL) & (self.dwell_until <= now)
            for k in np.flatnonzero(done):
                if self.in_bay[k]:
                    self._depart(int(k), now)
                    continue
                self.here[k] = self._station(k)
                self.stop_idx[k] += 1
                if self.stop_idx[k] >= len(self.errands[k].stops):
                    self.phase[k] = DONE
                    self.travel[k] = now - self.start_time
                else:
                    self.phase[k] = DRIVE
                    self._start_leg(k)
            self._phases_changed()
        if self.docks.occupied:
            self.docks.release(pose, self.here, self.left, self.done)

    def _count_contacts(self) -> None:
        """Count contact onsets: robot-robot pairs and robot-obstacle touches that are new."""
        runner = self.runner
        owner = runner.fm.geom_owner
        g = runner.data.contact.geom
        o1, o2 = owner[g[:, 0]], owner[g[:, 1]]
        robot_robot = (o1 >= 0) & (o2 >= 0) & (o1 != o2)
        robot_obst = ((o1 >= 0) & (o2 == -1)) | ((o2 >= 0) & (o1 == -1))
        now = set()
        for a, b in zip(o1[robot_robot].tolist(), o2[robot_robot].tolist(), strict=True):
            now.add((min(a, b), max(a, b)))
        for a, b in zip(o1[robot_obst].tolist(), o2[robot_obst].tolist(), strict=True):
            now.add((max(a, b), -1))
        first = not self.robot_hits.any()
        for a, b in now - self.touching:
            if b == -1:
                self.obstacle_hits[a] += 1
            else:
                self.robot_hits[a] += 1
                self.robot_hits[b] += 1
                if first and runner.event_callback is not None:
                    runner.event_callback("collision", [a, b], runner.sim_time)
                    first = False
        self.touching = now

    def _result(self, timed_out: bool) -> RoundResult:
        """The round's :class:`RoundResult`; a time-out names what every robot still out was
        doing."""
        runner = self.runner
        elapsed = runner.sim_time - self.start_time
        cause = ""
        if timed_out:
            out = np.flatnonzero(self.phase != DONE)
            self.travel[out] = elapsed
            parts = []
            for k in out:
                what = "dwelling at" if self.phase[k] == DWELL else "driving to"
                if self.in_bay[k]:
                    what = "waiting in its bay to start for"
                queued = self.docks.describe(k)
                if queued is not None:
                    what = queued
                elif self.traffic.blocked_for[k] > 0:
                    what = f"blocked for {self.traffic.blocked_for[k]:.0f} s on the way to"
                parts.append(f"amr_{k} {what} {self._station(k).name}")
            cause = f"round timed out after {runner.timeout:.0f} s: " + "; ".join(parts)
        return RoundResult(
            travel_time=self.travel,
            distance=self.dist,
            wait_time=self.wait,
            robot_contacts=self.robot_hits,
            obstacle_contacts=self.obstacle_hits,
            timed_out=self.phase != DONE,
            sim_time=elapsed,
            steps=int(round(elapsed / runner.model.opt.timestep)),
            timeout_cause=cause,
            stop_order=self.order,
            queue_order=self.docks.joined,
        )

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
* **Jams** -- the clocks that notice them and the four mechanisms below are
  :class:`~factory3d.fleet.jams.JamResolver`'s.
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
* **One tick** -- progress, commands, alignment and waits are compiled kernels
  (:mod:`factory3d.fleet.tick`).
* **Time-out** -- a round that runs past ``round_timeout`` ends with ``timed_out`` set and a
  ``timeout_cause`` naming the robots still out and what they were waiting for.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.fleet.detours import off_lane_speeds
from factory3d.fleet.docks import DockQueues
from factory3d.fleet.errand import Errand, RoundResult
from factory3d.fleet.jams import JAM_EVERY, JamResolver
from factory3d.fleet.kinematics import ACCEL, CRUISE, stopping_speed
from factory3d.fleet.safety import SafetyEnvelope
from factory3d.fleet.tick import (
    ARRIVE_CHECK,
    CREEP,
    LIMIT,
    NEAR_END,
    QUEUEING,
    REMAINING,
    STOP_DIST,
    STOP_TOL,
    V_STOP,
    add_waits,
    advance,
    steer,
    track,
)  # fmt: skip
from factory3d.fleet.traffic import Traffic
from factory3d.floorplan.stations import Station

__all__ = ["FleetRound"]

ARRIVE_NEAR = 0.12  # m from a station within which a robot that has slowed down has arrived
ARRIVE_REACH = 0.5  # m from its path's end beyond which a robot has not arrived
HEALTH_EVERY = 5  # control ticks between full health checks
DRIVE, DWELL, DONE = 0, 1, 2  # phases of a robot
START_RECHECK = 1.0  # s between a waiting robot's tries to start
SERVICE_TIME = 10.0  # s a shared station takes per robot (approach, dwell, leaving), roughly
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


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
        self.z = np.zeros(n, complex)  # the robots' positions (the run loop's array)
        self.jams = JamResolver(self)
        self.traffic.detour = self.jams.detour
        self.safety = SafetyEnvelope(n, runner.tick, ACCEL * runner.tick)
        self.traffic.vetoes = self.safety.vetoed_by  # (updated in place every tick)
        self.dv_max, self.per_m = ACCEL * runner.tick, 1 / self.spacing
        # one tick's working arrays: the rows of factory3d.fleet.tick (REMAINING, LIMIT, V_STOP,
        # STOP_DIST); look-ahead points; headings
        self.tick_rows = np.empty((4, n))
        self.look, self.h = np.empty(n, complex), np.empty(n, complex)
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
        length = self.runner.leg(self.here[k], self.station(k))[1][-1]
        return self.docks.bound_for(self.station(k)) - int(length / CRUISE / SERVICE_TIME)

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

    def station(self, k: int) -> Station:
        return self.errands[k].stops[self.stop_idx[k]].station

    def _start_leg(self, k: int) -> None:
        """Load robot k's path from where it is to its next stop into row k."""
        target = self.station(k)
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
        self.jams.new_path(k, s[-1], self.runner.sim_time)

    def load_off_lane(self, k: int, pts: np.ndarray) -> None:
        """Make the points ``pts`` (k, 2) of a path off the planned lanes (a detour, a new
        route) robot k's path, with their speed limits (:func:`off_lane_speeds`)."""
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self._load(k, pts[:, 0] + 1j * pts[:, 1], s, off_lane_speeds(self.planner, pts))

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
                self.jams.check()
            if runner.data.ncon:
                self._count_contacts()
            pose = runner.poses()
            advance(pose, z, self.dist)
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
        out, look, h = self.tick_rows, self.look, self.h
        flags = track(z, yaw, moving, docks.needs_dock, self.prog, self.last, self.path_xy,
                       self.path_s, self.path_v, self.length, self.v_cmd, self.per_m, out, look,
                       h)  # fmt: skip
        remaining, v_des = out[REMAINING], out[V_STOP]
        hold = docks.hold(moving, remaining) if flags & QUEUEING else None
        if hold is not None:  # brake to the hold point instead
            out[STOP_DIST] = np.where(hold >= 0, remaining - hold, remaining)
            stopping_speed(out[LIMIT], out[STOP_DIST], STOP_TOL, CREEP, v_des)
        v_des, held = self.traffic.limit(z, h, v_des, self.v_cmd, moving, self.parked, now)
        v, omega = np.empty(n), np.empty(n)
        steer(look, z, h, v_des, self.v_cmd, moving, self.dv_max, self.dock_yaw, yaw, v, omega)
        if n > 1 and now < self.traffic.until:
            jams = self.jams
            for k in np.flatnonzero(jams.escaping_until > now):  # the escape manoeuvre, within
                v[k] = min(  # the speed steps
                    max(jams.escape_v[k], self.v_cmd[k] - self.dv_max), self.v_cmd[k] + self.dv_max
                )
                omega[k] = jams.escape_w[k]
        if n > 1:
            v, omega = self.safety.filter(z, yaw, v, omega, self.v_cmd, self.traffic.priority(now))
            self.traffic.vetoed = self.safety.vetoed
        add_waits(self.wait, runner.tick, moving, hold if hold is not None else self.no_hold,
                  out[STOP_DIST], held if held is not None else self.nobody,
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
                self.here[k] = self.station(k)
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
                parts.append(f"amr_{k} {what} {self.station(k).name}")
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

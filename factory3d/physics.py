"""Physics rounds: drive every AMR through its errand in MuJoCo and measure the trip.

:class:`PhysicsRunner` owns the compiled model and a scripted fleet controller:

* **Path following** -- each leg is a planner path with a precomputed speed profile (cruise
  speed, lateral-acceleration limit in curves, deceleration into stops). A vectorised pure-
  pursuit controller turns it into (v, omega) for all robots at once, within speed and
  acceleration limits; ``wheels`` converts them to wheel speeds, ``planar`` to base velocities.
* **Docks** -- warehouse docks, the QC bay and the defect point serve one AMR at a time. An AMR
  within ``QUEUE_RADIUS`` of such a station joins its FIFO queue and holds ``spacing`` behind the
  one ahead of it along its own path; the dock is granted to the queue head once the previous
  AMR has driven clear.
* **Yielding** -- an AMR stops when another lies in the corridor ahead of it; of two AMRs that
  block each other the lower index goes first and the other backs off after a wait.
* **Time-out** -- a round that runs past ``round_timeout`` ends with ``timed_out`` set and a
  ``timeout_cause`` naming the robots still out and what they were waiting for.

The controller runs at ``control_hz``; between control ticks MuJoCo steps in C
(``mj_step(..., nstep)``), so the Python cost is paid once per tick, not once per step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from factory3d.compose import FactoryModel, compose
from factory3d.errors import PhysicsError
from factory3d.scenario import Scenario, Station

__all__ = ["Errand", "PhysicsRunner", "RoundResult", "Stop", "speed_profile", "free_flow_time"]

CRUISE = 1.2  # m/s, cruise speed (the AMR's top speed is 1.5 m/s)
ACCEL = 2.0  # m/s^2, longitudinal acceleration and deceleration limit
LAT_ACCEL = 1.5  # m/s^2, lateral acceleration limit in curves
OMEGA_MAX = 2.0  # rad/s
QUEUE_RADIUS = 7.0  # m of path before a shared station at which an AMR joins its queue
QUEUE_SPACING = 1.4  # m between queued AMRs
STOP_TOL = 0.08  # m, arrival tolerance at a station
VELOCITY_GAIN = 0.0  # wheels: proportional correction on the body-velocity error
DRIVE, DWELL, DONE = 0, 1, 2


@dataclass
class Stop:
    """One station of an errand and how long the AMR stays there (seconds)."""

    station: Station
    dwell: float


@dataclass
class Errand:
    """The stations one AMR visits this round, in order (the last is usually its home bay)."""

    stops: list[Stop]


@dataclass
class RoundResult:
    """What the physics measured for one round, one entry per AMR."""

    travel_time: np.ndarray  # s from round start until the AMR finished its errand
    distance: np.ndarray  # m driven
    wait_time: np.ndarray  # s spent queued at docks or yielding
    robot_contacts: np.ndarray  # robot-robot contact onsets
    obstacle_contacts: np.ndarray  # robot-obstacle contact onsets
    timed_out: np.ndarray  # bool
    sim_time: float  # s simulated this round
    steps: int  # physics steps taken
    timeout_cause: str = ""
    stop_order: dict[str, list[int]] = field(default_factory=dict)  # station -> arrival order


def speed_profile(path: np.ndarray, v_max: float = CRUISE) -> np.ndarray:
    """Speed limit at each path point: cruise, curve (a_lat / kappa), and braking to the end."""
    n = len(path)
    v = np.full(n, v_max)
    if n >= 3:
        a, b, c = path[:-2], path[1:-1], path[2:]
        ab, bc, ac = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(c - a, axis=1))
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


class PhysicsRunner:
    """The factory in MuJoCo: reset robots to their bays and run one errand per AMR per round."""

    def __init__(
        self,
        scenario: Scenario,
        n_amrs: int | None = None,
        drive: str = "planar",
        control_hz: float = 10.0,
        frame_interval: float | None = None,
    ):
        self.scenario = scenario
        self.fm: FactoryModel = compose(scenario, n_amrs, drive)
        self.model = self.fm.model
        self.data = mujoco.MjData(self.model)
        self.n = self.fm.n
        self.drive = drive
        self.homes = scenario.spawns[: self.n]
        dt = self.model.opt.timestep
        self.nstep = max(1, int(round(1.0 / (control_hz * dt))))
        self.tick = self.nstep * dt
        self.frame_interval = frame_interval
        self.timeout = float(scenario.constants["round_timeout"])
        self._leg_cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self.shared = [*scenario.warehouses, scenario.qc, scenario.defect]
        self.reset()

    # -- setup ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Every AMR parked in its home bay, at rest."""
        mujoco.mj_resetData(self.model, self.data)
        q = self.data.qpos
        for k, home in enumerate(self.homes):
            a = self.fm.qpos_adr[k]
            if self.drive == "planar":
                q[a : a + 3] = [home.pos[0], home.pos[1], home.yaw]
            else:
                q[a : a + 3] = [home.pos[0], home.pos[1], 0.0]
                q[a + 3 : a + 7] = [math.cos(home.yaw / 2), 0, 0, math.sin(home.yaw / 2)]
        mujoco.mj_forward(self.model, self.data)
        self.sim_time = 0.0

    def leg(self, a: Station, b: Station) -> tuple[np.ndarray, np.ndarray]:
        """(path, speed profile) from station a to station b, cached."""
        key = (a.name, b.name)
        if key not in self._leg_cache:
            path = self.scenario.leg(a, b)
            self._leg_cache[key] = (path, speed_profile(path))
        return self._leg_cache[key]

    def tau_ref(self) -> float:
        """Free-flow time (s) of the reference trip: bay -> nearest warehouse -> bay, no traffic.

        Averaged over the AMRs' home bays; includes the unloading dwell.
        """
        dwell = float(self.scenario.constants["dwell_dock"])
        times = []
        for home in self.homes:
            best = min(
                free_flow_time(self.leg(home, w)[0]) + free_flow_time(self.leg(w, home)[0])
                for w in self.scenario.warehouses
            )
            times.append(best + dwell)
        return float(np.mean(times))

    # -- state -----------------------------------------------------------------------------
    def poses(self) -> np.ndarray:
        """(N, 3) x, y, yaw of every AMR."""
        q, a = self.data.qpos, self.fm.qpos_adr
        if self.drive == "planar":
            return np.column_stack([q[a], q[a + 1], q[a + 2]])
        w, x, y, z = q[a + 3], q[a + 4], q[a + 5], q[a + 6]
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return np.column_stack([q[a], q[a + 1], yaw])

    def _health(self) -> None:
        d = self.data
        if not np.all(np.isfinite(d.qpos)) or not np.all(np.isfinite(d.qvel)):
            bad = [k for k in range(self.n) if not np.all(np.isfinite(d.qpos[self.fm.qpos_adr[k] : self.fm.qpos_adr[k] + 3]))]
            who = f"amr{bad[0]}" if bad else "the model"
            raise PhysicsError(f"NaN in the simulation state of {who} at t = {self.sim_time:.2f} s")
        x0, y0, x1, y1 = self.scenario.bounds
        pos = d.xpos[self.fm.base_body]
        for k in range(self.n):
            px, py, pz = pos[k]
            if not (x0 - 0.5 <= px <= x1 + 0.5 and y0 - 0.5 <= py <= y1 + 0.5) or not -0.2 < pz < 0.5:
                raise PhysicsError(
                    f"amr{k} left the floor at t = {self.sim_time:.2f} s (position {np.round(pos[k], 2).tolist()})"
                )
        if self.drive == "wheels":
            up = d.xmat[self.fm.base_body][:, 8]
            tipped = np.flatnonzero(up < 0.8)
            if len(tipped):
                k = int(tipped[0])
                raise PhysicsError(f"amr{k} tipped over at t = {self.sim_time:.2f} s (tilt {math.degrees(math.acos(min(1, up[k]))):.0f} deg)")

    # -- one round ---------------------------------------------------------------------------
    def run_round(
        self, errands: list[Errand], frame_callback: Callable[[float], None] | None = None
    ) -> RoundResult:
        """Drive every AMR through its errand; return the measured trip facts."""
        if len(errands) != self.n:
            raise ValueError(f"expected {self.n} errands, got {len(errands)}")
        n, m, d, fm = self.n, self.model, self.data, self.fm
        start_time = self.sim_time
        travel = np.zeros(n)
        dist = np.zeros(n)
        wait = np.zeros(n)
        rr = np.zeros(n, dtype=int)
        ro = np.zeros(n, dtype=int)
        phase = np.full(n, DRIVE)
        dwell_until = np.zeros(n)
        stop_idx = np.zeros(n, dtype=int)
        here: list[Station] = [self.homes[k] for k in range(n)]
        order: dict[str, list[int]] = {}
        queues: dict[str, list[int]] = {s.name: [] for s in self.shared}
        occupant: dict[str, int] = {s.name: -1 for s in self.shared}
        shared_names = set(queues)
        # per-robot current leg, padded arrays for the vectorised controller
        paths: list[np.ndarray] = [None] * n  # type: ignore[list-item]
        profiles: list[np.ndarray] = [None] * n  # type: ignore[list-item]
        kmax = 1
        s_along = np.zeros(n)
        prog = np.zeros(n, dtype=int)
        v_cmd = np.zeros(n)
        blocked_for = np.zeros(n)
        backing = np.zeros(n)
        prev_contacts: set[tuple[int, int]] = set()

        def start_leg(k: int) -> None:
            nonlocal kmax
            target = errands[k].stops[stop_idx[k]].station
            paths[k], profiles[k] = self.leg(here[k], target)
            prog[k] = 0
            s_along[k] = 0.0
            kmax = max(kmax, len(paths[k]))

        for k in range(n):
            if errands[k].stops:
                start_leg(k)
            else:
                phase[k] = DONE
        next_frame = self.sim_time
        last_pos = self.poses()[:, :2].copy()
        timed_out = False
        while True:
            if frame_callback is not None and self.frame_interval and self.sim_time >= next_frame - 1e-9:
                frame_callback(self.sim_time)
                next_frame += self.frame_interval
            if np.all(phase == DONE):
                break
            if self.sim_time - start_time > self.timeout:
                timed_out = True
                break
            pose = self.poses()
            xy, yaw = pose[:, :2], pose[:, 2]
            heading = np.column_stack([np.cos(yaw), np.sin(yaw)])
            # progress along the current path (windowed nearest point) and the speed limit
            look = np.zeros((n, 2))
            remaining = np.zeros(n)
            v_lim = np.zeros(n)
            for k in range(n):
                if phase[k] != DRIVE:
                    continue
                p = paths[k]
                lo, hi = prog[k], min(len(p), prog[k] + 12)
                j = lo + int(np.argmin(np.sum((p[lo:hi] - xy[k]) ** 2, axis=1)))
                prog[k] = j
                seg = np.linalg.norm(np.diff(p[j:], axis=0), axis=1)
                rem = float(seg.sum()) + float(np.linalg.norm(p[j] - xy[k])) * (j == len(p) - 1)
                remaining[k] = rem
                la = 0.5 + 0.5 * abs(v_cmd[k])
                cum = np.cumsum(seg)
                t = j + int(np.searchsorted(cum, la)) + 1
                look[k] = p[min(t, len(p) - 1)]
                v_lim[k] = profiles[k][j]
            # docks: queue, hold, grant
            hold = np.full(n, -1.0)
            for k in range(n):
                if phase[k] != DRIVE:
                    continue
                st = errands[k].stops[stop_idx[k]].station
                if st.name not in shared_names:
                    continue
                q = queues[st.name]
                if k not in q and remaining[k] <= QUEUE_RADIUS:
                    q.append(k)
                if k in q and occupant[st.name] != k:
                    if occupant[st.name] == -1 and q[0] == k:
                        occupant[st.name] = k
                    else:
                        pos_in_q = q.index(k) + (occupant[st.name] != -1 and occupant[st.name] not in q)
                        hold[k] = st.radius + 1.3 + 0.3 + QUEUE_SPACING * max(pos_in_q - 1, 0) + (
                            0.0 if pos_in_q else 0.0
                        )
            # speed command from the profile, stopping distance and the hold point
            stop_dist = np.where(hold >= 0, remaining - hold, remaining)
            v_des = np.minimum(v_lim, np.sqrt(2 * ACCEL * np.clip(stop_dist - 0.02, 0, None)))
            v_des = np.where(stop_dist < 0.02, 0.0, np.maximum(v_des, np.where(stop_dist > STOP_TOL, 0.12, 0.0)))
            held = (hold >= 0) & (stop_dist < 0.3)
            # yielding: another robot in the corridor ahead
            rel = xy[None, :, :] - xy[:, None, :]
            fx = np.einsum("ijk,ik->ij", rel, heading)
            fy = rel[..., 0] * -heading[:, None, 1] + rel[..., 1] * heading[:, None, 0]
            reach = 1.25 + 0.9 * np.abs(v_cmd)[:, None]
            ahead = (fx > 0.2) & (fx < reach) & (np.abs(fy) < 0.72)
            np.fill_diagonal(ahead, False)
            moving = phase == DRIVE
            ahead &= moving[:, None]
            mutual = ahead & ahead.T
            idx = np.arange(n)
            yields = ahead & ~(mutual & (idx[:, None] < idx[None, :]))
            blocked = yields.any(axis=1)
            blocked_for = np.where(blocked & moving, blocked_for + self.tick, 0.0)
            backing = np.where(mutual.any(axis=1) & (blocked_for > 2.0), 1.0, np.maximum(backing - self.tick, 0))
            v_des = np.where(blocked, 0.0, v_des)
            v_des = np.where((backing > 0) & blocked, -0.25, v_des)
            v_des = np.where(moving, v_des, 0.0)
            wait += np.where(moving & (blocked | held), self.tick, 0.0)
            # pure pursuit
            to = look - xy
            lx = np.einsum("ij,ij->i", to, heading)
            ly = -to[:, 0] * heading[:, 1] + to[:, 1] * heading[:, 0]
            l2 = np.maximum(lx**2 + ly**2, 1e-6)
            alpha = np.arctan2(ly, lx)
            turn_in_place = np.abs(alpha) > 1.2
            v_des = np.where(turn_in_place & (v_des > 0), 0.0, v_des)
            v_new = np.clip(v_des, v_cmd - ACCEL * self.tick, v_cmd + ACCEL * self.tick)
            omega = np.where(
                turn_in_place,
                np.sign(alpha) * 1.2,
                2 * ly / l2 * np.maximum(np.abs(v_new), 0.25) * np.sign(v_new + 1e-9),
            )
            omega = np.clip(omega, -OMEGA_MAX, OMEGA_MAX)
            omega = np.where(moving, omega, 0.0)
            v_cmd = v_new
            self._actuate(v_cmd, omega, yaw)
            mujoco.mj_step(m, d, nstep=self.nstep)
            self.sim_time += self.tick
            self._health()
            # contacts (onsets)
            now = set()
            if d.ncon:
                g = d.contact.geom
                o1, o2 = fm.geom_owner[g[:, 0]], fm.geom_owner[g[:, 1]]
                for a_, b_ in zip(o1.tolist(), o2.tolist(), strict=True):
                    if a_ >= 0 and b_ >= 0 and a_ != b_:
                        now.add((min(a_, b_), max(a_, b_)))
                    elif a_ >= 0 and b_ == -1:
                        now.add((a_, -1))
                    elif b_ >= 0 and a_ == -1:
                        now.add((b_, -1))
            for pair in now - prev_contacts:
                if pair[1] == -1:
                    ro[pair[0]] += 1
                else:
                    rr[pair[0]] += 1
                    rr[pair[1]] += 1
            prev_contacts = now
            new_pos = self.poses()[:, :2]
            dist += np.linalg.norm(new_pos - last_pos, axis=1)
            last_pos = new_pos.copy()
            # arrivals, dwell, departures
            for k in range(n):
                if phase[k] == DRIVE:
                    st = errands[k].stops[stop_idx[k]].station
                    granted = st.name not in shared_names or occupant[st.name] == k
                    at_end = remaining[k] < STOP_TOL or (
                        remaining[k] < 0.25 and np.linalg.norm(xy[k] - paths[k][-1]) < 0.25 and abs(v_cmd[k]) < 0.15
                    )
                    if granted and at_end:
                        phase[k] = DWELL
                        dwell_until[k] = self.sim_time + errands[k].stops[stop_idx[k]].dwell
                        order.setdefault(st.name, []).append(k)
                        if st.name in shared_names:
                            queues[st.name].remove(k) if k in queues[st.name] else None
                        v_cmd[k] = 0.0
                elif phase[k] == DWELL and self.sim_time >= dwell_until[k]:
                    here[k] = errands[k].stops[stop_idx[k]].station
                    stop_idx[k] += 1
                    if stop_idx[k] >= len(errands[k].stops):
                        phase[k] = DONE
                        travel[k] = self.sim_time - start_time
                    else:
                        phase[k] = DRIVE
                        start_leg(k)
            # release a dock once its occupant has driven clear of it
            for name, k in occupant.items():
                if k >= 0 and (phase[k] == DONE or (phase[k] == DRIVE and here[k].name == name and s_clear(xy[k], here[k]))):
                    occupant[name] = -1
        self._actuate(np.zeros(n), np.zeros(n), self.poses()[:, 2])
        cause = ""
        if timed_out:
            out = np.flatnonzero(phase != DONE)
            travel[out] = self.sim_time - start_time
            parts = []
            for k in out:
                st = errands[k].stops[stop_idx[k]].station
                what = "dwelling at" if phase[k] == DWELL else "driving to"
                if st.name in queues and k in queues[st.name] and occupant[st.name] != k:
                    what = f"queued (position {queues[st.name].index(k) + 1}) for"
                elif blocked_for[k] > 0:
                    what = f"blocked for {blocked_for[k]:.0f} s on the way to"
                parts.append(f"amr{k} {what} {st.name}")
            cause = f"round timed out after {self.timeout:.0f} s: " + "; ".join(parts)
        return RoundResult(
            travel_time=travel,
            distance=dist,
            wait_time=wait,
            robot_contacts=rr,
            obstacle_contacts=ro,
            timed_out=(phase != DONE),
            sim_time=self.sim_time - start_time,
            steps=int(round((self.sim_time - start_time) / m.opt.timestep)),
            timeout_cause=cause,
            stop_order=order,
        )

    def _actuate(self, v: np.ndarray, omega: np.ndarray, yaw: np.ndarray) -> None:
        c, a = self.data.ctrl, self.fm.ctrl_adr
        if self.drive == "planar":
            c[a] = v * np.cos(yaw)
            c[a + 1] = v * np.sin(yaw)
            c[a + 2] = omega
            return
        # wheel speeds from (v, omega), with a proportional loop on the measured body velocity
        # that compensates wheel-floor creep (as a real AMR closes its loop on odometry)
        qv, dv = self.data.qvel, self.fm.qvel_adr
        v_meas = qv[dv] * np.cos(yaw) + qv[dv + 1] * np.sin(yaw)
        moving = np.abs(v) > 1e-6
        v = np.where(moving, v + VELOCITY_GAIN * (v - v_meas), 0.0)
        omega = np.where(moving | (np.abs(omega) > 1e-6), omega + VELOCITY_GAIN * (omega - qv[dv + 5]), 0.0)
        r, half = self.fm.wheel_radius, self.fm.wheel_base / 2
        c[a] = (v - omega * half) / r
        c[a + 1] = (v + omega * half) / r


def s_clear(xy: np.ndarray, station: Station) -> bool:
    """Whether an AMR leaving ``station`` has driven clear of its dock."""
    return float(np.linalg.norm(xy - station.pos)) > 1.2

"""Physics rounds: drive every AMR through its errand in MuJoCo and measure the trip.

:class:`PhysicsRunner` owns the compiled model and a scripted fleet controller:

* **Path following** -- each leg is a planner path with a precomputed speed profile (cruise
  speed, lateral-acceleration limit in curves, deceleration into stops). A vectorised pure-
  pursuit controller turns it into (v, omega) for all robots at once, within speed and
  acceleration limits; ``wheels`` converts them to wheel speeds, ``planar`` to base velocities.
* **Docks** -- warehouse docks, the QC bay and the defect point serve one AMR at a time. An AMR
  within ``QUEUE_RADIUS`` of such a station joins its FIFO queue and holds ``QUEUE_SPACING``
  behind the one ahead of it along its own path; the dock is granted to the queue head once the previous
  AMR has driven clear.
* **Yielding** -- an AMR stops when another lies in the corridor ahead of it (sized by both
  footprints and its speed), and gives way to a lower-index AMR whose predicted track comes too
  close. Robots that wait for each other in a cycle are found on the wait-for graph; the
  highest index with room behind it reverses briefly (or one behind the cycle does), and if
  none can, the lowest index gets the right of way, stopping only when about to touch.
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

from factory3d.compose import DRIVES, FactoryModel, compose
from factory3d.errors import PhysicsError
from factory3d.roundcache import RoundCache, errand_key, model_digest
from factory3d.scenario import AMR_HALF, Scenario, Station

__all__ = [
    "Errand",
    "PhysicsRunner",
    "RoundResult",
    "Stop",
    "free_flow_time",
    "reference_time",
    "speed_profile",
]

CRUISE = 1.2  # m/s, cruise speed (the AMR's top speed is 1.5 m/s)
ACCEL = 2.0  # m/s^2, longitudinal acceleration and deceleration limit
LAT_ACCEL = 1.5  # m/s^2, lateral acceleration limit in curves
OMEGA_MAX = 2.0  # rad/s
QUEUE_RADIUS = 7.0  # m of path before a shared station at which an AMR joins its queue
QUEUE_SPACING = 1.4  # m between queued AMRs
STOP_TOL = 0.08  # m, arrival tolerance at a station
BACKOFF_TIME = 1.5  # s a robot reverses to resolve a mutual block
BACKOFF_SPEED = 0.25  # m/s
HEALTH_EVERY = 5  # control ticks between full health checks
CREEP = 0.12  # m/s, the slowest speed when closing the last centimetres to a stop
APPROACH_HOLD = 1.6  # m before a busy station where the first queued AMR waits
DRIVE, DWELL, DONE = 0, 1, 2
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper (axis 0: 1-D arrays)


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
    stop_order: dict[str, list[int]] = field(default_factory=dict)  # station -> docking order
    queue_order: dict[str, list[int]] = field(default_factory=dict)  # station -> joining order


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


class PhysicsRunner:
    """The factory in MuJoCo: reset robots to their bays and run one errand per AMR per round."""

    def __init__(
        self,
        scenario: Scenario,
        n_amrs: int | None = None,
        drive: str = "planar",
        control_hz: float | None = None,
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
        control_hz = control_hz or DRIVES[drive][1]
        self.nstep = max(1, int(round(1.0 / (control_hz * dt))))
        self.tick = self.nstep * dt
        self.frame_interval = frame_interval
        self.control_log: list[np.ndarray] | None = None  # set to [] to record every tick's ctrl
        # event_callback(kind, robots, sim_time): "collision" at a round's first robot-robot
        # contact, "timeout" before the robots are recovered (debug images hook in here)
        self.event_callback: Callable[[str, list[int], float], None] | None = None
        self.timeout = float(scenario.constants["round_timeout"])
        # exact memo of rounds (factory3d.roundcache); None simulates every round
        self.cache: RoundCache | None = None
        self.last_cached = False  # whether the last round came from the cache
        self._digest: str | None = None
        self._leg_cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        a = self.fm.qpos_adr
        self._pose_idx = np.column_stack([a, a + 1, a + 2])
        self._quat_idx = np.column_stack([a + 3, a + 4, a + 5, a + 6])
        x0, y0, x1, y1 = scenario.bounds
        self._floor = (x0 - 0.5, y0 - 0.5, x1 + 0.5, y1 + 0.5)
        self.shared = [*scenario.warehouses, scenario.qc, scenario.defect]
        self.reset()

    # -- setup ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Every AMR parked in its home bay, at rest; the clock back at zero."""
        self.dock()

    def dock(self) -> None:
        """Snap every AMR into its home bay at rest, as a docking station aligns it, with a
        fresh MuJoCo state (no velocities, controls, solver warm start or contacts carried
        over) and the round clock at zero. Every round starts here, so a round's result is a
        pure function of the model, the controller and the joint errand."""
        mujoco.mj_resetData(self.model, self.data)
        self.park_all()
        self.sim_time = 0.0

    def park_all(self) -> None:
        """Put every AMR back in its home bay at rest (after a time-out, say), keeping the clock."""
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        q = self.data.qpos
        for k, home in enumerate(self.homes):
            a = self.fm.qpos_adr[k]
            if self.drive == "planar":
                q[a : a + 3] = [home.pos[0], home.pos[1], home.yaw]
            else:
                q[a : a + 3] = [home.pos[0], home.pos[1], 0.0]
                q[a + 3 : a + 7] = [math.cos(home.yaw / 2), 0, 0, math.sin(home.yaw / 2)]
        mujoco.mj_forward(self.model, self.data)

    def leg(self, a: Station, b: Station) -> tuple[np.ndarray, np.ndarray]:
        """(path, speed profile) from station a to station b, cached."""
        key = (a.name, b.name)
        if key not in self._leg_cache:
            path = self.scenario.leg(a, b)
            self._leg_cache[key] = (path, speed_profile(path))
        return self._leg_cache[key]

    def tau_ref(self) -> float:
        """Free-flow time (s) of the reference trip; see :func:`reference_time`."""
        return reference_time(self.scenario, self.n)

    # -- state -----------------------------------------------------------------------------
    def poses(self) -> np.ndarray:
        """(N, 3) x, y, yaw of every AMR."""
        q = self.data.qpos
        if self.drive == "planar":
            return q[self._pose_idx]
        quat = q[self._quat_idx]  # (N, 4) w, x, y, z
        w, x, y, z = quat.T
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        out = q[self._pose_idx]
        out[:, 2] = yaw
        return out

    def _health(self) -> None:
        """Raise :class:`PhysicsError` on NaN state, a robot off the floor or tipped over.

        Rounds call it every ``HEALTH_EVERY`` control ticks, so a fault is reported within
        about a second of simulated time of its onset.
        """
        d = self.data
        if not np.isfinite(d.qpos).all():
            q = d.qpos[self._pose_idx]
            bad = np.flatnonzero(~np.isfinite(q).all(axis=1))
            who = f"amr_{bad[0]}" if len(bad) else "the model"
            raise PhysicsError(f"NaN in the simulation state of {who} at t = {self.sim_time:.2f} s")
        x0, y0, x1, y1 = self._floor
        q = d.qpos[self._pose_idx]
        off = (q[:, 0] < x0) | (q[:, 0] > x1) | (q[:, 1] < y0) | (q[:, 1] > y1)
        if self.drive == "wheels":
            z = d.qpos[self._pose_idx[:, 0] + 2]
            off |= (z < -0.2) | (z > 0.5)
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise PhysicsError(
                f"amr_{k} left the floor at t = {self.sim_time:.2f} s "
                f"(position {np.round(q[k, :2], 2).tolist()})"
            )
        if self.drive == "wheels":
            quat = d.qpos[self._quat_idx]
            up = 1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)  # z of the body's z axis
            if up.min() < 0.8:
                k = int(up.argmin())
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, up[k]))))
                raise PhysicsError(
                    f"amr_{k} tipped over at t = {self.sim_time:.2f} s (tilt {tilt:.0f} deg)"
                )

    # -- one round ---------------------------------------------------------------------------
    def run_round(
        self, errands: list[Errand], frame_callback: Callable[[float], None] | None = None
    ) -> RoundResult:
        """Drive every AMR through its errand; return the measured trip facts.

        ``frame_callback(sim_time)`` is called every ``frame_interval`` simulated seconds.
        """
        if len(errands) != self.n:
            raise ValueError(f"expected {self.n} errands, got {len(errands)}")
        self.dock()
        self.last_cached = False
        rendering = frame_callback is not None and bool(self.frame_interval)
        key = None
        if self.cache is not None and not rendering and self.control_log is None:
            key = self.round_key(errands)
            hit = self.cache.get(key)
            # a round whose events call event_callback (debug images) is simulated again
            if hit is not None and (self.event_callback is None or not _has_events(hit)):
                self.last_cached = True
                self.sim_time = hit.sim_time
                return hit
        result = _Fleet(self, errands).run(frame_callback)
        if result.timed_out.any():  # the fleet manager recovers the robots to their bays
            if self.event_callback is not None:
                self.event_callback(
                    "timeout", np.flatnonzero(result.timed_out).tolist(), self.sim_time
                )
            self.park_all()
        if key is not None and (self.event_callback is None or not _has_events(result)):
            self.cache.put(key, result)
        return result

    @property
    def digest(self) -> str:
        """Digest of the model, drive and controller code (:func:`roundcache.model_digest`)."""
        if self._digest is None:
            self._digest = model_digest(self.model, self.drive)
        return self._digest

    def round_key(self, errands: list[Errand]) -> str:
        """Cache key of a round under this model digest: control rate, time-out, errands."""
        return f"nstep={self.nstep};timeout={self.timeout!r};" + errand_key(errands)

    def _actuate(self, v: np.ndarray, omega: np.ndarray, yaw: np.ndarray) -> None:
        c, a = self.data.ctrl, self.fm.ctrl_adr
        if self.drive == "planar":
            c[a] = v * np.cos(yaw)
            c[a + 1] = v * np.sin(yaw)
            c[a + 2] = omega
        else:
            self._wheel_speeds(v, omega, yaw)
        if self.control_log is not None:
            self.control_log.append(c.copy())

    def _wheel_speeds(self, v: np.ndarray, omega: np.ndarray, yaw: np.ndarray) -> None:
        """Differential drive: left/right wheel speeds from (v, omega)."""
        c, a = self.data.ctrl, self.fm.ctrl_adr
        r, half = self.fm.wheel_radius, self.fm.wheel_base / 2
        c[a] = (v - omega * half) / r
        c[a + 1] = (v + omega * half) / r


def _has_events(result: RoundResult) -> bool:
    """Whether the round called ``event_callback`` (a robot-robot contact or a time-out)."""
    return bool(result.robot_contacts.any() or result.timed_out.any())


CORRIDOR_HALF_WIDTH = 0.85  # m: a robot's half width (0.3) + another's circumscribed radius
SAFE_DISTANCE = 1.25  # m between centres that predicted tracks must keep
HORIZON = 2.5  # s of constant-velocity prediction


def _yield(z, h, v_intent, v_now, moving, offdiag, lower, docked):
    """Who must stop: ``(stop, waits_for, touching)``, or Nones when nobody is near.

    (1) Never drive into a robot in the corridor ahead. (2) Give way to a higher-priority
    (lower-index) robot whose constant-velocity track comes closer than ``SAFE_DISTANCE``
    within ``HORIZON``, unless already standing in its way (then it stops for us). A robot that
    stands still has no track to yield to; robot i's track uses the speed it wants, j's what it
    drives. ``waits_for[i, j]``: i is stopped because of j (the fleet resolves cycles of it);
    ``touching``: robots with another one right at their nose (a stop even with right of way).
    Positions ``z`` and headings ``h`` are complex numbers (x + iy, e^{i yaw}).
    """
    rel = z[None, :] - z[:, None]  # rel[i, j] = z_j - z_i
    near = offdiag & (np.abs(rel) < 6.0) & moving[:, None]
    if not _any(near, axis=None):
        return None, None, None
    hc = np.conj(h)[:, None]
    loc = rel * hc  # j in i's frame: forward (real), left (imag)
    fx, fy = loc.real, np.abs(loc.imag)
    # j's footprint seen from i: half extents along and across i's heading
    turn = h[None, :] * hc
    c, sn = np.abs(turn.real), np.abs(turn.imag)
    along = AMR_HALF[0] * c + AMR_HALF[1] * sn
    across = AMR_HALF[0] * sn + AMR_HALF[1] * c
    half_width = AMR_HALF[1] + across + 0.06  # i's half width, j's extent, a margin
    reach = AMR_HALF[0] + along + 0.3 + 1.2 * np.abs(v_now)[:, None]
    touching = near & (fx > 0.2) & (fx < AMR_HALF[0] + along + 0.12) & (fy < half_width)
    # robots standing at a station are kept clear by the planner's keep-out lanes: only an
    # imminent touch stops a robot passing them
    ahead = np.where(
        docked[None, :], touching, near & (fx > 0.2) & (fx < reach) & (fy < half_width)
    )
    blocked = _any(ahead, axis=1)
    mine = h * np.where(moving, np.maximum(v_intent, 0.0), 0.0)
    speed_j = np.where(moving & ~blocked & (v_now > 0.05), v_now, 0.0)
    dv = (h * speed_j)[None, :] - mine[:, None]
    t = np.minimum(
        np.maximum(-(rel * np.conj(dv)).real / np.maximum(np.abs(dv) ** 2, 1e-9), 0), HORIZON
    )
    conflict = near & (np.abs(rel + dv * t) < SAFE_DISTANCE) & (speed_j > 0)[None, :]
    in_its_way = (fx.T > 0.0) & (fx.T < 2.5) & (fy.T < half_width.T)
    waits_for = ahead | (conflict & lower & ~in_its_way)
    return _any(waits_for, axis=1), waits_for, _any(touching, axis=1)


def _waits_closure(waits_for: np.ndarray) -> np.ndarray:
    """(N, N) bool: i waits for j, directly or through others (transitive closure)."""
    reach = waits_for.copy()
    for _ in range(int(np.ceil(np.log2(max(len(reach), 2)))) + 1):
        reach = reach | ((reach.astype(np.int32) @ reach.astype(np.int32)) > 0)
    return reach


class _Fleet:
    """State of one round: every AMR's leg, progress, phase and the dock queues (vectorised)."""

    def __init__(self, runner: PhysicsRunner, errands: list[Errand]):
        self.r, self.errands = runner, errands
        n = self.n = runner.n
        self.start_time = runner.sim_time
        self.travel, self.dist, self.wait = np.zeros(n), np.zeros(n), np.zeros(n)
        self.rr, self.ro = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
        self.phase = np.full(n, DRIVE)
        self.dwell_until = np.zeros(n)
        self.stop_idx = np.zeros(n, dtype=int)
        self.here: list[Station] = list(runner.homes)
        self.order: dict[str, list[int]] = {}  # station -> robots in the order they docked
        self.joined: dict[str, list[int]] = {}  # shared station -> robots in queue-join order
        self.shared = {s.name: i for i, s in enumerate(runner.shared)}
        self.queues: list[list[int]] = [[] for _ in runner.shared]
        self.occupant = np.full(len(runner.shared), -1)
        self.target = np.full(n, -1)  # index of the shared station a robot drives to, or -1
        self.granted = np.zeros(n, dtype=bool)
        self.needs_dock = np.zeros(n, dtype=bool)  # driving to a shared station not yet granted
        self.occupied: set[int] = set()  # shared stations with an occupant
        self.prog = np.zeros(n, dtype=int)
        self.v_cmd = np.zeros(n)
        self.blocked_for = np.zeros(n)
        self.backing = np.zeros(n)  # sim time until which a robot backs off
        self.right_of_way = np.zeros(n)  # sim time until which a robot ignores yielding
        self.contacts: set[tuple[int, int]] = set()
        self.k_cap = 64
        self.P = np.zeros((n, self.k_cap), dtype=complex)  # path points as x + iy
        self.S = np.zeros((n, self.k_cap))
        self.V = np.zeros((n, self.k_cap))
        self.last = np.zeros(n, dtype=int)  # index of each path's last point
        self.length = np.zeros(n)  # length of each robot's current path
        for k in range(n):
            if errands[k].stops:
                self._start_leg(k)
            else:
                self.phase[k] = DONE

    def _station(self, k: int) -> Station:
        return self.errands[k].stops[self.stop_idx[k]].station

    def _start_leg(self, k: int) -> None:
        target = self._station(k)
        path, profile = self.r.leg(self.here[k], target)
        if len(path) > self.k_cap:
            grow = len(path) - self.k_cap + 64
            self.P = np.pad(self.P, ((0, 0), (0, grow)), mode="edge")
            self.S = np.pad(self.S, ((0, 0), (0, grow)), mode="edge")
            self.V = np.pad(self.V, ((0, 0), (0, grow)))
            self.k_cap += grow
        m = len(path)
        zpath = path[:, 0] + 1j * path[:, 1]
        self.P[k, :m], self.P[k, m:] = zpath, zpath[-1]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        self.S[k, :m], self.S[k, m:] = s, s[-1]
        self.V[k, :m], self.V[k, m:] = profile, 0.0
        self.last[k] = m - 1
        self.length[k] = s[-1]
        self.prog[k] = 0
        self.target[k] = self.shared.get(target.name, -1)
        self.granted[k] = self.target[k] < 0
        self.needs_dock[k] = not self.granted[k]

    def run(self, frame_callback) -> RoundResult:
        r, n = self.r, self.n
        m, d = r.model, r.data
        rows = np.arange(n)
        window = np.arange(12)
        spacing = r.scenario.planner.spacing
        offdiag = ~np.eye(n, dtype=bool)
        lower = np.tri(n, n, -1, dtype=bool)  # lower[i, j]: j < i, so j outranks i
        dv_max = ACCEL * r.tick
        next_frame = r.sim_time
        pose = r.poses()
        z = pose[:, 0] + 1j * pose[:, 1]
        timed_out = False
        tick = 0
        while True:
            if frame_callback is not None and r.frame_interval and r.sim_time >= next_frame - 1e-9:
                frame_callback(r.sim_time)
                next_frame += r.frame_interval
            moving = self.phase == DRIVE
            if not _any(moving) and not _any(self.phase == DWELL):
                break
            if r.sim_time - self.start_time > r.timeout:
                timed_out = True
                break
            h = np.exp(1j * pose[:, 2])
            # progress along the path: nearest point in a window ahead of the last one
            win = np.minimum(self.prog[:, None] + window, self.last[:, None])
            self.prog = win[rows, np.abs(self.P[rows[:, None], win] - z[:, None]).argmin(axis=1)]
            remaining = self.length - self.S[rows, self.prog]
            ahead = (0.5 + 0.5 * np.abs(self.v_cmd)) * (1 / spacing) + 1
            look = self.P[rows, np.minimum(self.prog + ahead.astype(int), self.last)]
            # speed: the path's profile, braking to the end or to the queue's hold point
            hold = self._queue(moving, remaining)
            stop_dist = (
                remaining if hold is None else np.where(hold >= 0, remaining - hold, remaining)
            )
            v_des = np.minimum(
                self.V[rows, self.prog], np.sqrt(np.maximum(2 * ACCEL * (stop_dist - 0.02), 0.0))
            )
            v_des = np.where(
                stop_dist < 0.02, 0.0, np.maximum(v_des, CREEP * (stop_dist > STOP_TOL))
            )
            waiting = moving & ((hold >= 0) & (stop_dist < 0.3) if hold is not None else False)
            if n > 1:
                docked = self.phase != DRIVE
                stop, waits_for, touching = _yield(
                    z, h, v_des, self.v_cmd, moving, offdiag, lower, docked
                )
                if stop is not None:
                    self.blocked_for = np.where(stop & moving, self.blocked_for + r.tick, 0.0)
                    if _any(self.blocked_for > 1.0):
                        self._break_deadlocks(waits_for, z, h)
                    passing = self.right_of_way > r.sim_time
                    stop = np.where(passing, touching, stop)
                    back = self.backing > r.sim_time
                    if _any(back):
                        back &= self._room_behind(z, h)
                        self.backing = np.where(
                            back, self.backing, np.minimum(self.backing, r.sim_time)
                        )
                    v_des = np.where(back, -BACKOFF_SPEED, np.where(stop, 0.0, v_des))
                    waiting |= moving & (stop | back)
                else:
                    self.blocked_for[:] = 0.0
            self.wait += waiting * r.tick
            # pure pursuit towards the look-ahead point
            local = (look - z) * np.conj(h)
            lx, ly = local.real, local.imag
            turn = np.abs(np.arctan2(ly, lx)) > 1.2  # target far off the nose: turn in place
            v_des = np.where(moving & ~(turn & (v_des > 0)), v_des, 0.0)
            v = np.minimum(np.maximum(v_des, self.v_cmd - dv_max), self.v_cmd + dv_max)
            curv = 2 * ly / np.maximum(lx * lx + ly * ly, 1e-6)
            omega = np.where(
                turn, np.sign(ly) * 1.2, curv * np.maximum(np.abs(v), 0.25) * np.sign(v + 1e-9)
            )
            omega = np.where(moving, np.minimum(np.maximum(omega, -OMEGA_MAX), OMEGA_MAX), 0.0)
            self.v_cmd = v
            r._actuate(v, omega, pose[:, 2])
            mujoco.mj_step(m, d, nstep=r.nstep)
            r.sim_time += r.tick
            tick += 1
            if tick % HEALTH_EVERY == 0:
                r._health()
            if d.ncon:
                self._count_contacts()
            pose = r.poses()
            z_was, z = z, pose[:, 0] + 1j * pose[:, 1]
            self.dist += np.abs(z - z_was)
            self._arrive(moving, remaining, pose, z)
        r._actuate(np.zeros(n), np.zeros(n), pose[:, 2])
        return self._result(timed_out)

    def _break_deadlocks(self, waits_for: np.ndarray, z: np.ndarray, h: np.ndarray) -> None:
        """In every cycle of robots waiting for each other, the highest index that has room
        behind it reverses for ``BACKOFF_TIME`` (or, if none has, the highest of the robots
        waiting behind the cycle); if none can, the lowest index gets the right of way for as
        long (it stops only when about to touch)."""
        r = self.r
        reach = _waits_closure(waits_for)
        cyc = reach & reach.T  # i and j wait for each other: a deadlock
        stuck = np.diag(cyc) & (self.blocked_for > 1.0) & (self.backing <= r.sim_time)
        if not stuck.any():
            return
        can_back = self._room_behind(z, h)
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
                    self.backing[j] = r.sim_time + BACKOFF_TIME
                    self.blocked_for[j] = 0.0
                    break
            else:  # nobody can reverse: the first of them drives on, stopping only at contact
                j = members[0]
                if self.blocked_for[j] > 3.0:
                    self.right_of_way[j] = r.sim_time + BACKOFF_TIME
                    self.blocked_for[j] = 0.0

    def _room_behind(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Robots that can reverse: no obstacle and no other robot just behind them."""
        grid = self.r.scenario.planner.grid
        behind = z - 0.75 * h
        room = grid.clearance_at(np.column_stack([behind.real, behind.imag])) > AMR_HALF[1] + 0.05
        rel = (z[None, :] - z[:, None]) * np.conj(h)[:, None]
        near_rear = (rel.real < -0.2) & (rel.real > -1.5) & (np.abs(rel.imag) < CORRIDOR_HALF_WIDTH)
        return room & ~near_rear.any(axis=1)

    def _queue(self, moving: np.ndarray, remaining: np.ndarray) -> np.ndarray | None:
        """Join FIFO queues near shared stations and grant docks; return each robot's hold
        distance before its path's end (-1: go on), or None when nobody has to hold."""
        waiting = moving & self.needs_dock & (remaining <= QUEUE_RADIUS)
        if not _any(waiting):
            return None
        waiting = np.flatnonzero(waiting)
        hold = np.full(self.n, -1.0)
        for k in waiting:
            st = self.target[k]
            q = self.queues[st]
            if k not in q:
                q.append(k)
                self.joined.setdefault(self.r.shared[st].name, []).append(int(k))
            if self.occupant[st] == -1 and q[0] == k:
                self.occupant[st] = k
                self.occupied.add(int(st))
                self.granted[k] = True
                self.needs_dock[k] = False
                continue
            ahead = q.index(k) + (self.occupant[st] >= 0)
            station = self.r.shared[st]
            hold[k] = station.radius + APPROACH_HOLD + QUEUE_SPACING * max(ahead - 1, 0)
        return hold

    def _arrive(self, moving, remaining, pose: np.ndarray, z: np.ndarray) -> None:
        """Arrivals (start dwelling), departures (next leg or done) and freed docks."""
        r = self.r
        rows = np.arange(self.n)
        close = moving & self.granted & (remaining < 0.25)
        if _any(close):
            end = self.P[rows, self.last]
            near = np.abs(z - end) < 0.25
            at_end = close & ((remaining < STOP_TOL) | (near & (np.abs(self.v_cmd) < 0.15)))
            for k in np.flatnonzero(at_end):
                stop = self.errands[k].stops[self.stop_idx[k]]
                self.phase[k] = DWELL
                self.dwell_until[k] = r.sim_time + stop.dwell
                self.order.setdefault(stop.station.name, []).append(int(k))
                st = self.target[k]
                if st >= 0 and k in self.queues[st]:
                    self.queues[st].remove(k)
                self.v_cmd[k] = 0.0
        done = (self.phase == DWELL) & (self.dwell_until <= r.sim_time)
        for k in np.flatnonzero(done) if _any(done) else ():
            self.here[k] = self._station(k)
            self.stop_idx[k] += 1
            if self.stop_idx[k] >= len(self.errands[k].stops):
                self.phase[k] = DONE
                self.travel[k] = r.sim_time - self.start_time
            else:
                self.phase[k] = DRIVE
                self._start_leg(k)
        # a dock is free again once its occupant has driven clear of it
        for st in list(self.occupied):
            k = self.occupant[st]
            station = r.shared[st]
            left = self.here[k].name == station.name and self.phase[k] != DWELL
            if self.phase[k] == DONE or (left and math.dist(pose[k, :2], station.pos) > 1.2):
                self.occupant[st] = -1
                self.occupied.discard(st)

    def _count_contacts(self) -> None:
        d, owner = self.r.data, self.r.fm.geom_owner
        g = d.contact.geom
        o1, o2 = owner[g[:, 0]], owner[g[:, 1]]
        robot_robot = (o1 >= 0) & (o2 >= 0) & (o1 != o2)
        robot_obst = ((o1 >= 0) & (o2 == -1)) | ((o2 >= 0) & (o1 == -1))
        now = set()
        for a, b in zip(o1[robot_robot].tolist(), o2[robot_robot].tolist(), strict=True):
            now.add((min(a, b), max(a, b)))
        for a, b in zip(o1[robot_obst].tolist(), o2[robot_obst].tolist(), strict=True):
            now.add((max(a, b), -1))
        first = not self.rr.any()
        for a, b in now - self.contacts:
            if b == -1:
                self.ro[a] += 1
            else:
                self.rr[a] += 1
                self.rr[b] += 1
                if first and self.r.event_callback is not None:
                    self.r.event_callback("collision", [a, b], self.r.sim_time)
                    first = False
        self.contacts = now

    def _result(self, timed_out: bool) -> RoundResult:
        r = self.r
        elapsed = r.sim_time - self.start_time
        cause = ""
        if timed_out:
            out = np.flatnonzero(self.phase != DONE)
            self.travel[out] = elapsed
            parts = []
            for k in out:
                st = self._station(k)
                what = "dwelling at" if self.phase[k] == DWELL else "driving to"
                q = self.target[k]
                if q >= 0 and k in self.queues[q] and not self.granted[k]:
                    what = f"queued (position {self.queues[q].index(k) + 1}) for"
                elif self.blocked_for[k] > 0:
                    what = f"blocked for {self.blocked_for[k]:.0f} s on the way to"
                parts.append(f"amr_{k} {what} {st.name}")
            cause = f"round timed out after {r.timeout:.0f} s: " + "; ".join(parts)
        return RoundResult(
            travel_time=self.travel,
            distance=self.dist,
            wait_time=self.wait,
            robot_contacts=self.rr,
            obstacle_contacts=self.ro,
            timed_out=self.phase != DONE,
            sim_time=elapsed,
            steps=int(round(elapsed / r.model.opt.timestep)),
            timeout_cause=cause,
            stop_order=self.order,
            queue_order=self.joined,
        )

"""Physics rounds: drive every AMR through its errand in MuJoCo and measure the trip.

:class:`PhysicsRunner` owns the compiled model (:mod:`factory3d.rounds.compose`), the drive model
(:mod:`factory3d.fleet.drives`) and the MuJoCo state: it docks the robots in their bays, hands a
round to the fleet controller (:mod:`factory3d.fleet.controller`), applies its controls, steps MuJoCo,
checks the state's health and memoises rounds (:mod:`factory3d.rounds.cache`).

The controller runs at ``control_hz``; between control ticks MuJoCo steps in C
(``mj_step(..., nstep)``), so the Python cost is paid once per tick, not once per step.

This module also re-exports the round interface (:class:`Errand`, :class:`Stop`,
:class:`RoundResult`) and the kinematics (:func:`speed_profile`, :func:`free_flow_time`,
:func:`reference_time`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from factory3d.errors import PhysicsError
from factory3d.fleet.controller import FleetRound
from factory3d.fleet.drives import drive_model
from factory3d.fleet.errand import Errand, RoundResult, Stop, has_events
from factory3d.fleet.kinematics import CRUISE, free_flow_time, reference_time, speed_profile
from factory3d.floorplan.scenario import Scenario, Station
from factory3d.numerics import kernel
from factory3d.rounds.cache import RoundCache
from factory3d.rounds.compose import FactoryModel, compose
from factory3d.rounds.keys import errand_key, model_digest

__all__ = [
    "CRUISE",
    "Errand",
    "PhysicsRunner",
    "RoundResult",
    "Stop",
    "free_flow_time",
    "reference_time",
    "speed_profile",
]

FLOOR_MARGIN = 0.5  # m beyond the floor plan's bounds at which a robot has left the floor


@kernel
def _finite_on_floor(qpos, pose_idx, x0: float, y0: float, x1: float, y1: float) -> bool:
    """Whether the state has no NaN and every robot's (x, y) lies within the bounds."""
    for v in qpos:
        if not math.isfinite(v):
            return False
    for k in range(pose_idx.shape[0]):
        x, y = qpos[pose_idx[k, 0]], qpos[pose_idx[k, 1]]
        if x < x0 or x > x1 or y < y0 or y > y1:
            return False
    return True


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
        self.motion = drive_model(drive)
        self.scenario = scenario
        self.fm: FactoryModel = compose(scenario, n_amrs, drive)
        self.model = self.fm.model
        self.data = mujoco.MjData(self.model)
        self.n = self.fm.n
        self.drive = drive
        self.homes = scenario.spawns[: self.n]
        dt = self.model.opt.timestep
        control_hz = control_hz or self.motion.control_hz
        self.nstep = max(1, int(round(1.0 / (control_hz * dt))))
        self.tick = self.nstep * dt
        self.frame_interval = frame_interval
        self.control_log: list[np.ndarray] | None = None  # set to [] to record every tick's ctrl
        # event_callback(kind, robots, sim_time): "collision" at a round's first robot-robot
        # contact, "timeout" before the robots are recovered (debug images hook in here)
        self.event_callback: Callable[[str, list[int], float], None] | None = None
        self.reported: set[str] = set()  # keys of the rounds whose events were reported
        self.replay_events = False  # re-simulate a cached round with events to report them
        self.timeout = float(scenario.constants["round_timeout"])
        # exact memo of rounds (factory3d.rounds.cache); None simulates every round
        self.cache: RoundCache | None = None
        self.last_cached = False  # whether the last round came from the cache
        self.rounds_simulated = self.rounds_cached = 0  # how rounds were computed (for logs)
        self._digest: str | None = None
        self._leg_cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        a = self.fm.qpos_adr
        self._pose_idx = np.column_stack([a, a + 1, a + 2])
        self._quat_idx = np.column_stack([a + 3, a + 4, a + 5, a + 6])
        x0, y0, x1, y1 = scenario.bounds
        m = FLOOR_MARGIN
        self._floor = (x0 - m, y0 - m, x1 + m, y1 + m)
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
        for k, home in enumerate(self.homes):
            adr = self.fm.qpos_adr[k]
            self.motion.park(self.data.qpos, adr, home.pos[0], home.pos[1], home.yaw)
        mujoco.mj_forward(self.model, self.data)

    def leg(self, a: Station, b: Station) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path from station a to station b, cached: its points as ``x + iy``, their arc
        length and the speed profile."""
        key = (a.name, b.name)
        if key not in self._leg_cache:
            path = self.scenario.leg(a, b)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            self._leg_cache[key] = (path[:, 0] + 1j * path[:, 1], arc, speed_profile(path))
        return self._leg_cache[key]

    def tau_ref(self) -> float:
        """Free-flow time (s) of the reference trip; see :func:`reference_time`."""
        return reference_time(self.scenario, self.n)

    # -- state -----------------------------------------------------------------------------
    def poses(self) -> np.ndarray:
        """(N, 3) x, y, yaw of every AMR."""
        return self.motion.poses(self.data.qpos, self._pose_idx, self._quat_idx)

    def check_health(self) -> None:
        """Raise :class:`PhysicsError` on NaN state, a robot off the floor or tipped over.

        Rounds call it every ``HEALTH_EVERY`` control ticks, so a fault is reported within
        about a second of simulated time of its onset.
        """
        qpos = self.data.qpos
        if _finite_on_floor(qpos, self._pose_idx, *self._floor):
            height = self.motion.off_floor(qpos, self._pose_idx)
            up = self.motion.uprightness(qpos, self._quat_idx)
            if (height is None or not height.any()) and (
                up is None or up.min() >= self.motion.TIP_LIMIT
            ):
                return
        self._report_fault()

    def _report_fault(self) -> None:
        """Raise the :class:`PhysicsError` naming the first fault of the state."""
        qpos = self.data.qpos
        if not np.isfinite(qpos).all():
            q = qpos[self._pose_idx]
            bad = np.flatnonzero(~np.isfinite(q).all(axis=1))
            who = f"amr_{bad[0]}" if len(bad) else "the model"
            raise PhysicsError(f"NaN in the simulation state of {who} at t = {self.sim_time:.2f} s")
        x0, y0, x1, y1 = self._floor
        q = qpos[self._pose_idx]
        off = (q[:, 0] < x0) | (q[:, 0] > x1) | (q[:, 1] < y0) | (q[:, 1] > y1)
        height = self.motion.off_floor(qpos, self._pose_idx)
        if height is not None:
            off |= height
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise PhysicsError(
                f"amr_{k} left the floor at t = {self.sim_time:.2f} s "
                f"(position {np.round(q[k, :2], 2).tolist()})"
            )
        up = self.motion.uprightness(qpos, self._quat_idx)
        if up is not None and up.min() < self.motion.TIP_LIMIT:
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
        replay = rendering or self.control_log is not None  # must drive the round itself
        key = self.round_key(errands)
        # a round's events (collisions, time-outs: debug images) are reported once per
        # distinct round; a cached round's as "cached" (its cause is in the result), unless
        # replay_events asks to simulate it again for them; later occurrences are plain rounds
        callback = self.event_callback if key not in self.reported else None
        if self.cache is not None and not replay:
            hit = self.cache.get(key)
            if hit is not None and not (callback and self.replay_events and has_events(hit)):
                self.last_cached = True
                self.rounds_cached += 1
                self.sim_time = hit.sim_time
                if callback is not None and has_events(hit):
                    self.reported.add(key)
                    robots = np.flatnonzero(hit.timed_out | (hit.robot_contacts > 0)).tolist()
                    callback("cached", robots, hit.sim_time)
                return hit
        hook, self.event_callback = self.event_callback, callback
        self.rounds_simulated += 1
        try:
            result = FleetRound(self, errands).run(frame_callback)
            if result.timed_out.any():  # the fleet manager recovers the robots to their bays
                if callback is not None:
                    callback("timeout", np.flatnonzero(result.timed_out).tolist(), self.sim_time)
                self.park_all()
        finally:
            if self.event_callback is callback:  # (the hook may unhook itself meanwhile)
                self.event_callback = hook
        if callback is not None and has_events(result):
            self.reported.add(key)
        if self.cache is not None and not replay:
            self.cache.put(key, result)
        return result

    @property
    def digest(self) -> str:
        """Digest of the model, drive and controller code (:func:`~factory3d.rounds.keys.model_digest`)."""
        if self._digest is None:
            self._digest = model_digest(self.model, self.drive)
        return self._digest

    def round_key(self, errands: list[Errand]) -> str:
        """Cache key of a round under this model digest: control rate, time-out, errands."""
        return f"nstep={self.nstep};timeout={self.timeout!r};" + errand_key(errands)

    # -- what the fleet controller calls every tick ----------------------------------------
    def actuate(self, v: np.ndarray, omega: np.ndarray, yaw: np.ndarray) -> None:
        """Apply unicycle commands (forward speed, yaw rate per AMR) through the drive."""
        self.motion.actuate(self.data.ctrl, self.fm, v, omega, yaw)
        if self.control_log is not None:
            self.control_log.append(self.data.ctrl.copy())

    def step(self) -> None:
        """One control tick of physics: ``nstep`` MuJoCo steps, the clock advanced."""
        mujoco.mj_step(self.model, self.data, nstep=self.nstep)
        self.sim_time += self.tick

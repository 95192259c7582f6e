"""The two drive models of an AMR: everything that differs between them, in one object each.

* ``wheels`` -- a free-floating base on two velocity-actuated wheels and two casters; motion
  comes from real wheel-ground contact (dt = 5 ms, control at 10 Hz).
* ``planar`` -- the same body on planar joints (slide x, slide y, hinge yaw) with velocity
  actuators fed unicycle-constrained velocities; wheels and casters do not touch the floor,
  the chassis still collides with obstacles and other robots (dt = 10 ms, control at 4 Hz,
  several times cheaper).

A :class:`Drive` says how to build the robot's joints and actuators (:mod:`factory3d.rounds.compose`),
how to read a pose from and write a pose into ``qpos``, how to turn unicycle commands
``(v, omega)`` into actuator controls, and which health checks apply (:mod:`factory3d.rounds.physics`).
:func:`drive_model` is the one place a drive name is validated.
"""

from __future__ import annotations

import math

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.numerics import atan2, kernel

__all__ = ["DRIVES", "Drive", "PlanarDrive", "WheelsDrive", "drive_model"]


class Drive:
    """One drive model: its time step, control rate and how it moves an AMR in MuJoCo."""

    name: str
    timestep: float  # s, MuJoCo's physics step
    control_hz: float  # default control rate of the fleet controller
    wheel_contacts: bool  # whether wheels and casters touch the floor
    first_actuator: str  # name of AMR k's first actuator, as a format string of k
    TIP_LIMIT = 0.8  # z of the body's z axis below which a robot has tipped over (~37 deg)

    def prepare_amr(self, amr) -> None:
        """Edit one AMR's MJCF (``dm_control.mjcf``) before it is attached to the floor plan."""

    def attach_joints(self, arena, frame, k: int) -> None:
        """Give the attachment ``frame`` of AMR ``k`` its base joints (and actuators)."""
        raise NotImplementedError

    def park(self, qpos: np.ndarray, adr: int, x: float, y: float, yaw: float) -> None:
        """Write the pose (x, y, yaw) of the AMR whose base joint starts at ``qpos[adr]``."""
        raise NotImplementedError

    def poses(self, qpos: np.ndarray, pose_idx: np.ndarray, quat_idx: np.ndarray) -> np.ndarray:
        """(N, 3) x, y, yaw of every AMR (``pose_idx``: qpos of x, y and yaw or z; ``quat_idx``:
        the qpos of a free joint's quaternion)."""
        raise NotImplementedError

    def actuate(self, ctrl: np.ndarray, fm, v: np.ndarray, omega: np.ndarray, yaw: np.ndarray):
        """Write the controls realising forward speed ``v`` and yaw rate ``omega`` (per AMR)
        into ``ctrl``; ``fm`` is the :class:`~factory3d.rounds.compose.FactoryModel`."""
        raise NotImplementedError

    def off_floor(self, qpos: np.ndarray, pose_idx: np.ndarray) -> np.ndarray | None:
        """Robots whose height says they left the floor, or None if the model keeps them on."""
        return None

    def uprightness(self, qpos: np.ndarray, quat_idx: np.ndarray) -> np.ndarray | None:
        """z of each body's z axis (1: upright), or None if the model cannot tip over."""
        return None


class PlanarDrive(Drive):
    """Planar joints (slide x, slide y, hinge yaw) driven by velocity actuators."""

    name = "planar"
    timestep = 0.01
    control_hz = 4.0
    wheel_contacts = False
    first_actuator = "amr_{k}_x"
    KV = (600.0, 600.0, 80.0)  # velocity-actuator gains of x, y, yaw

    def prepare_amr(self, amr) -> None:
        """Wheels are rigid and inert: no actuators, no wheel joints."""
        for act in amr.find_all("actuator"):
            act.remove()
        for joint in amr.find_all("joint"):
            joint.remove()

    def attach_joints(self, arena, frame, k: int) -> None:
        jx = frame.add("joint", name="x", type="slide", axis=[1, 0, 0], damping=0)
        jy = frame.add("joint", name="y", type="slide", axis=[0, 1, 0], damping=0)
        jz = frame.add("joint", name="yaw", type="hinge", axis=[0, 0, 1], damping=0)
        for j, kv in zip((jx, jy, jz), self.KV, strict=True):
            arena.actuator.add("velocity", name=f"amr_{k}_{j.name}", joint=j, kv=kv)

    def park(self, qpos, adr, x, y, yaw) -> None:
        qpos[adr : adr + 3] = [x, y, yaw]

    def poses(self, qpos, pose_idx, quat_idx) -> np.ndarray:
        return qpos[pose_idx]

    def actuate(self, ctrl, fm, v, omega, yaw) -> None:
        """World-frame base velocities of a unicycle: (v cos yaw, v sin yaw, omega)."""
        _planar_controls(ctrl, fm.ctrl_adr, v, omega, yaw)


class WheelsDrive(Drive):
    """A free joint on two velocity-actuated wheels (differential drive) and two casters."""

    name = "wheels"
    timestep = 0.005
    control_hz = 10.0
    wheel_contacts = True
    first_actuator = "amr_{k}/wheel_left"

    def attach_joints(self, arena, frame, k: int) -> None:
        frame.add("freejoint", name="base")

    def park(self, qpos, adr, x, y, yaw) -> None:
        qpos[adr : adr + 3] = [x, y, 0.0]
        qpos[adr + 3 : adr + 7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

    def poses(self, qpos, pose_idx, quat_idx) -> np.ndarray:
        w, x, y, z = qpos[quat_idx].T  # (N, 4) w, x, y, z
        yaw = atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        out = qpos[pose_idx]
        out[:, 2] = yaw
        return out

    def actuate(self, ctrl, fm, v, omega, yaw) -> None:
        """Differential drive: left/right wheel speeds from (v, omega)."""
        _wheel_controls(ctrl, fm.ctrl_adr, v, omega, fm.wheel_radius, fm.wheel_base / 2)

    def off_floor(self, qpos, pose_idx) -> np.ndarray:
        z = qpos[pose_idx[:, 0] + 2]
        return (z < -0.2) | (z > 0.5)

    def uprightness(self, qpos, quat_idx) -> np.ndarray:
        quat = qpos[quat_idx]
        return 1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)


@kernel
def _planar_controls(ctrl, adr, v, omega, yaw) -> None:
    for k in range(adr.size):
        ctrl[adr[k]] = v[k] * math.cos(yaw[k])
        ctrl[adr[k] + 1] = v[k] * math.sin(yaw[k])
        ctrl[adr[k] + 2] = omega[k]


@kernel
def _wheel_controls(ctrl, adr, v, omega, radius: float, half: float) -> None:
    for k in range(adr.size):
        ctrl[adr[k]] = (v[k] - omega[k] * half) / radius
        ctrl[adr[k] + 1] = (v[k] + omega[k] * half) / radius


DRIVES: dict[str, Drive] = {d.name: d for d in (WheelsDrive(), PlanarDrive())}
"""the drive models by name"""


def drive_model(name: str) -> Drive:
    """The :class:`Drive` called ``name``; :class:`ScenarioError` naming the choices if none."""
    try:
        return DRIVES[name]
    except (KeyError, TypeError):
        raise ScenarioError(
            f"unknown drive model {name!r}; choose one of {', '.join(DRIVES)}"
        ) from None

"""Compose the MuJoCo model: a floor plan plus N AMR copies, attached with PyMJCF.

Each AMR is ``assets/mjcf/amr.xml`` attached to the floor plan in its own namespace
(``amr_0/``, ``amr_1/``, ...), as dm_control's composer does with entities. Two drive models:

* ``wheels`` -- a free-floating base on two velocity-actuated wheels and two casters; motion
  comes from real wheel-ground contact (dt = 5 ms).
* ``planar`` -- the same body on planar joints (slide x, slide y, hinge yaw) with velocity
  actuators fed unicycle-constrained velocities; wheels and casters do not touch the floor, the
  chassis still collides with obstacles and other robots (dt = 10 ms, several times cheaper).

Collision bits after composition: floor 1; static obstacles and chassis 2; wheels and casters 1
(``wheels``) or 0 (``planar``).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from factory3d.errors import ScenarioError
from factory3d.scenario import ASSETS, Scenario

__all__ = ["DRIVES", "FactoryModel", "amr_colors", "compose"]

# drive model -> (physics timestep in s, default control rate in Hz)
DRIVES = {"wheels": (0.005, 10.0), "planar": (0.01, 4.0)}


def amr_colors(n: int) -> np.ndarray:
    """Distinct, saturated RGBA colours for n robots."""
    return np.array(
        [[*colorsys.hsv_to_rgb((0.07 + k / max(n, 1)) % 1, 0.85, 0.95), 1] for k in range(n)]
    )


@dataclass
class FactoryModel:
    """The compiled model and the indices the controller and health checks need."""

    model: mujoco.MjModel
    drive: str
    n: int
    base_body: np.ndarray  # (N,) body id of each AMR's base
    qpos_adr: np.ndarray  # (N,) first qpos of each AMR's base joint(s)
    qvel_adr: np.ndarray  # (N,) first dof
    ctrl_adr: np.ndarray  # (N,) first actuator (2 wheels, or vx, vy, wz)
    chassis_geom: np.ndarray  # (N,) chassis geom id
    geom_owner: np.ndarray  # (ngeom,) robot index, -1 static obstacle, -2 floor, -3 other
    wheel_radius: float
    wheel_base: float


def compose(scenario: Scenario, n_amrs: int | None = None, drive: str = "planar") -> FactoryModel:
    """Build and compile the factory with ``n_amrs`` robots in the ``drive`` model."""
    if drive not in DRIVES:
        raise ScenarioError(f"unknown drive model {drive!r}; choose one of {', '.join(DRIVES)}")
    n = scenario.n_amrs if n_amrs is None else n_amrs
    if not 1 <= n <= len(scenario.spawns):
        raise ScenarioError(
            f"{scenario.path}: {n} AMRs requested but the floor plan has {len(scenario.spawns)} spawn poses"
        )
    arena = mjcf.from_path(str(scenario.path))
    arena.option.timestep = DRIVES[drive][0]
    arena.option.integrator = "implicitfast"
    colors = amr_colors(n)
    frames = []
    for k in range(n):
        amr = mjcf.from_path(str(ASSETS / "amr.xml"))
        amr.model = f"amr_{k}"
        amr.find("geom", "chassis").rgba = colors[k]
        if drive == "planar":  # wheels are rigid and inert: no actuators, no wheel joints
            for act in amr.find_all("actuator"):
                act.remove()
            for joint in amr.find_all("joint"):
                joint.remove()
        frame = arena.attach(amr)
        if drive == "wheels":
            frame.add("freejoint", name="base")
        else:
            jx = frame.add("joint", name="x", type="slide", axis=[1, 0, 0], damping=0)
            jy = frame.add("joint", name="y", type="slide", axis=[0, 1, 0], damping=0)
            jz = frame.add("joint", name="yaw", type="hinge", axis=[0, 0, 1], damping=0)
            for j, kv in ((jx, 600.0), (jy, 600.0), (jz, 80.0)):
                arena.actuator.add("velocity", name=f"amr_{k}_{j.name}", joint=j, kv=kv)
        frames.append(frame)
    model = mujoco.MjModel.from_xml_string(arena.to_xml_string(), arena.get_assets())
    # a NaN must reach the health check (and be reported), not be silently reset by MuJoCo
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return _index(model, scenario, n, drive)


def _index(model: mujoco.MjModel, scenario: Scenario, n: int, drive: str) -> FactoryModel:
    T = mujoco.mjtGeom
    owner = np.full(model.ngeom, -3, dtype=np.int32)
    static = set(scenario.obstacle_names)
    base, qadr, vadr, cadr, chassis = [], [], [], [], []
    for k in range(n):
        prefix = f"amr_{k}/"
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prefix)
        base.append(body)
        jnt = model.body_jntadr[body]
        qadr.append(model.jnt_qposadr[jnt])
        vadr.append(model.jnt_dofadr[jnt])
        chassis.append(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, prefix + "chassis"))
        name = prefix + "wheel_left" if drive == "wheels" else f"amr_{k}_x"
        cadr.append(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name))
    robot_of_body = {}
    for k, b in enumerate(base):
        for bb in range(model.nbody):
            p = bb
            while p and p != b:
                p = model.body_parentid[p]
            if p == b:
                robot_of_body[bb] = k
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b in robot_of_body:
            owner[g] = robot_of_body[b]
            if g not in chassis and drive == "planar":
                model.geom_contype[g] = model.geom_conaffinity[g] = 0
        elif int(model.geom_type[g]) == int(T.mjGEOM_PLANE):
            owner[g] = -2
            model.geom_contype[g] = model.geom_conaffinity[g] = 1
        elif model.geom(g).name in static:
            owner[g] = -1
            model.geom_contype[g] = model.geom_conaffinity[g] = 2
        else:
            model.geom_contype[g] = model.geom_conaffinity[g] = 0
    for g in chassis:
        model.geom_contype[g] = model.geom_conaffinity[g] = 2
    amr = mujoco.MjModel.from_xml_path(str(ASSETS / "amr.xml"))

    def numeric(name):
        i = mujoco.mj_name2id(amr, mujoco.mjtObj.mjOBJ_NUMERIC, name)
        return float(amr.numeric_data[amr.numeric_adr[i]])

    return FactoryModel(
        model=model,
        drive=drive,
        n=n,
        base_body=np.array(base),
        qpos_adr=np.array(qadr),
        qvel_adr=np.array(vadr),
        ctrl_adr=np.array(cadr),
        chassis_geom=np.array(chassis),
        geom_owner=owner,
        wheel_radius=numeric("wheel_radius"),
        wheel_base=numeric("wheel_base"),
    )

"""Compose the MuJoCo model: a floor plan plus N AMR copies, attached with PyMJCF.

Each AMR is ``assets/mjcf/amr.xml`` attached to the floor plan in its own namespace
(``amr_0/``, ``amr_1/``, ...), as dm_control's composer does with entities. The drive model
(:mod:`factory3d.fleet.drives`: ``wheels`` or ``planar``) sets the time step and gives each copy its
base joints and actuators.

Collision bits after composition: floor 1; static obstacles and chassis 2; wheels and casters 1
(``wheels``) or 0 (``planar``).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from factory3d.errors import ScenarioError
from factory3d.fleet.drives import Drive, drive_model
from factory3d.floorplan.scenario import ASSETS, Scenario
from factory3d.palette import amr_colors

__all__ = ["FactoryModel", "compose"]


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
    motion = drive_model(drive)
    n = scenario.n_amrs if n_amrs is None else n_amrs
    if not 1 <= n <= len(scenario.spawns):
        raise ScenarioError(
            f"{scenario.path}: {n} AMRs requested but the floor plan has {len(scenario.spawns)} spawn poses"
        )
    arena = mjcf.from_path(str(scenario.path))
    arena.option.timestep = motion.timestep
    arena.option.integrator = "implicitfast"
    colors = amr_colors(n)
    for k in range(n):
        amr = mjcf.from_path(str(ASSETS / "amr.xml"))
        amr.model = f"amr_{k}"
        amr.find("geom", "chassis").rgba = colors[k]
        motion.prepare_amr(amr)
        frame = arena.attach(amr)
        motion.attach_joints(arena, frame, k)
    model = mujoco.MjModel.from_xml_string(arena.to_xml_string(), arena.get_assets())
    # a NaN must reach the health check (and be reported), not be silently reset by MuJoCo
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return _index(model, scenario, n, motion)


def _index(model: mujoco.MjModel, scenario: Scenario, n: int, motion: Drive) -> FactoryModel:
    """Index the compiled model (bodies, joints, actuators, geom owners) and set the
    collision bits of the module docstring."""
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
        name = motion.first_actuator.format(k=k)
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
            if g not in chassis and not motion.wheel_contacts:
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
        drive=motion.name,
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

"""Reading a floor plan from MJCF: stations from ``<site>``, constants and capacities from
``<custom><numeric>``, the floor from the plane geom, static obstacles' footprints from the
collidable geoms that do not move (convention: :mod:`factory3d.floorplan.scenario`, docs/scenarios.md).

Every problem raises :class:`ScenarioError` naming the file and element.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.floorplan.planner import Footprint
from factory3d.floorplan.stations import CONSTANTS, MAX_EXTENT, STATION_KINDS, Station
from factory3d.numerics import place, unit

__all__ = ["capacity", "check_n_amrs", "parse_mjcf", "read_constants"]


@contextmanager
def _mujoco_warnings():
    """Collect MuJoCo's warnings instead of letting them reach the user (absl or stdout).

    A bad floor plan is refused in one line; its ``XML contains a 'NaN'`` warnings, one per
    value, would otherwise print before it. The previous handler is restored afterwards.
    """
    import mujoco

    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: messages.append(str(msg)))
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(previous)


def parse_mjcf(path: Path, n_amrs: int | None) -> dict:
    """The fields of the :class:`~factory3d.floorplan.scenario.Scenario` at ``path``
    (``n_amrs`` overrides its constant); the geometry is checked by
    :func:`~factory3d.floorplan.checks.validate_geometry` once it is built."""
    model, data = _load(path)
    where = str(path)
    constants, capacities = _constants(model, where)
    floor_bounds = _floor(model, data, where)
    footprints, names = _footprints(model, data, where)
    stations = _stations(model, data, where, constants, capacities)
    spawns = sorted(stations["spawn"], key=lambda s: _spawn_key(s.name))
    check_n_amrs(constants, n_amrs, len(spawns), where)
    for kind in ("pickup", "qc", "defect"):
        if len(stations[kind]) > 1:
            raise ScenarioError(f"{where}: more than one <site name='{kind}'>")
    return dict(
        path=path,
        name=path.stem,
        pickup=stations["pickup"][0],
        warehouses=stations["warehouse"],
        qc=stations["qc"][0],
        defect=stations["defect"][0],
        spawns=spawns,
        constants=constants,
        bounds=floor_bounds,
        footprints=footprints,
        obstacle_names=names,
    )


def check_n_amrs(constants: dict, n_amrs: int | None, n_spawns: int, where: str) -> None:
    """Apply the ``n_amrs`` override to ``constants``; one line if it is out of range or more
    than the floor plan's ``n_spawns`` spawn poses."""
    if n_amrs is not None:
        lo, hi = CONSTANTS["n_amrs"][1:3]
        if not (isinstance(n_amrs, int | np.integer) and lo <= n_amrs <= hi):
            raise ScenarioError(
                f"{where}: n_amrs must be an integer in [{lo:g}, {hi:g}], got {n_amrs!r}"
            )
        constants["n_amrs"] = int(n_amrs)
    if constants["n_amrs"] > n_spawns:
        raise ScenarioError(
            f"{where}: n_amrs = {int(constants['n_amrs'])} but the floor plan has only "
            f"{n_spawns} <site name='spawn:k'> poses"
        )


def _load(path: Path):
    """The compiled MuJoCo model and its kinematics, or a one-line error."""
    import mujoco

    if not path.is_file():
        raise ScenarioError(f"{path}: floor plan file not found")
    try:
        ET.parse(path)
    except ET.ParseError as exc:
        raise ScenarioError(f"{path}: malformed XML: {exc}") from None
    with _mujoco_warnings() as warned:
        try:
            model = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as exc:
            msg = " ".join(str(exc).split())
            raise ScenarioError(f"{path}: invalid MJCF: {msg}") from None
    nan = [w for w in warned if "NaN" in w]
    if nan:
        raise ScenarioError(f"{path}: invalid MJCF: {' '.join(nan[0].split())}")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return model, data


def _stations(model, data, where: str, constants: dict, capacities: dict) -> dict:
    """Every static station ``<site>`` by kind; ``capacities`` is emptied as warehouses use it."""
    stations: dict[str, list[Station]] = {k: [] for k in STATION_KINDS}
    seen: set[str] = set()
    for i in range(model.nsite):
        if model.site_bodyid[i] != 0 and model.body_jntnum[model.site_bodyid[i]]:
            continue
        full = model.site(i).name
        kind, _, label = full.partition(":")
        if ":" in full and kind not in ("warehouse", "spawn"):
            raise ScenarioError(
                f"{where}: <site name='{full}'>: unknown station kind {kind!r} "
                "(known: pickup, warehouse:<name>, qc, defect, spawn:<k>)"
            )
        if ":" not in full and full not in ("pickup", "qc", "defect"):
            continue  # a marker site of the user's, not a station
        if ":" in full and not label:
            raise ScenarioError(f"{where}: <site name='{full}'>: missing name after {kind!r}")
        name = label if kind == "warehouse" else full
        if name in seen:
            raise ScenarioError(f"{where}: <site name='{full}'>: duplicate station name {name!r}")
        seen.add(name)
        pos = data.site_xpos[i][:2].copy()
        mat = data.site_xmat[i].reshape(3, 3)
        if not np.all(np.isfinite(pos)) or np.abs(pos).max() > MAX_EXTENT:
            raise ScenarioError(
                f"{where}: <site name='{full}'>: position is not finite or too large"
            )
        yaw = math.atan2(mat[1, 0], mat[0, 0])
        cap = capacity(label, capacities, constants, where) if kind == "warehouse" else 0.0
        stations[kind].append(Station(name, kind, pos, yaw, float(model.site_size[i][0]), cap))
    if capacities:
        extra = next(iter(capacities))
        raise ScenarioError(
            f"{where}: <numeric name='capacity:{extra}'>: no <site name='warehouse:{extra}'>"
        )
    for kind, (what, example) in STATION_KINDS.items():
        if not stations[kind]:
            raise ScenarioError(f"{where}: missing station: no <site name='{example}'> ({what})")
    return stations


def capacity(label: str, capacities: dict, constants: dict, where: str) -> float:
    """Warehouse ``label``'s capacity (its ``capacity:<label>`` numeric, else the default),
    taken out of ``capacities``."""
    cap = capacities.pop(label, constants["warehouse_capacity"])
    if not (math.isfinite(cap) and cap > 0):
        raise ScenarioError(
            f"{where}: <numeric name='capacity:{label}'>: capacity must be positive, got {cap}"
        )
    return cap


def _spawn_key(name: str):
    label = name.partition(":")[2]
    return (0, int(label), "") if label.isdigit() else (1, 0, label)


def _constants(model, where: str) -> tuple[dict[str, float], dict[str, float]]:
    items = []
    for i in range(model.nnumeric):
        adr, size = model.numeric_adr[i], model.numeric_size[i]
        items.append(
            (model.numeric(i).name, [float(v) for v in model.numeric_data[adr : adr + size]])
        )
    return read_constants(items, where)


def read_constants(items, where: str) -> tuple[dict[str, float], dict[str, float]]:
    """The scenario constants (defaults where absent) and the warehouse capacities of a floor
    plan's ``<numeric name=... data=...>`` elements, given as ``(name, values)`` pairs; an
    unknown name or a value out of range raises :class:`ScenarioError` naming the element."""
    constants = {k: float(v[0]) for k, v in CONSTANTS.items()}
    capacities: dict[str, float] = {}
    for name, values in items:
        if name.startswith("capacity:"):
            capacities[name.partition(":")[2]] = float(values[0]) if values else float("nan")
            continue
        if name not in CONSTANTS:
            raise ScenarioError(
                f"{where}: <numeric name='{name}'>: unknown scenario constant "
                f"(known: capacity:<warehouse>, {', '.join(CONSTANTS)})"
            )
        _, lo, hi, integer, _ = CONSTANTS[name]
        v = float(values[0]) if values else float("nan")
        if not (math.isfinite(v) and lo <= v <= hi) or (integer and v != int(v)):
            kind = "an integer" if integer else "a number"
            raise ScenarioError(
                f"{where}: <numeric name='{name}'>: must be {kind} in [{lo:g}, {hi:g}], got {v:g}"
            )
        constants[name] = v
    return constants, capacities


def _floor(model, data, where: str) -> tuple[float, float, float, float]:
    import mujoco

    planes = [i for i in range(model.ngeom) if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_PLANE]
    if not planes:
        raise ScenarioError(f"{where}: no floor: add a <geom type='plane'> with a finite size")
    i = planes[0]
    sx, sy = model.geom_size[i][:2]
    cx, cy = data.geom_xpos[i][:2]
    if not (0 < sx < MAX_EXTENT and 0 < sy < MAX_EXTENT):
        raise ScenarioError(
            f"{where}: <geom name='{model.geom(i).name}'>: the floor plane needs a finite size "
            f"in (0, {MAX_EXTENT:g}) m, got {sx:g} x {sy:g}"
        )
    return (cx - sx, cy - sy, cx + sx, cy + sy)


def _footprints(model, data, where: str) -> tuple[list[Footprint], list[str]]:
    """Footprints of the static, collidable geoms that reach the AMRs' height band."""
    import mujoco
    import trimesh

    T = mujoco.mjtGeom
    out, names = [], []
    for i in range(model.ngeom):
        body = model.geom_bodyid[i]
        if model.geom_type[i] == T.mjGEOM_PLANE:
            continue
        if model.geom_contype[i] == 0 and model.geom_conaffinity[i] == 0:
            continue  # decorative
        if body != 0 and _moves(model, body):
            continue
        name = model.geom(i).name or f"geom#{i}"
        size = model.geom_size[i]
        pos, mat = data.geom_xpos[i], data.geom_xmat[i].reshape(3, 3)
        if not (np.all(np.isfinite(size)) and np.all(np.isfinite(pos))):
            raise ScenarioError(f"{where}: <geom name='{name}'>: size or position is not finite")
        if np.abs(size).max() > MAX_EXTENT or np.abs(pos).max() > MAX_EXTENT:
            raise ScenarioError(
                f"{where}: <geom name='{name}'>: size or position beyond {MAX_EXTENT:g} m"
            )
        gtype = int(model.geom_type[i])
        if gtype == T.mjGEOM_MESH:  # footprint: the trimesh convex hull, projected
            mid = model.geom_dataid[i]
            va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
            mesh = trimesh.Trimesh(model.mesh_vert[va : va + vn], model.mesh_face[fa : fa + fn])
            verts = place(np.asarray(mesh.convex_hull.vertices), mat, pos)
        else:
            verts = place(_primitive_corners(gtype, size), mat, pos)
        if verts[:, 2].min() > 0.45 or verts[:, 2].max() < 0.0:
            continue  # above or below the AMRs
        vertical = abs(mat[2, 2]) > 0.999
        round_ = (int(T.mjGEOM_SPHERE), int(T.mjGEOM_CYLINDER), int(T.mjGEOM_CAPSULE))
        if gtype in round_ and vertical:
            out.append(Footprint(name, center=pos[:2].copy(), radius=float(size[0])))
        else:
            out.append(Footprint(name, polygon=_hull2d(verts[:, :2])))
        names.append(name)
    return out, names


def _moves(model, body: int) -> bool:
    while body:
        if model.body_jntnum[body]:
            return True
        body = model.body_parentid[body]
    return False


def _primitive_corners(gtype, size) -> np.ndarray:
    """Points whose convex hull bounds the primitive (local frame)."""
    import mujoco

    T = mujoco.mjtGeom
    gtype = int(gtype)
    if gtype == T.mjGEOM_BOX:
        sx, sy, sz = size
    elif gtype in (int(T.mjGEOM_CYLINDER), int(T.mjGEOM_CAPSULE)):
        r, h = size[0], size[1] + (size[0] if gtype == int(T.mjGEOM_CAPSULE) else 0)
        ring = unit(np.linspace(0, 2 * math.pi, 24, endpoint=False))
        ring = np.column_stack([r * ring.real, r * ring.imag])
        return np.vstack([np.column_stack([ring, np.full(24, z)]) for z in (-h, h)])
    elif gtype == T.mjGEOM_ELLIPSOID:
        sx, sy, sz = size
        ring = unit(np.linspace(0, 2 * math.pi, 24, endpoint=False))
        ring = np.column_stack([sx * ring.real, sy * ring.imag])
        return np.vstack([np.column_stack([ring, np.full(24, z)]) for z in (-sz, 0, sz)])
    else:  # sphere
        sx = sy = sz = size[0]
    return np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], float)


def _hull2d(pts: np.ndarray) -> np.ndarray:
    """2D convex hull (monotone chain) of (k, 2) points, counter-clockwise."""
    p = np.unique(np.round(pts, 9), axis=0)
    if len(p) < 3:
        return p

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for q in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    for q in p[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])

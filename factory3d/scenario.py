"""Factory scenarios authored as MJCF floor plans (convention: docs/scenarios.md).

A floor plan is an ordinary MuJoCo MJCF file. Stations are ``<site>`` elements, named:

* ``pickup`` -- the pick-up dock where process output is loaded (exactly one);
* ``warehouse:<name>`` -- an unloading dock of warehouse ``<name>`` (one or more);
* ``qc`` -- the quality-control bay; ``defect`` -- the defect collection point (one each);
* ``spawn:<k>`` -- AMR spawn/parking poses, which are also the pick-up dock's loading bays.

A station's x axis (its orientation) is its drive-through direction: AMRs enter from behind
and leave ahead. Static obstacles are the collidable geoms that do not move (world-body geoms
or geoms of joint-less bodies), except the floor plane. Scenario constants and per-warehouse
capacities are ``<numeric>`` fields of ``<custom>``: ``capacity:<name>`` and the keys of
:data:`CONSTANTS`. Every problem raises :class:`ScenarioError` naming the file and element.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factory3d.errors import ScenarioError
from factory3d.planner import Footprint, OccupancyGrid, RoutePlanner

__all__ = ["ASSETS", "AMR_RADIUS", "CONSTANTS", "Scenario", "Station", "builtin_path"]

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "mjcf"
BUILTIN: dict[str, str] = {"lcd_factory": "lcd_factory.xml", "lcd_factory_xl": "lcd_factory_xl.xml"}
AMR_HALF = (0.45, 0.3)
AMR_RADIUS = math.hypot(*AMR_HALF)  # circumscribed radius of the 0.9 m x 0.6 m footprint
APPROACH = 1.3  # m, straight drive-through segment before and after a station
KEEPOUT = AMR_HALF[1] + AMR_RADIUS + 0.12  # m, a docked AMR's half-width, a passing one, margin
MAX_EXTENT = 1000.0  # m, larger sizes are rejected as nonsense

# key: (default, minimum, maximum, integer?, description)
CONSTANTS: dict[str, tuple[float, float, float, bool, str]] = {
    "n_amrs": (6, 1, 256, True, "AMRs in the factory (at most the number of spawn poses)"),
    "warehouse_capacity": (2000, 1e-9, 1e9, False, "default warehouse capacity c^W_max, kg"),
    "amr_capacity": (500, 1e-9, 1e9, False, "AMR load capacity c^A_max, kg"),
    "lcd_weight": (6, 1e-9, 1e6, False, "weight of one LCD panel, kg"),
    "b_max": (200, 0, 1e9, False, "b_max of the intake b ~ U(0, w_load b_max), kg per round"),
    "w_load": (1, 0, 1e3, False, "w_load of the intake b ~ U(0, w_load b_max)"),
    "outflow_mean": (300, 0, 1e9, False, "mean warehouse outflow to downstream, kg per round"),
    "outflow_std": (50, 0, 1e9, False, "std of the warehouse outflow (normal, clipped at 0)"),
    "tau_qual": (3, 0, 1e3, False, "tau_qual, delay of a quality-control request, rounds"),
    "round_minutes": (1, 1e-9, 1e6, False, "minutes of processing time per round"),
    "episode_rounds": (30, 1, 1e6, True, "rounds (decision steps) per episode"),
    "dwell_dock": (3, 0, 600, False, "seconds an AMR stops at a warehouse dock or bay"),
    "dwell_qc": (4, 0, 600, False, "seconds an AMR stops at the QC bay and defect point"),
    "round_timeout": (600, 1, 1e6, False, "simulated seconds before a round times out"),
}


@dataclass(frozen=True)
class Station:
    """A place AMRs stop at: position, drive-through heading, kind and (warehouses) capacity."""

    name: str
    kind: str  # pickup | warehouse | qc | defect | spawn
    pos: np.ndarray
    yaw: float
    radius: float
    capacity: float = 0.0

    @property
    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.yaw), math.sin(self.yaw)])

    @property
    def entry(self) -> np.ndarray:
        """Where the straight drive-in to the station begins (behind it)."""
        return self.pos - APPROACH * self.direction

    @property
    def exit(self) -> np.ndarray:
        """Where the straight drive-out of the station ends (ahead of it)."""
        return self.pos + APPROACH * self.direction


@dataclass
class Scenario:
    """A validated floor plan: stations, obstacles, constants and the route planner."""

    path: Path
    name: str
    pickup: Station
    warehouses: list[Station]
    qc: Station
    defect: Station
    spawns: list[Station]
    constants: dict[str, float]
    bounds: tuple[float, float, float, float]
    footprints: list[Footprint]
    obstacle_names: list[str] = field(default_factory=list)
    _planner: RoutePlanner | None = field(default=None, repr=False)

    # -- loading ------------------------------------------------------------------------------
    @classmethod
    def from_mjcf(cls, path: str | Path, n_amrs: int | None = None, validate: bool = True):
        """Parse and validate a floor plan; ``n_amrs`` overrides the file's ``n_amrs``."""
        return _parse(Path(path), n_amrs, validate)

    @classmethod
    def builtin(cls, name: str = "lcd_factory", **kw) -> Scenario:
        return cls.from_mjcf(builtin_path(name), **kw)

    # -- derived ------------------------------------------------------------------------------
    @property
    def n_amrs(self) -> int:
        return int(self.constants["n_amrs"])

    @property
    def n_warehouses(self) -> int:
        return len(self.warehouses)

    @property
    def stations(self) -> list[Station]:
        return [self.pickup, *self.warehouses, self.qc, self.defect, *self.spawns]

    @property
    def planner(self) -> RoutePlanner:
        if self._planner is None:
            grid = OccupancyGrid(self.bounds, self.footprints, AMR_RADIUS)
            keepout = [
                (st.pos - 0.2 * st.direction, st.pos + 0.2 * st.direction, KEEPOUT)
                for st in self.stations
                if st.kind != "pickup"
            ]
            self._planner = RoutePlanner(grid, keepout=keepout)
        return self._planner

    def leg(self, a: Station | np.ndarray, b: Station) -> np.ndarray:
        """Drivable path from station ``a`` (leaving ahead) into station ``b`` (entering behind)."""
        start = [a.pos, a.exit] if isinstance(a, Station) else [np.asarray(a)]
        mid = self.planner.route(start[-1], b.entry)
        if mid is None:
            where = a.name if isinstance(a, Station) else f"point {np.round(a, 2).tolist()}"
            raise ScenarioError(f"{self.path}: no drivable path from {where} to station {b.name!r}")
        pts = np.vstack([start[:-1], mid, [b.pos]]) if len(start) > 1 else np.vstack([mid, [b.pos]])
        return self._round_corners(_densify(pts, self.planner.spacing))

    def _round_corners(
        self, pts: np.ndarray, window: int = 15, keep_start: float = 0.5, keep_end: float = 1.1
    ) -> np.ndarray:
        """Moving-average corner rounding, keeping the straight station segments at both ends
        (the drive-in whole, so AMRs dock aligned) and every point that would lose clearance."""
        if len(pts) < window + 2:
            return pts
        half = window // 2
        padded = np.pad(pts, ((half, half), (0, 0)), mode="edge")
        kernel = np.ones(window) / window
        smooth = np.column_stack([np.convolve(padded[:, i], kernel, "valid") for i in (0, 1)])
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        fixed = (s < keep_start) | (s > s[-1] - keep_end)
        grid = self.planner.grid
        fixed |= grid.clearance_at(smooth) <= grid.inflation
        return np.where(fixed[:, None], pts, smooth)

    def summary(self) -> dict:
        return {
            "file": str(self.path),
            "stations": {s.name: [round(float(v), 2) for v in s.pos] for s in self.stations},
            "capacities": {w.name: w.capacity for w in self.warehouses},
            "n_amrs": self.n_amrs,
            "spawn_poses": len(self.spawns),
            "obstacles": len(self.footprints),
            "floor": [round(b, 2) for b in self.bounds],
        }


def builtin_path(name: str) -> Path:
    """Path of a built-in floor plan by name."""
    if name not in BUILTIN:
        raise ScenarioError(f"unknown scenario {name!r}; built-in: {', '.join(BUILTIN)}")
    return ASSETS / BUILTIN[name]


def _densify(pts: np.ndarray, spacing: float) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    pts = pts[keep]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    q = np.union1d(np.linspace(0, s[-1], n), s)
    return np.column_stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])


# ------------------------------------------------------------------------------------------------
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


def _parse(path: Path, n_amrs: int | None, validate: bool) -> Scenario:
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
    where = str(path)

    constants, capacities = _constants(model, where)
    floor_bounds = _floor(model, data, where)
    footprints, names = _footprints(model, data, where)

    stations: dict[str, list[Station]] = {
        k: [] for k in ("pickup", "warehouse", "qc", "defect", "spawn")
    }
    seen: set[str] = set()
    for i in range(model.nsite):
        site = model.site(i)
        if model.site_bodyid[i] != 0 and model.body_jntnum[model.site_bodyid[i]]:
            continue
        full = site.name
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
        cap = 0.0
        if kind == "warehouse":
            cap = capacities.pop(label, constants["warehouse_capacity"])
            if not (math.isfinite(cap) and cap > 0):
                raise ScenarioError(
                    f"{where}: <numeric name='capacity:{label}'>: capacity must be positive, got {cap}"
                )
        stations[kind].append(Station(name, kind, pos, yaw, float(model.site_size[i][0]), cap))
    if capacities:
        extra = next(iter(capacities))
        raise ScenarioError(
            f"{where}: <numeric name='capacity:{extra}'>: no <site name='warehouse:{extra}'>"
        )
    for kind, what in (
        ("pickup", "pick-up dock"),
        ("warehouse", "warehouse dock"),
        ("qc", "quality-control bay"),
        ("defect", "defect collection point"),
        ("spawn", "AMR spawn pose"),
    ):
        if not stations[kind]:
            example = {"warehouse": "warehouse:W1", "spawn": "spawn:0"}.get(kind, kind)
            raise ScenarioError(f"{where}: missing station: no <site name='{example}'> ({what})")
    spawns = sorted(stations["spawn"], key=lambda s: _spawn_key(s.name))
    if n_amrs is not None:
        lo, hi = CONSTANTS["n_amrs"][1:3]
        if not (isinstance(n_amrs, int | np.integer) and lo <= n_amrs <= hi):
            raise ScenarioError(
                f"{where}: n_amrs must be an integer in [{lo:g}, {hi:g}], got {n_amrs!r}"
            )
        constants["n_amrs"] = int(n_amrs)
    if constants["n_amrs"] > len(spawns):
        raise ScenarioError(
            f"{where}: n_amrs = {int(constants['n_amrs'])} but the floor plan has only "
            f"{len(spawns)} <site name='spawn:k'> poses"
        )
    scenario = Scenario(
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
    for kind in ("pickup", "qc", "defect"):
        if len(stations[kind]) > 1:
            raise ScenarioError(f"{where}: more than one <site name='{kind}'>")
    if validate:
        _validate_geometry(scenario, where)
    return scenario


def _spawn_key(name: str):
    label = name.partition(":")[2]
    return (0, int(label), "") if label.isdigit() else (1, 0, label)


def _constants(model, where: str) -> tuple[dict[str, float], dict[str, float]]:
    constants = {k: float(v[0]) for k, v in CONSTANTS.items()}
    capacities: dict[str, float] = {}
    for i in range(model.nnumeric):
        name = model.numeric(i).name
        adr, size = model.numeric_adr[i], model.numeric_size[i]
        values = model.numeric_data[adr : adr + size]
        if name.startswith("capacity:"):
            capacities[name.partition(":")[2]] = float(values[0]) if size else float("nan")
            continue
        if name not in CONSTANTS:
            raise ScenarioError(
                f"{where}: <numeric name='{name}'>: unknown scenario constant "
                f"(known: capacity:<warehouse>, {', '.join(CONSTANTS)})"
            )
        _, lo, hi, integer, _ = CONSTANTS[name]
        v = float(values[0]) if size else float("nan")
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
            verts = np.asarray(mesh.convex_hull.vertices) @ mat.T + pos
        else:
            verts = _primitive_corners(gtype, size) @ mat.T + pos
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
        ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        ring = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        return np.vstack([np.column_stack([ring, np.full(24, z)]) for z in (-h, h)])
    elif gtype == T.mjGEOM_ELLIPSOID:
        sx, sy, sz = size
        ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        ring = np.column_stack([sx * np.cos(ang), sy * np.sin(ang)])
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


def _validate_geometry(s: Scenario, where: str) -> None:
    planner = s.planner
    grid = planner.grid
    tag = {"warehouse": "warehouse:"}
    for st in s.stations:
        label = f"<site name='{tag.get(st.kind, '')}{st.name}'>"
        for what, p in (("position", st.pos), ("entry", st.entry), ("exit", st.exit)):
            if not grid.inside(p):
                raise ScenarioError(
                    f"{where}: {label}: {what} {np.round(p, 2).tolist()} is off the floor"
                )
        checks = [("position", st.pos)]
        if st.kind != "pickup":
            checks += [("entry", st.entry), ("exit", st.exit)]
        for what, p in checks:
            if grid.clearance_at(np.asarray([p]))[0] <= grid.inflation:
                raise ScenarioError(
                    f"{where}: {label}: station {what} {np.round(p, 2).tolist()} is inside or "
                    f"touching {grid.blocker(p)} (an AMR needs {grid.inflation:.2f} m clearance)"
                )
        if st.kind != "pickup" and not grid.segment_clear(st.entry, st.exit, grid.inflation + 1e-9):
            raise ScenarioError(
                f"{where}: {label}: the drive-through lane along the site's x axis is blocked "
                f"near {grid.blocker(st.pos)}"
            )
    for a_i, a in enumerate(s.spawns):
        for b in s.spawns[a_i + 1 :]:
            d = float(np.linalg.norm(a.pos - b.pos))
            if d < 2 * AMR_HALF[1] + 0.3:
                raise ScenarioError(
                    f"{where}: <site name='{b.name}'>: overlaps <site name='{a.name}'> "
                    f"({d:.2f} m apart; parked AMRs need {2 * AMR_HALF[1] + 0.3:.1f} m)"
                )
    origin = s.spawns[0]
    for st in s.stations:
        if st.kind == "pickup":
            continue  # its loading bays are the spawn poses, checked like every station
        if st is not origin and not planner.reachable(origin.exit, st.entry):
            label = f"<site name='{tag.get(st.kind, '')}{st.name}'>"
            raise ScenarioError(
                f"{where}: {label}: unreachable: no drivable path from {origin.name} "
                f"(aisles must be wider than {2 * grid.inflation:.2f} m)"
            )
        if not planner.reachable(st.exit, origin.entry):
            raise ScenarioError(
                f"{where}: station {st.name!r}: no drivable path back from its exit"
            )

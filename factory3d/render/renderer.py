"""Offscreen rendering of the factory: camera presets, a side panel, video frames.

One :class:`FactoryRenderer` per environment owns a MuJoCo offscreen context on the GL backend
chosen by :mod:`factory3d.render.gl` (EGL, else OSMesa). The fast default turns off shadows,
reflections and multisampling, which cost ~10x on a software renderer; ``quality="high"``
turns them on. A frame is the 3-D view beside a side panel (frames >= 320 px wide): the round,
the simulated clock, the reward so far and the scheme; one fill bar per warehouse; one row per
AMR with its colour, id, load, destination and QC request. The view itself carries no text
that could pile up when robots gather at a dock: each AMR stands on a disc of its own colour
(larger than the robot, so it reads at 640x480), carries a load bar coloured by the load's
precision and a magenta marker while it is sent to QC, and has a small numbered tag placed
where it overlaps no other tag (or none, when there is no room; the panel has every number).
Every text box drawn is recorded in :attr:`FactoryRenderer.label_boxes` (tests check that they
lie inside the frame and do not overlap). Text is drawn with Pillow.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from factory3d.errors import ScenarioError
from factory3d.palette import amr_colors
from factory3d.render.gl import require_gl
from factory3d.render.panel import PANEL_BG, PANEL_MIN_WIDTH, Panel, panel_font

__all__ = ["CAMERAS", "FactoryRenderer", "camera_names"]

CAMERAS = ("overview", "top", "follow:<n>", "dock:<station>")
QC_COLOR = np.array([0.85, 0.2, 0.85, 1.0], np.float32)


def camera_names(env) -> list[str]:
    """Every camera preset available for an environment."""
    sc = env.scenario
    return (
        ["overview", "top"]
        + [f"follow:{k}" for k in range(env.n)]
        + [f"dock:{s.name}" for s in (*sc.warehouses, sc.qc, sc.defect)]
    )


class FactoryRenderer(Panel):
    """Renders an environment's current state to RGB arrays (3-D view plus side panel)."""

    def __init__(
        self,
        env,
        width: int = 640,
        height: int = 480,
        camera: str = "overview",
        quality: str = "fast",
        panel: bool | None = None,
    ):
        require_gl()
        if quality not in ("fast", "high"):
            raise ScenarioError(f"quality must be 'fast' or 'high', got {quality!r}")
        if width < 16 or height < 16 or width > 4096 or height > 4096:
            raise ScenarioError(f"frame size must be within 16..4096 pixels, got {width}x{height}")
        self.env, self.width, self.height, self.quality = env, width, height, quality
        if panel is None:
            panel = width >= PANEL_MIN_WIDTH
        self.panel_width = max(150, round(0.3 * width)) if panel else 0
        self.view_width = width - self.panel_width
        model = env.physics.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.view_width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.quality.offsamples = 4 if quality == "high" else 0
        physics = env.physics
        if not hasattr(physics, "castshadow0"):
            physics.castshadow0 = model.light_castshadow.copy()  # the floor plan's own lights
        model.light_castshadow[:] = physics.castshadow0 if quality == "high" else 0
        self.renderer = mujoco.Renderer(model, height, self.view_width)
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 1
        self.camera = self._camera(camera)
        self.camera_name = camera
        self.colors = amr_colors(env.n)
        self.last: np.ndarray | None = None
        self.sink: Callable[[np.ndarray], None] | None = None
        self.clock_base = 0.0  # simulated seconds of the episode's finished rounds
        self.label_boxes: list[tuple[int, int, int, int, str]] = []  # (x0, y0, x1, y1, text)

    def finish_round(self, round_time: float) -> None:
        """Add a finished round's simulated seconds to the clock shown (the driver calls it
        after each ``step``; ``reset`` of the episode is noticed by itself)."""
        self.clock_base += float(round_time)

    # -- cameras -------------------------------------------------------------------------------
    def _camera(self, name: str) -> mujoco.MjvCamera:
        sc, env = self.env.scenario, self.env
        x0, y0, x1, y1 = sc.bounds
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        aspect = self.view_width / self.height
        long_x = x1 - x0 >= y1 - y0
        long, short = max(x1 - x0, y1 - y0), min(x1 - x0, y1 - y0)
        portrait = aspect < 1.2  # the view beside the panel: the hall's long side runs up it
        if name == "overview" and portrait:
            # seen from the middle of a short wall, tilted; near robots are drawn largest
            shift = long / 18
            cam.lookat[:] = [cx - shift, cy, 0.0] if long_x else [cx, cy - shift, 0.0]
            cam.azimuth = 0.0 if long_x else 90.0
            cam.distance, cam.elevation = 1.1 * max(long, short / (0.72 * aspect)), -62.0
        elif name == "overview":
            cam.lookat[:] = [cx, cy - 0.05 * (y1 - y0), 0.0]
            cam.distance, cam.azimuth, cam.elevation = 0.95 * long, 90.0, -52.0
        elif name == "top":
            fovy = math.radians(env.physics.model.vis.global_.fovy)
            along, across = (long, short) if portrait else (y1 - y0, x1 - x0)
            need = max(along / 2, across / 2 / aspect) * 1.04
            cam.lookat[:] = [cx, cy, 0.0]
            cam.azimuth = (0.0 if long_x else 90.0) if portrait else 90.0
            cam.distance, cam.elevation = need / math.tan(fovy / 2), -90.0
        elif name.startswith("follow:"):
            k = _index(name, env.n)
            cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            cam.trackbodyid = int(env.physics.fm.base_body[k])
            cam.distance, cam.azimuth, cam.elevation = 4.5, 135.0, -35.0
        elif name.startswith("dock:"):
            label = name.partition(":")[2]
            stations = {s.name: s for s in (*sc.warehouses, sc.qc, sc.defect)}
            if label not in stations:
                raise ScenarioError(
                    f"unknown dock {label!r} for camera; known: {', '.join(stations)}"
                )
            st = stations[label]
            cam.lookat[:] = [st.pos[0], st.pos[1], 0.3]
            cam.distance, cam.elevation = 7.0, -38.0
            cam.azimuth = math.degrees(st.yaw) + 180.0 - 35.0
        else:
            raise ScenarioError(f"unknown camera {name!r}; choose one of {', '.join(CAMERAS)}")
        return cam

    # -- frames --------------------------------------------------------------------------------
    def frame(self, env=None, camera: mujoco.MjvCamera | None = None) -> np.ndarray:
        """An RGB frame (height, width, 3) of the environment as it is now."""
        env = env or self.env
        snap = env.round_snapshot()
        if snap["round"] == 1:
            self.clock_base = 0.0  # a new episode
        r = self.renderer
        r.update_scene(env.physics.data, camera=camera or self.camera, scene_option=self.option)
        scn = r.scene
        if self.quality == "fast":
            scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        poses = env.physics.poses()
        self._overlay(scn, env, snap, poses)
        view = r.render()
        self.label_boxes = []
        if self.panel_width:
            pil = Image.new("RGB", (self.width, self.height), PANEL_BG)
            pil.paste(Image.fromarray(view), (0, 0))
            draw = ImageDraw.Draw(pil)
            self._tags(draw, scn, poses)
            self._panel(draw, env, snap)
            img = np.asarray(pil)
        else:
            img = view
        self.last = img
        return img

    def capture(self, env, sim_time: float) -> None:
        """Called by the physics at the frame interval: render and pass the frame on."""
        img = self.frame(env)
        if self.sink is not None:
            self.sink(img)

    def close(self) -> None:
        self.renderer.close()

    # -- 3-D overlays ----------------------------------------------------------------------------
    def _add(self, scn, kind, size, pos, rgba) -> None:
        if scn.ngeom >= scn.maxgeom:
            return
        g = scn.geoms[scn.ngeom]
        mujoco.mjv_initGeom(
            g,
            kind,
            np.asarray(size, float),
            np.asarray(pos, float),
            np.eye(3).flatten(),
            np.asarray(rgba, np.float32),
        )
        scn.ngeom += 1

    def _overlay(self, scn, env, snap: dict, poses: np.ndarray) -> None:
        T = mujoco.mjtGeom
        qc = snap["qc"]
        for k in range(env.n):
            x, y = poses[k, 0], poses[k, 1]
            disc = np.array([*self.colors[k][:3], 0.55])
            self._add(scn, T.mjGEOM_CYLINDER, [0.75, 0.75, 0.004], [x, y, 0.006], disc)
            frac = float(np.clip(snap["amr_load"][k] / snap["amr_capacity"], 0, 1))
            h = 0.05 + 0.9 * frac
            self._add(
                scn,
                T.mjGEOM_BOX,
                [0.09, 0.09, h / 2],
                [x, y, 0.45 + h / 2],
                _precision_rgba(snap["amr_precision"][k]),
            )
            if qc is not None and qc[k]:
                self._add(scn, T.mjGEOM_SPHERE, [0.2, 0, 0], [x, y, 1.55], QC_COLOR)
        for m, w in enumerate(env.scenario.warehouses):
            frac = float(np.clip(snap["warehouse_load"][m] / w.capacity, 0, 1))
            side = np.array([-math.sin(w.yaw), math.cos(w.yaw)])
            base = w.pos + 1.1 * side
            h = 0.05 + 2.4 * frac
            self._add(
                scn,
                T.mjGEOM_BOX,
                [0.18, 0.18, 1.25],
                [base[0], base[1], 1.25],
                [0.2, 0.2, 0.2, 0.25],
            )
            self._add(
                scn,
                T.mjGEOM_BOX,
                [0.16, 0.16, h / 2],
                [base[0], base[1], h / 2],
                [0.15, 0.55, 0.95, 0.95],
            )

    def _tags(self, draw, scn, poses: np.ndarray) -> None:
        """A numbered tag beside each robot, only where it overlaps no other tag."""
        font = panel_font(max(10, self.height // 40))
        pix = _project(
            scn,
            np.column_stack([poses[:, :2], np.full(len(poses), 1.0)]),
            self.view_width,
            self.height,
        )
        placed: list[tuple[int, int, int, int]] = []
        for k in np.argsort(pix[:, 1]):
            if not np.isfinite(pix[k]).all():
                continue
            text = str(k)
            l, t, r, b = draw.textbbox((0, 0), text, font=font)
            w, h = r - l + 6, b - t + 4
            for dx, dy in ((-w / 2, -h - 10), (10, -h / 2), (-w - 10, -h / 2), (-w / 2, 10)):
                x0, y0 = int(pix[k, 0] + dx), int(pix[k, 1] + dy)
                box = (x0, y0, x0 + w, y0 + h)
                inside = (
                    box[0] >= 0
                    and box[1] >= 0
                    and box[2] < self.view_width
                    and box[3] < self.height
                )
                if inside and not any(_overlap(box, o) for o in placed):
                    placed.append(box)
                    color = tuple(int(255 * c) for c in self.colors[k][:3])
                    draw.rectangle(box, fill=(20, 20, 24), outline=color)
                    draw.text((x0 + 3 - l, y0 + 2 - t), text, fill=color, font=font)
                    self.label_boxes.append((*box, text))
                    break

    def debug_image(self, env, robots: list[int], path: str | os.PathLike) -> str:
        """Save an overview frame beside a close-up of the first robot concerned (PNG)."""
        views = [self.frame(env, self._camera("overview"))]
        for k in robots[:2]:
            views.append(self.frame(env, self._camera(f"follow:{k}")))
        strip = np.concatenate(views, axis=1)
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
        tmp = f"{os.fspath(path)}.tmp.png"
        Image.fromarray(strip).save(tmp)
        os.replace(tmp, path)
        return os.fspath(path)


def _precision_rgba(prec: float) -> np.ndarray:
    """Load colour by precision: red at 0.6 and below, green at 1."""
    f = (float(prec) - 0.6) / 0.4
    return np.clip([1.0 - f, 0.35 + 0.6 * f, 0.2, 0.95], 0, 1)


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _project(scn, points: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (x right, y down) of world points in the scene's camera."""
    cams = [scn.camera[0], scn.camera[1]]
    pos = np.mean([c.pos for c in cams], axis=0)
    fwd = np.mean([c.forward for c in cams], axis=0)
    up = np.mean([c.up for c in cams], axis=0)
    right = np.cross(fwd, up)
    c = cams[0]
    rel = points - pos
    z = rel @ fwd
    xn, yn = (rel @ right) * c.frustum_near / z, (rel @ up) * c.frustum_near / z
    half_h = (c.frustum_top - c.frustum_bottom) / 2
    half_w = half_h * width / height
    px = (xn - c.frustum_center + half_w) / (2 * half_w) * width
    py = (c.frustum_top - yn) / (2 * half_h) * height
    out = np.column_stack([px, py])
    out[z <= 0] = np.nan
    return out


def _index(name: str, n: int) -> int:
    label = name.partition(":")[2]
    if not label.isdigit() or not 0 <= int(label) < n:
        raise ScenarioError(f"camera {name!r}: AMR index must be in [0, {n})")
    return int(label)

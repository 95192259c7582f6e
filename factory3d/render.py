"""Offscreen rendering of the factory: camera presets, decision overlays, video frames.

One :class:`FactoryRenderer` per environment owns a MuJoCo offscreen context on the GL backend
chosen by :mod:`factory3d.gl` (EGL, else OSMesa). The fast default turns off shadows,
reflections and multisampling, which cost ~10x on a software renderer; ``quality="high"``
turns them on. Each frame shows, beyond the scene: every AMR's id, load and errand (a label
and a load bar coloured by the load's precision, a magenta marker for a QC request), every
warehouse's fill level (a bar and a label at its dock), and a heads-up line with the round,
simulated time, reward so far and the scheme (drawn with Pillow).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from factory3d.errors import ScenarioError
from factory3d.gl import require_gl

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


class FactoryRenderer:
    """Renders an environment's current state to RGB arrays."""

    def __init__(
        self,
        env,
        width: int = 640,
        height: int = 480,
        camera: str = "overview",
        quality: str = "fast",
    ):
        require_gl()
        if quality not in ("fast", "high"):
            raise ScenarioError(f"quality must be 'fast' or 'high', got {quality!r}")
        if width < 16 or height < 16 or width > 4096 or height > 4096:
            raise ScenarioError(f"frame size must be within 16..4096 pixels, got {width}x{height}")
        self.env, self.width, self.height, self.quality = env, width, height, quality
        model = env.physics.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.quality.offsamples = 4 if quality == "high" else 0
        physics = env.physics
        if not hasattr(physics, "castshadow0"):
            physics.castshadow0 = model.light_castshadow.copy()  # the floor plan's own lights
        model.light_castshadow[:] = physics.castshadow0 if quality == "high" else 0
        self.renderer = mujoco.Renderer(model, height, width)
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 1
        self.camera = self._camera(camera)
        self.camera_name = camera
        self.last: np.ndarray | None = None
        self.sink: Callable[[np.ndarray], None] | None = None
        self._font = ImageFont.load_default(size=max(11, height // 32))

    # -- cameras -------------------------------------------------------------------------------
    def _camera(self, name: str) -> mujoco.MjvCamera:
        sc, env = self.env.scenario, self.env
        x0, y0, x1, y1 = sc.bounds
        cx, cy, ext = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        if name == "overview":
            cam.lookat[:] = [cx, cy - 0.05 * (y1 - y0), 0.0]
            cam.distance, cam.azimuth, cam.elevation = 0.95 * ext, 90.0, -52.0
        elif name == "top":
            fovy = math.radians(env.physics.model.vis.global_.fovy)
            aspect = self.width / self.height
            need = max((y1 - y0) / 2, (x1 - x0) / 2 / aspect) * 1.04
            cam.lookat[:] = [cx, cy, 0.0]
            cam.distance, cam.azimuth, cam.elevation = need / math.tan(fovy / 2), 90.0, -90.0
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
        r = self.renderer
        r.update_scene(env.physics.data, camera=camera or self.camera, scene_option=self.option)
        scn = r.scene
        if self.quality == "fast":
            scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._overlay(scn, env)
        img = r.render()
        img = self._hud(img, env)
        self.last = img
        return img

    def capture(self, env, sim_time: float) -> None:
        """Called by the physics at the frame interval: render and pass the frame on."""
        img = self.frame(env)
        if self.sink is not None:
            self.sink(img)

    def close(self) -> None:
        self.renderer.close()

    # -- overlays ------------------------------------------------------------------------------
    def _add(self, scn, kind, size, pos, rgba, label: str = "") -> None:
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
        g.label = label
        scn.ngeom += 1

    def _overlay(self, scn, env) -> None:
        T = mujoco.mjtGeom
        poses = env.physics.poses()
        cap = env.c_amr_max
        errand = getattr(env, "current_errand", None)
        for k in range(env.n):
            x, y = poses[k, 0], poses[k, 1]
            frac = float(np.clip(env.c_amr[k] / cap, 0, 1))
            prec = float(env.p_amr[k])
            color = [1.0 - (prec - 0.6) / 0.4, 0.35 + 0.6 * (prec - 0.6) / 0.4, 0.2, 0.95]
            color = np.clip(color, 0, 1)
            h = 0.05 + 0.6 * frac
            self._add(scn, T.mjGEOM_BOX, [0.06, 0.06, h / 2], [x, y, 0.45 + h / 2], color)
            label = f"{k} {env.c_amr[k]:.0f}kg"
            if errand is not None:
                dest, qc = errand
                label += f" >{env.scenario.warehouses[int(dest[k])].name}" + (
                    " QC" if qc[k] else ""
                )
                if qc[k]:
                    self._add(scn, T.mjGEOM_SPHERE, [0.12, 0, 0], [x, y, 1.25], QC_COLOR)
            self._add(scn, T.mjGEOM_SPHERE, [0.001, 0, 0], [x, y, 1.5], [1, 1, 1, 0], label)
        for m, w in enumerate(env.scenario.warehouses):
            frac = float(np.clip(env.c_wh[m] / w.capacity, 0, 1))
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
            self._add(
                scn,
                T.mjGEOM_SPHERE,
                [0.001, 0, 0],
                [base[0], base[1], 2.8],
                [1, 1, 1, 0],
                f"{w.name} {env.c_wh[m]:.0f}/{w.capacity:.0f}kg",
            )

    def _hud(self, img: np.ndarray, env) -> np.ndarray:
        pil = Image.fromarray(img)
        draw = ImageDraw.Draw(pil)
        text = (
            f"round {min(env.t + 1, env.horizon)}/{env.horizon}   t = {env.physics.sim_time:7.1f} s   "
            f"reward {env._reward_total:8.2f}   {env.scheme_name or ''}"
        )
        band = max(16, self.height // 20)
        draw.rectangle([0, 0, self.width, band], fill=(20, 20, 24))
        draw.text((6, 2), text, fill=(240, 240, 240), font=self._font)
        return np.asarray(pil)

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


def _index(name: str, n: int) -> int:
    label = name.partition(":")[2]
    if not label.isdigit() or not 0 <= int(label) < n:
        raise ScenarioError(f"camera {name!r}: AMR index must be in [0, {n})")
    return int(label)

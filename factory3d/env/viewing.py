"""Rendering and debug hooks of :class:`~factory3d.env.factory_env.FactoryEnv`: frames of rounds in
progress, debug images of collisions and time-outs, and what a viewer shows.

The renderers live in :mod:`factory3d.render` (the 3-D :class:`~factory3d.render.renderer.FactoryRenderer`,
the abstract factory's :class:`~factory3d.render.schematic.SchematicRenderer`); they read the
env through :meth:`ViewingMixin.round_snapshot` and are imported only when asked for, so an env
that never renders never loads OpenGL.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from factory3d.errors import FactoryError, ScenarioError

__all__ = ["ViewingMixin"]

log = logging.getLogger("factory3d")


class ViewingMixin:
    """``render()``, frames, debug images and viewers of a FactoryEnv."""

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._get_renderer().frame(self)

    def _physics_event(self, kind: str, robots: list[int], sim_time: float) -> None:
        if kind == "cached":  # a known round: its facts are in the result, no image
            log.warning(
                "round %d: a time-out or collision of %s, from the physics cache (no debug "
                "image; debug_replay re-simulates such rounds to draw one)",
                self.t + 1,
                ", ".join(f"amr_{k}" for k in robots),
            )
            return
        path = self._debug_image(kind, robots)
        if path:
            log.warning(
                "round %d: %s of %s at t = %.1f s; debug image %s",
                self.t + 1,
                kind,
                ", ".join(f"amr_{k}" for k in robots),
                sim_time,
                path,
            )
        # no more images (limit reached, or no GL): stop hooking in, so that rounds with
        # collisions or time-outs can come from the physics cache too
        if path is None or len(self.debug_images) >= self.config.max_debug_images:
            if path is not None:
                log.warning(
                    "%d debug images saved, the limit: later collisions and time-outs are "
                    "reported in infos only",
                    len(self.debug_images),
                )
            self.physics.event_callback = None

    def _debug_image(self, kind: str, robots: list[int]) -> str | None:
        """Save a PNG of this moment into ``debug_dir`` (None when no debug_dir or no GL)."""
        if not self.config.debug_dir:
            return None
        if len(self.debug_images) >= self.config.max_debug_images:
            return "(not saved: debug image limit reached)"
        name = f"round{self.t + 1:03d}_{kind}_t{self.physics.sim_time:07.1f}.png"
        try:
            path = self._get_renderer().debug_image(
                self, robots, Path(self.config.debug_dir) / name
            )
        except FactoryError as exc:  # no GL on this machine: say so, keep simulating
            log.warning("no debug image (%s)", exc)
            return None
        self.debug_images.append(path)
        return path

    def _frame_callback(self, sim_time: float) -> None:
        if self.render_mode == "rgb_array" and self._renderer is not None:
            self._renderer.capture(self, sim_time)

    def _get_renderer(self):
        if self._renderer is None:
            self._renderer = self.make_renderer()
        return self._renderer

    def make_renderer(
        self, width: int = 640, height: int = 480, camera: str = "overview", quality: str = "fast"
    ):
        """A renderer of this env: the 3-D :class:`~factory3d.render.renderer.FactoryRenderer`,
        or the abstract factory's :class:`~factory3d.render.schematic.SchematicRenderer` (which
        has one view: ``camera`` and ``quality`` do not apply and are refused if not default)."""
        if self.abstract:
            from factory3d.render.schematic import SchematicRenderer

            if camera != "overview":
                raise ScenarioError(
                    f"camera {camera!r}: the abstract factory has only its schematic view"
                )
            return SchematicRenderer(self, width, height)
        from factory3d.render.renderer import FactoryRenderer

        return FactoryRenderer(self, width, height, camera, quality)

    def round_snapshot(self) -> dict:
        """What a viewer shows now, as copies: the round (1-based) of the horizon, seconds
        simulated in this round, the reward so far, AMR loads, precisions and errands (None
        before the first round), warehouse loads and capacities."""
        dest, qc = self.current_errand if self.current_errand is not None else (None, None)
        return {
            "round": min(self.t + 1, self.horizon),
            "horizon": self.horizon,
            "round_time": float(self.physics.sim_time),
            "reward_total": float(self._reward_total),
            "scheme": self.scheme_name,
            "amr_load": self.c_amr.copy(),
            "amr_capacity": self.c_amr_max,
            "amr_precision": self.p_amr.copy(),
            "destination": None if dest is None else np.array(dest, int),
            "qc": None if qc is None else np.array(qc, int),
            "warehouse_load": self.c_wh.copy(),
            "warehouse_capacity": self.c_wh_max.copy(),
        }

    def set_renderer(self, renderer) -> None:
        """Draw ``render()`` and the frames of rounds in progress with ``renderer``."""
        self._renderer = renderer

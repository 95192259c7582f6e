"""A top-down schematic of the paper's abstract factory (``drive = "abstract"``): no floor plan,
no GL, no MuJoCo.

The view shows the pick-up dock on the left with one row per AMR (its colour, id and a load bar
coloured by the load's precision, red at 60 % and below, green at 100 %), the warehouses on the
right as tanks filled to their load, and this round's decision as an arrow from each AMR to its
destination warehouse, bent through the quality-control bay in the middle when the AMR asked for
QC. The side panel is the 3-D renderer's (:mod:`factory3d.render.panel`). A round has no motion
to show, so :meth:`SchematicRenderer.finish_round` passes ``round_frames`` copies of the frame
after each round to the ``sink`` (a video then shows every decision for a while).
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

from factory3d.errors import ScenarioError
from factory3d.palette import amr_colors
from factory3d.render.panel import (
    PANEL_BG,
    PANEL_DIM,
    PANEL_FG,
    PANEL_MIN_WIDTH,
    QC_RGB,
    WH_RGB,
    Panel,
    panel_font,
)

__all__ = ["SchematicRenderer"]

VIEW_BG, DOCK_RGB, LANE_RGB = (238, 240, 243), (205, 212, 222), (120, 125, 135)


class SchematicRenderer(Panel):
    """RGB frames (height, width, 3) of an abstract factory: the schematic beside the panel."""

    clock_unit = "time steps"

    def __init__(self, env, width: int = 640, height: int = 480, round_frames: int = 10):
        if width < 16 or height < 16 or width > 4096 or height > 4096:
            raise ScenarioError(f"frame size must be within 16..4096 pixels, got {width}x{height}")
        if round_frames < 1:
            raise ScenarioError(f"round_frames must be >= 1, got {round_frames}")
        self.env, self.width, self.height, self.round_frames = env, width, height, round_frames
        self.panel_width = max(150, round(0.3 * width)) if width >= PANEL_MIN_WIDTH else 0
        self.view_width = width - self.panel_width
        self.colors = amr_colors(env.n)
        self.last: np.ndarray | None = None
        self.sink = None
        self.clock_base = 0.0
        self.label_boxes: list[tuple[int, int, int, int, str]] = []

    def frame(self, env=None, camera=None) -> np.ndarray:
        env = env or self.env
        snap = env.round_snapshot()
        self.clock_base = float(env.t)  # one time step per finished round
        self.label_boxes = []
        pil = Image.new("RGB", (self.width, self.height), PANEL_BG)
        draw = ImageDraw.Draw(pil)
        self._view(draw, env, snap)
        if self.panel_width:
            self._panel(draw, env, snap)
        self.last = np.asarray(pil)
        return self.last

    def finish_round(self, round_time: float) -> None:
        """Show the decided round for ``round_frames`` frames."""
        if self.sink is not None:
            img = self.frame(self.env)
            for _ in range(self.round_frames):
                self.sink(img)

    def capture(self, env, sim_time: float) -> None:  # no motion inside a round
        pass

    def debug_image(self, env, robots: list[int], path: str | os.PathLike) -> str:
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
        tmp = f"{os.fspath(path)}.tmp.png"
        Image.fromarray(self.frame(env)).save(tmp)
        os.replace(tmp, path)
        return os.fspath(path)

    def close(self) -> None:
        pass

    # -- the schematic ------------------------------------------------------------------------
    def _view(self, draw, env, snap: dict) -> None:
        W, H, n, m = self.view_width, self.height, env.n, env.m
        draw.rectangle([0, 0, W - 1, H - 1], fill=VIEW_BG)
        text = self.panel_width > 0
        pad = max(4, H // 40)
        size = max(9, min(16, H // 32))
        font = panel_font(size)
        top = pad + (size + 6 if text else 0)
        if text:
            self._text(draw, (pad, pad), "the paper's factory (abstract)", font, LANE_RGB)
        # the pick-up dock: one row per AMR
        dock = (pad, top, int(0.3 * W), H - pad)
        draw.rectangle(dock, fill=DOCK_RGB)
        row = (dock[3] - dock[1]) / max(n, 1)
        sw = max(3, min(int(row * 0.7), dock[2] - dock[0]) - 2)
        amr_rows = []
        for k in range(n):
            y = int(dock[1] + (k + 0.5) * row)
            color = tuple(int(255 * v) for v in self.colors[k][:3])
            x = dock[0] + 3
            draw.rectangle([x, y - sw // 2, x + sw, y + sw // 2], fill=color)
            bar0, bar1 = x + sw + 3, dock[2] - 3
            fill = float(np.clip(snap["amr_load"][k] / snap["amr_capacity"], 0, 1))
            prec = float(snap["amr_precision"][k])
            draw.rectangle([bar0, y - 2, bar1, y + 2], outline=LANE_RGB)
            draw.rectangle([bar0, y - 2, bar0 + int((bar1 - bar0) * fill), y + 2], fill=_rgb(prec))
            amr_rows.append((dock[2], y))
        # the warehouses: tanks filled to their load
        x0, x1 = int(0.72 * W), W - pad
        tank = (H - top - pad) / max(m, 1)
        tanks = []
        for j in range(m):
            y0, y1 = int(top + j * tank + pad), int(top + (j + 1) * tank - pad)
            fill = float(np.clip(snap["warehouse_load"][j] / snap["warehouse_capacity"][j], 0, 1))
            draw.rectangle([x0, y0, x1, y1], outline=LANE_RGB, width=2)
            level = y1 - 2 - int((y1 - y0 - 4) * fill)
            if level < y1 - 2:
                draw.rectangle([x0 + 2, level, x1 - 2, y1 - 2], fill=WH_RGB)
            if text:
                name = env.scenario.warehouses[j].name
                self._text(
                    draw, (x0 + 4, y0 + 3), name, font, PANEL_FG if fill > 0.9 else PANEL_DIM
                )
            tanks.append((x0, (y0 + y1) // 2))
        # the QC bay between them
        qx, qy = int(0.51 * W), H // 2
        qr = max(4, min(W, H) // 22)
        draw.ellipse([qx - qr, qy - qr, qx + qr, qy + qr], outline=QC_RGB, width=2)
        if text:
            self._text(draw, (qx - qr, qy + qr + 2), "QC", font, QC_RGB)
        # this round's decisions
        dest, qc = snap["destination"], snap["qc"]
        if dest is None:
            return
        for k in range(n):
            color = tuple(int(255 * v) for v in self.colors[k][:3])
            start, end = amr_rows[k], tanks[int(dest[k])]
            points = [start, (qx, qy), end] if qc[k] else [start, end]
            draw.line(points, fill=color, width=2)
            draw.ellipse([end[0] - 4, end[1] - 4, end[0] + 4, end[1] + 4], fill=color)


def _rgb(prec: float) -> tuple[int, int, int]:
    """Load colour by precision: red at 0.6 and below, green at 1 (as the 3-D load bars)."""
    f = float(np.clip((prec - 0.6) / 0.4, 0, 1))
    return int(255 * (1 - f)), int(255 * (0.35 + 0.6 * f)), 51

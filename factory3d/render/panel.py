"""The side panel of every frame: the round, the clock, the reward and the scheme; one fill bar
per warehouse; one row per AMR with its colour, id, load, destination and QC request. Shared by
the 3-D :class:`~factory3d.render.renderer.FactoryRenderer` and the abstract factory's
:class:`~factory3d.render.schematic.SchematicRenderer`; drawn with Pillow, every text box
recorded in ``label_boxes``."""

from __future__ import annotations

import math

import numpy as np
from PIL import ImageFont

__all__ = [
    "PANEL_BG",
    "PANEL_DIM",
    "PANEL_FG",
    "PANEL_MIN_WIDTH",
    "QC_RGB",
    "WH_RGB",
    "Panel",
    "panel_font",
]

PANEL_MIN_WIDTH = 320  # frames narrower than this get no panel and no text
PANEL_BG, PANEL_FG, PANEL_DIM = (24, 26, 31), (235, 235, 235), (150, 155, 165)
QC_RGB, WH_RGB = (225, 70, 225), (40, 140, 240)


class Panel:
    """Draws the side panel; the renderer sets ``view_width``, ``panel_width``, ``height``,
    ``colors``, ``clock_base`` and ``label_boxes``."""

    clock_unit = "s"  # what a round's time is measured in (the abstract factory: time steps)

    def _text(self, draw, xy, text: str, font, fill=PANEL_FG) -> None:
        if not text:
            return
        box = tuple(int(v) for v in draw.textbbox(xy, text, font=font))
        draw.text(xy, text, fill=fill, font=font)
        self.label_boxes.append((*box, text))

    def _clock_line(self, clock: float, round_time: float) -> str:
        if self.clock_unit == "s":
            return f"clock {_clock(clock)}  (+{round_time:.0f} s)"
        return f"{clock:.0f} {self.clock_unit}"

    def _panel(self, draw, env, snap: dict) -> None:
        """Round, clock, reward; warehouse fill bars; one row per AMR."""
        x0, pw, H = self.view_width, self.panel_width, self.height
        n = env.n
        pad = max(4, pw // 40)
        big = max(11, min(18, H // 30))
        font = panel_font(big)
        y = pad
        clock = self.clock_base + snap["round_time"]
        header = [
            (f"round {snap['round']}/{snap['horizon']}", PANEL_FG),
            (self._clock_line(clock, snap["round_time"]), PANEL_FG),
            (f"reward {snap['reward_total']:.2f}", PANEL_FG),
            (snap["scheme"] or "", PANEL_DIM),
        ]
        for text, fill in header:
            self._text(draw, (x0 + pad, y), text, font, fill)
            y += big + 4
        y += pad
        bar_w = pw - 2 * pad
        for k, w in enumerate(env.scenario.warehouses):
            load, cap = snap["warehouse_load"][k], snap["warehouse_capacity"][k]
            self._text(draw, (x0 + pad, y), f"{w.name} {load:.0f}/{cap:.0f} kg", font)
            y += big + 3
            frac = float(np.clip(load / cap, 0, 1))
            draw.rectangle([x0 + pad, y, x0 + pad + bar_w, y + big // 2], outline=PANEL_DIM)
            draw.rectangle([x0 + pad, y, x0 + pad + int(bar_w * frac), y + big // 2], fill=WH_RGB)
            y += big // 2 + 6
        y += pad
        self._text(draw, (x0 + pad, y), "AMR  load   to   QC", font, PANEL_DIM)
        y += big + 4
        avail = H - y - pad
        cols = 1 if avail // max(n, 1) >= 13 else 2
        per_col = math.ceil(n / cols)
        row = max(9, min(big + 5, avail // max(per_col, 1)))
        col_w = (pw - pad) // cols
        names = [w.name for w in env.scenario.warehouses]
        widest = f"{n - 1:>2} {'999 kg' if cols == 1 else '999'} {max(names, key=len)}"
        widest += " QC" if cols == 1 else ""
        size = max(8, row - 4)
        while size > 8 and draw.textlength(widest, font=panel_font(size)) + row + 4 > col_w:
            size -= 1
        small = panel_font(size)
        dest, qc = snap["destination"], snap["qc"]
        for k in range(n):
            c, j = divmod(k, per_col)
            cx, cy = x0 + pad + c * col_w, y + j * row
            if cy + row > H:
                break
            color = tuple(int(255 * v) for v in self.colors[k][:3])
            sw = row - 5
            sent_to_qc = qc is not None and bool(qc[k])
            outline = QC_RGB if sent_to_qc and cols > 1 else None  # no room for "QC"
            draw.rectangle([cx, cy + 2, cx + sw, cy + 2 + sw], fill=color, outline=outline, width=2)
            kg = f"{snap['amr_load'][k]:5.0f} kg" if cols == 1 else f"{snap['amr_load'][k]:3.0f}"
            text = f"{k:>2} {kg}"
            if dest is not None:
                text += f" {names[int(dest[k])]}"
            self._text(draw, (cx + sw + 4, cy), text, small)
            if sent_to_qc and cols == 1:
                self._text(draw, (self.label_boxes[-1][2] + 4, cy), "QC", small, QC_RGB)


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}"


_FONTS: dict[int, ImageFont.ImageFont] = {}


def panel_font(size: int):
    """Pillow's default font at ``size`` pixels (cached)."""
    if size not in _FONTS:
        _FONTS[size] = ImageFont.load_default(size=size)
    return _FONTS[size]

"""The AMRs' colours, one per robot: the same in the MJCF model, the 3-D frames and the
schematic of the abstract factory."""

from __future__ import annotations

import colorsys

import numpy as np

__all__ = ["amr_colors"]


def amr_colors(n: int) -> np.ndarray:
    """Distinct, saturated RGBA colours for n robots."""
    return np.array(
        [[*colorsys.hsv_to_rgb((0.07 + k / max(n, 1)) % 1, 0.85, 0.95), 1] for k in range(n)]
    )

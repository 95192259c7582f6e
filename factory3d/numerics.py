"""Compiled arithmetic for the fleet controller's kernels, equal to NumPy's bit for bit.

The control tick (:mod:`factory3d.fleet.controller`, :mod:`factory3d.fleet.traffic`, :mod:`factory3d.fleet.safety`,
:mod:`factory3d.fleet.kinematics`) runs as a few Numba kernels instead of dozens of small NumPy
calls. A round must come out exactly as the NumPy formulation computed it (recorded rounds and
the physics-round cache depend on it), so the kernels use NumPy's own formulas where a value
reaches the controls:

* :func:`cmul` -- NumPy's complex product ``(a + ib)(c + id)``: ``fma(a, c, -(b d)) +
  i fma(a, d, b c)`` with ``fma`` a fused multiply-add (one rounding), as NumPy's complex loops
  compute it; a real factor is the complex ``x + 0i``, as NumPy casts it;
* :func:`cabs` -- NumPy's ``abs`` of a complex number: ``L sqrt(fma(r, r, 1))`` with ``L`` the
  larger and ``r`` the ratio of the smaller to the larger magnitude of its parts;
* :func:`np_max` / :func:`np_min` / :func:`np_sign` -- ``np.maximum``, ``np.minimum`` and
  ``np.sign`` of floats (the second argument on a tie, as for 0.0 and -0.0; NaN propagates).

``math.cos``/``math.sin``/``math.sqrt`` compile to the C library's functions, which NumPy's
``cos``, ``sin`` and ``exp(1j x)`` return on x86-64 with glibc (``tests/test_fleet.py``
checks all of these against NumPy on random inputs; it skips where NumPy's complex loops do
not use FMA, as on CPUs without it: there the kernels are still deterministic, but NumPy's
own products round differently). Numba does not contract ``a * b + c`` into an FMA unless
asked (no ``fastmath``).

Nothing on the way to a round's result goes through BLAS: OpenBLAS chooses its kernels at run
time by CPU (an AVX-512 ``ddot`` or ``dgemm`` rounds differently from an AVX2 one), so a matrix
product, a 1-D ``np.linalg.norm`` or ``np.convolve`` (both a ``dot``) would make a round depend
on the machine. :func:`place` (the floor plan's rigid transforms) and :func:`moving_average`
(the planner's and the speed profile's smoothing) write them out element by element;
``tests/test_fleet.py`` replays the pinned rounds under another OpenBLAS kernel and NumPy's
lowest SIMD level and requires the same bits.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

__all__ = ["cabs", "cmul", "kernel", "np_max", "np_min", "moving_average", "np_sign", "place"]


def kernel(fn):
    """Compile ``fn`` as a controller kernel: no Python objects, strict IEEE arithmetic, the
    machine code cached beside the module (so a process compiles each kernel once)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


@intrinsic
def _fma(typingctx, a, b, c):
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@kernel
def cmul(a: complex, b: complex) -> complex:
    """NumPy's ``a * b`` of two complex numbers."""
    return complex(_fma(a.real, b.real, -(a.imag * b.imag)), _fma(a.real, b.imag, a.imag * b.real))


@kernel
def cabs(re: float, im: float) -> float:
    """NumPy's ``abs(re + i im)`` (finite inputs)."""
    x, y = abs(re), abs(im)
    big, small = (x, y) if x >= y else (y, x)
    if big == 0.0:
        return 0.0
    r = small / big
    return big * math.sqrt(_fma(r, r, 1.0))


@kernel
def np_max(a: float, b: float) -> float:
    """``np.maximum(a, b)`` of two floats (b on a tie; NaN propagates)."""
    return a if a > b or a != a else b


@kernel
def np_min(a: float, b: float) -> float:
    """``np.minimum(a, b)`` of two floats (b on a tie; NaN propagates)."""
    return a if a < b or a != a else b


@kernel
def np_sign(x: float) -> float:
    """``np.sign(x)`` of a float: -1.0, 0.0 or 1.0 (NaN stays NaN)."""
    if x > 0:
        return 1.0
    if x < 0:
        return -1.0
    return x if x != x else 0.0


def place(points: np.ndarray, mat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """``points @ mat.T + pos`` for (k, 3) points, a 3x3 rotation and a translation, summed in
    a fixed order without BLAS (the same bits on every x86-64 CPU)."""
    p = np.asarray(points, dtype=float)
    return p[:, :1] * mat[:, 0] + p[:, 1:2] * mat[:, 1] + p[:, 2:3] * mat[:, 2] + pos


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """``np.convolve(x, np.ones(window) / window, "valid")`` without BLAS: the window's
    terms ``x[i + k] / window`` summed for k = 0, 1, ... in that order."""
    x = np.asarray(x, dtype=float)
    n = len(x) - window + 1
    w = 1.0 / window
    out = x[:n] * w
    for k in range(1, window):
        out += x[k : k + n] * w
    return out

"""Arithmetic for everything that feeds a physics round: the same bits on every x86-64 CPU.

A round is cached, merged across nodes and pinned in tests by its exact bits, so nothing on the
way to its result may depend on the CPU it runs on. Libraries choose kernels per CPU at run
time; what this module allows, and why:

* **element-wise ``+ - * /``, ``sqrt``, comparisons, ``floor``/``rint``** are exact IEEE
  operations: any SIMD width gives the same bits;
* **transcendental functions come from the C library** (glibc's libm: ``math.sin``,
  ``math.cos``, ``math.atan2`` in Python and in Numba kernels alike). glibc picks one variant
  per function by CPU, and every x86-64 CPU with AVX2 and FMA (Intel since Haswell, AMD since
  Excavator/Zen, with or without AVX-512) gets the same FMA variant; glibc has no AVX-512
  scalar libm. NumPy's float64 ``arctan2``, ``power``, ``exp``, ``log``, ``tan``, ... do
  **not** qualify: on AVX-512 CPUs NumPy dispatches them to SVML or kernels of its own that
  round differently (numpy/numpy#23523). :func:`atan2` and :func:`unit` are the C library's
  functions over arrays, for the controller's Python code;
* **NumPy's complex ``*`` and ``abs``** use the same fused multiply-add formulas on AVX2 and on
  AVX-512 (:func:`cmul`, :func:`cabs` are those formulas for the Numba kernels);
* **no BLAS**: OpenBLAS chooses its kernels at run time by CPU (an AVX-512 ``ddot`` or
  ``dgemm`` rounds differently from an AVX2 one), so a matrix product, a 1-D
  ``np.linalg.norm`` or ``np.convolve`` (both a ``dot``) would make a round depend on the
  machine. :func:`place` (the floor plan's rigid transforms) and :func:`moving_average` (the
  planner's and the speed profile's smoothing) write them out element by element;
* **Numba** compiles for the host CPU, which may use wider vectors but no other rounding: it
  never contracts ``a * b + c`` into an FMA unless asked (no ``fastmath``), and its vectoriser
  is kept off Intel's SVML (``NUMBA_DISABLE_INTEL_SVML``, set by ``import factory3d``).

The control tick (:mod:`factory3d.fleet.controller`, :mod:`factory3d.fleet.traffic`,
:mod:`factory3d.fleet.safety`, :mod:`factory3d.fleet.kinematics`) runs as a few Numba kernels
instead of dozens of small NumPy calls, with the formulas above:

* :func:`cmul` -- NumPy's complex product ``(a + ib)(c + id)``: ``fma(a, c, -(b d)) +
  i fma(a, d, b c)`` with ``fma`` a fused multiply-add (one rounding), as NumPy's complex loops
  compute it; a real factor is the complex ``x + 0i``, as NumPy casts it;
* :func:`cabs` -- NumPy's ``abs`` of a complex number: ``L sqrt(fma(r, r, 1))`` with ``L`` the
  larger and ``r`` the ratio of the smaller to the larger magnitude of its parts;
* :func:`np_max` / :func:`np_min` / :func:`np_sign` -- ``np.maximum``, ``np.minimum`` and
  ``np.sign`` of floats (the second argument on a tie, as for 0.0 and -0.0; NaN propagates).

``tests/test_cpu_independence.py`` holds the physics modules to these rules (no NumPy
transcendental, BLAS or ``@`` on the way to a round), checks the functions here against the C
library bit for bit, and replays rounds of both drives that exercise every jam mechanism, natively
and under an emulated AVX2 machine (NumPy's AVX-512 loops off, OpenBLAS and Numba at Haswell),
against their recorded bits.
"""

from __future__ import annotations

import math
import warnings

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

__all__ = [
    "atan2",
    "cabs",
    "cmul",
    "kernel",
    "moving_average",
    "np_max",
    "np_min",
    "np_sign",
    "place",
    "unit",
]

if getattr(numba.config, "USING_SVML", False):  # (Numba was imported before factory3d)
    warnings.warn(
        "Numba uses Intel's SVML in this process: physics rounds may differ from other CPUs' "
        "bits; set NUMBA_DISABLE_INTEL_SVML=1 before importing numba",
        RuntimeWarning,
        stacklevel=2,
    )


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


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``np.arctan2(y, x)`` of float arrays, element by element from the C library's ``atan2``
    (NumPy's own rounds differently on AVX-512 CPUs)."""
    y, x = np.asarray(y, dtype=float), np.asarray(x, dtype=float)
    return np.fromiter(map(math.atan2, y.ravel(), x.ravel()), float, y.size).reshape(y.shape)


def unit(theta: np.ndarray) -> np.ndarray:
    """``np.exp(1j * theta)``, the unit phasors ``cos theta + i sin theta`` of float angles,
    from the C library's ``cos`` and ``sin``."""
    t = np.asarray(theta, dtype=float)
    return np.fromiter(
        (complex(math.cos(a), math.sin(a)) for a in t.ravel()), complex, t.size
    ).reshape(t.shape)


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

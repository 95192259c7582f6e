"""An emulated AVX2 machine, and the physics rounds that must keep their bits on it.

A physics round must give the same bits on every x86-64 CPU with AVX2 (``factory3d.numerics``).
An AVX-512 machine runs other kernels than an AVX2 one in three libraries; this profile makes
it run the AVX2 machine's:

* NumPy: ``NPY_DISABLE_CPU_FEATURES`` names every dispatch target above ``X86_V3``
  (``X86_V4``, ``AVX512_ICL``, ``AVX512_SPR`` on NumPy 2.4; older NumPy's ``AVX512F``,
  ``AVX512_SKX``, ...);
* OpenBLAS: ``OPENBLAS_CORETYPE=Haswell``;
* Numba: ``NUMBA_CPU_NAME=haswell`` with no extra features (``NUMBA_CPU_FEATURES=""``; a
  name alone keeps the host's features, AVX-512 included), a kernel cache of its own.

:func:`profile_facts` says what a process really runs, so a test can check that the profile
took effect. Run a command under the profile with ``python tests/cpu_profile.py CMD ...``
(``make test-avx2``, which ``.ci/run`` runs after ``make test``).
"""

from __future__ import annotations

import ctypes
import glob
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

PROFILE_ENV = "QMARL_CPU_PROFILE"  # "avx2" in a process started under the profile


def _numpy_targets() -> tuple[list[str], dict[str, bool]]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return list(__cpu_dispatch__), dict(__cpu_features__)


def _above_avx2(target: str) -> bool:
    return "512" in target or target == "X86_V4"


def avx2_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with the emulated AVX2 profile."""
    dispatch, _ = _numpy_targets()
    cache = Path(tempfile.gettempdir()) / "qmarl-numba-haswell"
    return (dict(os.environ) if base is None else dict(base)) | {
        "NPY_DISABLE_CPU_FEATURES": " ".join(t for t in dispatch if _above_avx2(t)),
        "OPENBLAS_CORETYPE": "Haswell",
        "NUMBA_CPU_NAME": "haswell",
        "NUMBA_CPU_FEATURES": "",
        "NUMBA_CACHE_DIR": str(cache),
        PROFILE_ENV: "avx2",
    }


def openblas_core() -> str | None:
    """The kernel family NumPy's bundled OpenBLAS chose for this CPU (None without one)."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "libscipy_openblas*"))
    if not libs:
        return None
    get = ctypes.CDLL(libs[0]).scipy_openblas_get_corename64_
    get.restype = ctypes.c_char_p
    return get().decode()


def profile_facts() -> dict:
    """What this process runs: NumPy's dispatch targets in use, OpenBLAS's kernel family, the
    CPU and features Numba compiles for, and whether Numba vectorises with SVML."""
    import numba
    from numba.core.registry import cpu_target

    dispatch, features = _numpy_targets()
    codegen = cpu_target.target_context.codegen()
    return {
        "numpy_simd": [t for t in dispatch if features.get(t)],
        "openblas": openblas_core(),
        "numba_cpu": codegen._get_host_cpu_name(),
        "numba_features": codegen._get_host_cpu_features(),
        "numba_svml": bool(getattr(numba.config, "USING_SVML", False)),
    }


def profile_problems(facts: dict) -> list[str]:
    """Why ``facts`` are not an AVX2 machine's (empty if they are)."""
    out = []
    if any(_above_avx2(t) for t in facts["numpy_simd"]):
        out.append(f"NumPy still dispatches to {facts['numpy_simd']}")
    if facts["openblas"] not in (None, "Haswell"):
        out.append(f"OpenBLAS runs its {facts['openblas']} kernels")
    if facts["numba_cpu"] != "haswell" or "+avx512" in facts["numba_features"]:
        out.append(f"Numba compiles for {facts['numba_cpu']} {facts['numba_features']!r}")
    if facts["numba_svml"]:
        out.append("Numba vectorises with SVML")
    return out


if __name__ == "__main__":  # python tests/cpu_profile.py CMD ...: CMD under the profile
    if len(sys.argv) < 2:
        sys.exit("usage: python tests/cpu_profile.py CMD [ARG ...]")
    os.execvpe(sys.argv[1], sys.argv[1:], avx2_env())

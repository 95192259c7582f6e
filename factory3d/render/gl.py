"""The one place that chooses MuJoCo's headless GL backend.

``MUJOCO_GL`` is read by ``mujoco`` (and PyOpenGL) once, at import time, so the choice must
be made before the first ``import mujoco`` anywhere in the process. ``factory3d/__init__.py``
calls :func:`configure_gl` first thing; every other module imports mujoco after it.

Order: a value the user already set is kept; otherwise EGL when ``libEGL`` loads and exposes
at least one device (MuJoCo's EGL backend renders on an EGL device, Mesa's software one
included), else OSMesa when ``libOSMesa`` loads. If neither works, rendering raises
:class:`GLBackendError` naming the system libraries to install; physics still works.
"""

from __future__ import annotations

import ctypes
import os

from factory3d.errors import FactoryError

__all__ = ["GLBackendError", "configure_gl", "gl_backend", "require_gl"]

_EGL_LIBS = ("libEGL.so.1", "libEGL.so")
_OSMESA_LIBS = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")
_INSTALL_HINT = (
    "install EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0) "
    "or OSMesa (apt-get install libosmesa6)"
)
_state: dict[str, str | None] = {"backend": None, "reason": None}


class GLBackendError(FactoryError):
    """No headless OpenGL backend can render on this machine."""


def _load(names: tuple[str, ...]) -> ctypes.CDLL | None:
    for name in names:
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    return None


def egl_device_count() -> int:
    """Number of EGL devices (0 when libEGL or the device extension is missing)."""
    lib = _load(_EGL_LIBS)
    if lib is None:
        return 0
    lib.eglGetProcAddress.restype = ctypes.c_void_p
    lib.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    addr = lib.eglGetProcAddress(b"eglQueryDevicesEXT")
    if not addr:
        return 0
    proto = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)
    )
    count = ctypes.c_int(0)
    ok = proto(addr)(0, None, ctypes.byref(count))
    return count.value if ok else 0


def osmesa_available() -> bool:
    """True when the OSMesa software rasteriser library loads."""
    return _load(_OSMESA_LIBS) is not None


def configure_gl() -> str | None:
    """Set ``MUJOCO_GL`` (EGL, falling back to OSMesa) and return the chosen backend.

    Returns ``None`` when neither backend is usable; :func:`require_gl` then raises.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        _state["backend"] = chosen
        return chosen
    if egl_device_count() > 0:
        chosen = "egl"
    elif osmesa_available():
        chosen = "osmesa"
    else:
        _state["reason"] = (
            f"neither libEGL with an EGL device nor libOSMesa could be loaded; {_INSTALL_HINT}"
        )
        return None
    os.environ["MUJOCO_GL"] = chosen
    if chosen == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    _state["backend"] = chosen
    return chosen


def gl_backend() -> str | None:
    """The backend chosen by :func:`configure_gl` (``None`` if none works)."""
    return _state["backend"]


def require_gl() -> str:
    """Return the GL backend, or raise :class:`GLBackendError` naming what is missing."""
    backend = _state["backend"]
    if backend is None:
        raise GLBackendError(f"no headless GL backend: {_state['reason'] or _INSTALL_HINT}")
    if backend == "egl" and egl_device_count() == 0:
        raise GLBackendError(f"MUJOCO_GL=egl but libEGL has no usable device; {_INSTALL_HINT}")
    if backend == "osmesa" and not osmesa_available():
        raise GLBackendError(f"MUJOCO_GL=osmesa but libOSMesa is missing; {_INSTALL_HINT}")
    return backend

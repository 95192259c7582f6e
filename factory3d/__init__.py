"""factory3d: the physics-grounded LCD smart factory (MuJoCo), independent of any learner.

Everything a user (and the ``qmarl`` CLI) needs is exported here. Importing the package only
chooses the headless GL backend (:mod:`factory3d.gl`, which must run before any ``import
mujoco``), keeps Numba off Intel's SVML (see :mod:`factory3d.numerics`) and defines the exceptions; each other export loads its module (and with it MuJoCo,
dm_control, SciPy, Numba) on first use, so ``import factory3d`` stays cheap for a command that
never builds a factory.
"""

from __future__ import annotations

import os
from importlib import import_module
from typing import TYPE_CHECKING

# Numba vectorises math calls with Intel's SVML when that library is installed, and SVML rounds
# otherwise than the C library: the controller's kernels must call the C library's functions,
# the same bits on every x86-64 CPU (factory3d.numerics). Read once, when Numba is imported.
os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")

from factory3d.render.gl import configure_gl as _configure_gl

_configure_gl()  # must precede every `import mujoco`

from factory3d.errors import ActionError, FactoryError, PhysicsError, ScenarioError  # noqa: E402
from factory3d.render.gl import GLBackendError, gl_backend  # noqa: E402

if TYPE_CHECKING:
    from factory3d.floorplan.scenario import Scenario

__version__ = "0.1.0"

# export -> the module that defines it, imported on first attribute access. The folders are
# the layers, each building only on those above it in this list: floorplan (the plan and its
# routes), fleet (the controller), rounds (MuJoCo rounds and their cache), render, env.
_LAZY = {
    "TABLE4": "env.factory_env",
    "FactoryConfig": "env.factory_env",
    "FactoryEnv": "env.factory_env",
    "make_env": "env.factory_env",
    "PrecisionSchedule": "env.logistics",
    "Errand": "fleet.errand",
    "PhysicsRunner": "rounds.physics",
    "RoundResult": "fleet.errand",
    "Stop": "fleet.errand",
    "reference_time": "fleet.kinematics",
    "draw_plan": "render.plan_image",
    "CAMERAS": "render.renderer",
    "FactoryRenderer": "render.renderer",
    "camera_names": "render.renderer",
    "CACHE_ENV": "rounds.keys",
    "RoundCache": "rounds.cache",
    "default_cache_path": "rounds.keys",
    "resolve_cache_path": "rounds.keys",
    "compare_recording": "rounds.recording",
    "record_rounds": "rounds.recording",
    "BUILTIN": "floorplan.scenario",
    "Scenario": "floorplan.scenario",
    "builtin_path": "floorplan.scenario",
    "FleetTwin": "vda5050.twin",
    "Link": "vda5050.link",
    "LinkError": "vda5050.link",
    "MasterCodec": "vda5050.codec",
    "MqttVehicles": "vda5050.mqtt",
}


def __getattr__(name: str):
    """Load a lazy export (or a subpackage, e.g. ``factory3d.floorplan``) on first access."""
    if name in _LAZY:
        value = getattr(import_module(f"{__name__}.{_LAZY[name]}"), name)
    elif name.startswith("__"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    else:
        try:
            value = import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def list_scenarios() -> list[str]:
    """Names of the built-in floor plans."""
    from factory3d.floorplan.scenario import BUILTIN

    return list(BUILTIN)


def load_scenario(name_or_path: str, **kw) -> Scenario:
    """A built-in floor plan by name, or a user's MJCF file by path."""
    from factory3d.floorplan.scenario import BUILTIN, Scenario

    if name_or_path in BUILTIN:
        return Scenario.builtin(name_or_path, **kw)
    if not name_or_path.endswith(".xml"):
        raise ScenarioError(
            f"unknown scenario {name_or_path!r}: not a built-in ({', '.join(BUILTIN)}) "
            "and not an .xml file"
        )
    return Scenario.from_mjcf(name_or_path, **kw)


__all__ = [
    "ActionError",
    "CACHE_ENV",
    "CAMERAS",
    "FactoryRenderer",
    "Errand",
    "FleetTwin",
    "Link",
    "LinkError",
    "MasterCodec",
    "MqttVehicles",
    "FactoryConfig",
    "FactoryEnv",
    "FactoryError",
    "GLBackendError",
    "PhysicsError",
    "PhysicsRunner",
    "PrecisionSchedule",
    "RoundCache",
    "RoundResult",
    "Scenario",
    "ScenarioError",
    "Stop",
    "TABLE4",
    "__version__",
    "builtin_path",
    "camera_names",
    "default_cache_path",
    "draw_plan",
    "gl_backend",
    "list_scenarios",
    "load_scenario",
    "make_env",
    "reference_time",
    "resolve_cache_path",
]

"""factory3d: the physics-grounded LCD smart factory (MuJoCo), independent of any learner.

Everything a user (and the ``qmarl`` CLI) needs is exported here.
"""

from factory3d.gl import configure_gl as _configure_gl

_configure_gl()  # must precede every `import mujoco`

from factory3d.env import TABLE4, FactoryConfig, FactoryEnv, make_env  # noqa: E402
from factory3d.errors import ActionError, FactoryError, PhysicsError, ScenarioError  # noqa: E402
from factory3d.gl import GLBackendError, gl_backend  # noqa: E402
from factory3d.logistics import PrecisionSchedule  # noqa: E402
from factory3d.physics import (  # noqa: E402
    Errand,
    PhysicsRunner,
    RoundResult,
    Stop,
    reference_time,
)
from factory3d.plan_image import draw_plan  # noqa: E402
from factory3d.render import CAMERAS, FactoryRenderer, camera_names  # noqa: E402
from factory3d.roundcache import (  # noqa: E402
    CACHE_ENV,
    RoundCache,
    default_cache_path,
    resolve_cache_path,
)
from factory3d.scenario import BUILTIN, Scenario, builtin_path  # noqa: E402

__version__ = "0.1.0"


def list_scenarios() -> list[str]:
    """Names of the built-in floor plans."""
    return list(BUILTIN)


def load_scenario(name_or_path: str, **kw) -> Scenario:
    """A built-in floor plan by name, or a user's MJCF file by path."""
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

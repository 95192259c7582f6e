"""factory3d: the physics-grounded LCD smart factory (MuJoCo), independent of any learner.

Everything a user (and the ``qmarl`` CLI) needs is exported here.
"""

from factory3d.gl import configure_gl as _configure_gl

_configure_gl()  # must precede every `import mujoco`

from factory3d.errors import ActionError, FactoryError, PhysicsError, ScenarioError  # noqa: E402
from factory3d.gl import GLBackendError, gl_backend  # noqa: E402

__version__ = "0.1.0"
__all__ = [
    "ActionError",
    "FactoryError",
    "GLBackendError",
    "PhysicsError",
    "ScenarioError",
    "__version__",
    "gl_backend",
]

"""Shared test setup. Importing factory3d first chooses the GL backend before mujoco loads."""

import factory3d  # noqa: F401

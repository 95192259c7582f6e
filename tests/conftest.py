"""Shared test setup. Importing factory3d first chooses the GL backend before mujoco loads."""

import os

import pytest

import factory3d


@pytest.fixture(scope="session", autouse=True)
def _no_physics_cache():
    """No test writes into the user's physics cache. Tests of the cache pass their own path
    or set the variable themselves (``tests/test_roundcache.py``); the seed test and the
    resume test also run with a cache of their own, cold and warm (``tests/test_env.py``,
    ``tests/test_trainer.py``), since results must not depend on it."""
    old = os.environ.get(factory3d.CACHE_ENV)
    os.environ[factory3d.CACHE_ENV] = "off"
    yield
    if old is None:
        os.environ.pop(factory3d.CACHE_ENV, None)
    else:
        os.environ[factory3d.CACHE_ENV] = old

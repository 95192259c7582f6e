"""Shared test setup. Importing factory3d first chooses the GL backend before mujoco loads."""

import os

import pytest

import factory3d


@pytest.fixture(scope="session", autouse=True)
def _no_physics_cache():
    """No test writes into the user's physics cache, and runs compared file by file (same
    seed, resumed, other worker counts) stay comparable: the cache hit rate is part of
    metrics.csv and of infos. Tests of the cache pass their own path or set the variable
    themselves (``tests/test_roundcache.py``)."""
    old = os.environ.get(factory3d.CACHE_ENV)
    os.environ[factory3d.CACHE_ENV] = "off"
    yield
    if old is None:
        os.environ.pop(factory3d.CACHE_ENV, None)
    else:
        os.environ[factory3d.CACHE_ENV] = old

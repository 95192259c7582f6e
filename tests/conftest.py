"""Shared test setup. Importing factory3d first chooses the GL backend before mujoco loads."""

import os

import pytest

import factory3d

TEACHER_CACHE_ENV = "QMARL_TEACHER_CACHE"  # qmarl.learn.teacher.CACHE_ENV (without torch's import)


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


@pytest.fixture(scope="session", autouse=True)
def _no_teacher_cache():
    """Nor into the user's cache of teacher demonstrations (``qmarl.learn.teacher``): tests of
    that cache pass their own folder (``tests/test_teacher.py``)."""
    old = os.environ.get(TEACHER_CACHE_ENV)
    os.environ[TEACHER_CACHE_ENV] = "off"
    yield
    if old is None:
        os.environ.pop(TEACHER_CACHE_ENV, None)
    else:
        os.environ[TEACHER_CACHE_ENV] = old


def pytest_sessionstart(session):
    """A run under the emulated AVX2 profile (``python tests/cpu_profile.py pytest ...``,
    ``make test-avx2``) stops at once if the profile did not take effect."""
    from cpu_profile import PROFILE_ENV, profile_facts, profile_problems

    if os.environ.get(PROFILE_ENV) == "avx2":
        problems = profile_problems(profile_facts())
        if problems:
            pytest.exit(f"the emulated AVX2 profile did not take effect: {'; '.join(problems)}", 2)

"""K PettingZoo environments stepped in lockstep: in this process, in worker processes, or in
Ray actors anywhere in a cluster (the backends: :mod:`qmarl.run.backends`).

The learner sees environments only through this pool and the PettingZoo ``ParallelEnv`` API
(plus ``state()`` for the centralised critic). Each environment is seeded explicitly at every
reset, and the actions come from the learner, so results do not depend on the number of
workers or where they run. Local workers are daemon processes, closed with the pool (and killed
with the parent). Ray workers (``backend = "ray"``) are actors, spread over the cluster's nodes;
one that dies is replaced and its environments rebuilt from their seeds by replaying the
episode's actions (a round is a pure function of its input), so the run goes on with the same
bits, or, after too many deaths, stops with a one-line :class:`QmarlError`. A worker that gives
no answer within ``worker_timeout`` seconds is taken for hung: a Ray worker is killed and replaced
like a dead one, a local worker (or one that died) stops the run with a one-line error.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from qmarl.errors import QmarlError
from qmarl.run.backends import RAY_RESTARTS, Backend, InProcess, LocalWorkers, RayWorkers, init_ray

__all__ = ["BACKENDS", "EnvPool", "env_sizes", "init_ray"]

BACKENDS = ("local", "ray")


def env_sizes(env) -> list[int]:
    """``[agents, observation size, state size, actions]`` of a PettingZoo environment."""
    agent = env.possible_agents[0]
    return [
        len(env.possible_agents),
        int(np.prod(env.observation_space(agent).shape)),
        int(np.prod(env.state_space.shape)),
        int(env.action_space(agent).n),
    ]


class EnvPool:
    """``n_envs`` copies of ``env_fn()``; ``workers`` processes (0: all in this process), or with
    ``backend="ray"`` that many Ray actors (``ray_address``: see :func:`init_ray`); worker ``w``
    steps environments ``w, w + workers, ...`` either way."""

    def __init__(
        self,
        env_fn: Callable,
        n_envs: int,
        workers: int = 0,
        backend: str = "local",
        ray_address: str = "",
        ray_restarts: int = RAY_RESTARTS,
        worker_timeout: float = 0.0,
    ):
        if backend not in BACKENDS:
            raise QmarlError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        if backend == "ray" and workers < 1:
            raise QmarlError("backend ray runs the environments in Ray workers: needs workers >= 1")
        self.n_envs, self.backend = n_envs, backend
        probe = env_fn()
        self.agents = list(probe.possible_agents)
        self.sizes = env_sizes(probe)
        self.n_agents, self.obs_dim, self.state_dim, self.n_actions = self.sizes
        self.workers = min(workers, n_envs)
        self.worker_timeout = worker_timeout
        if self.workers == 0:
            self.runner: Backend = InProcess([probe] + [env_fn() for _ in range(n_envs - 1)])
            return
        probe.close()
        groups = [list(range(w, n_envs, self.workers)) for w in range(self.workers)]
        if backend == "ray":
            self.runner = RayWorkers(env_fn, groups, ray_address, ray_restarts, worker_timeout)
        else:
            self.runner = LocalWorkers(env_fn, groups, worker_timeout)

    def worker_pids(self) -> list[int]:
        """Process ids of the workers (Ray actors or local processes; empty without workers)."""
        return self.runner.pids()

    def local_envs(self) -> list:
        """The environments themselves, for a planner that looks ahead in them (``workers =
        0`` only: a worker's environments live in its own process)."""
        if not isinstance(self.runner, InProcess):
            raise QmarlError(
                "a planner looks ahead in the environments themselves: it needs workers = 0"
            )
        return self.runner.envs

    def reset(self, seeds: list[int], options: dict | None = None):
        """Reset every environment; returns obs (K, N, O) and states (K, S)."""
        res = self.runner.call("reset", [(s, options) for s in seeds])
        return np.stack([r[0] for r in res]), np.stack([r[1] for r in res])

    def step(self, actions: np.ndarray):
        """Step with actions (K, N); returns obs, states, rewards (K,), dones (K,), infos."""
        res = self.runner.call("step", list(actions))
        return (
            np.stack([r[0] for r in res]),
            np.stack([r[1] for r in res]),
            np.array([r[2] for r in res], np.float64),
            np.array([r[3] for r in res]),
            [r[4] for r in res],
        )

    def close(self) -> None:
        self.runner.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

"""K PettingZoo environments stepped in lockstep, in this process or in worker processes.

The learner sees environments only through this pool and the PettingZoo ``ParallelEnv`` API
(plus ``state()`` for the centralised critic). Each environment is seeded explicitly at every
reset, and the actions come from the learner, so results do not depend on the number of
workers. Workers are daemon processes, closed with the pool (and killed with the parent).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable

import numpy as np

from qmarl.errors import QmarlError
from qmarl.layout import REWARD_TERMS

__all__ = ["EnvPool", "env_sizes"]


def env_sizes(env) -> list[int]:
    """``[agents, observation size, state size, actions]`` of a PettingZoo environment."""
    agent = env.possible_agents[0]
    return [
        len(env.possible_agents),
        int(np.prod(env.observation_space(agent).shape)),
        int(np.prod(env.state_space.shape)),
        int(env.action_space(agent).n),
    ]


def _obs_matrix(env, obs: dict) -> np.ndarray:
    return np.stack([obs[a] for a in env.possible_agents]).astype(np.float32)


def _reset(env, seed, options):
    obs, _ = env.reset(seed=seed, options=options)
    return _obs_matrix(env, obs), np.asarray(env.state(), np.float32)


def _step(env, actions):
    acts = {a: int(actions[k]) for k, a in enumerate(env.possible_agents)}
    obs, rewards, terms, truncs, infos = env.step(acts)
    first = env.possible_agents[0]
    done = bool(terms[first] or truncs[first])
    info = dict(infos[first])
    # each agent's share of the shared reward, where the environment reports one
    info["reward_shares"] = [
        float(infos[a].get("reward_share", rewards[a] / len(acts))) for a in env.possible_agents
    ]
    # and, where reported, the share's weighted terms (quality, delay, balance, warehouse)
    if all("reward_terms" in infos[a] for a in env.possible_agents):
        info["reward_terms"] = [
            [float(infos[a]["reward_terms"][t]) for t in REWARD_TERMS] for a in env.possible_agents
        ]
    return (
        _obs_matrix(env, obs),
        np.asarray(env.state(), np.float32),
        float(rewards[first]),
        done,
        info,
    )


def _worker(conn, env_fn, indices):
    envs = {k: env_fn() for k in indices}
    try:
        while True:
            cmd, payload = conn.recv()
            if cmd == "reset":
                conn.send({k: _reset(envs[k], *payload[k]) for k in indices})
            elif cmd == "step":
                conn.send({k: _step(envs[k], payload[k]) for k in indices})
            elif cmd == "close":
                break
    finally:
        for env in envs.values():
            env.close()
        conn.close()


class EnvPool:
    """``n_envs`` copies of ``env_fn()``; ``workers`` processes (0: all in this process)."""

    def __init__(self, env_fn: Callable, n_envs: int, workers: int = 0):
        self.n_envs = n_envs
        probe = env_fn()
        self.agents = list(probe.possible_agents)
        self.sizes = env_sizes(probe)
        self.n_agents, self.obs_dim, self.state_dim, self.n_actions = self.sizes
        self.workers = min(workers, n_envs)
        self._procs, self._conns = [], []
        if self.workers == 0:
            self._envs = [probe] + [env_fn() for _ in range(n_envs - 1)]
            return
        probe.close()
        ctx = mp.get_context("fork")
        for w in range(self.workers):
            parent, child = ctx.Pipe()
            idx = list(range(w, n_envs, self.workers))
            proc = ctx.Process(target=_worker, args=(child, env_fn, idx), daemon=True)
            proc.start()
            self._procs.append(proc)
            self._conns.append(parent)

    def local_envs(self) -> list:
        """The environments themselves, for a planner that looks ahead in them (``workers =
        0`` only: a worker's environments live in its own process)."""
        if self.workers:
            raise QmarlError(
                "a planner looks ahead in the environments themselves: it needs workers = 0"
            )
        return self._envs

    def _broadcast(self, cmd: str, per_env: list) -> list:
        if self.workers == 0:
            fn = _reset if cmd == "reset" else _step
            return [
                fn(env, *per_env[k]) if cmd == "reset" else fn(env, per_env[k])
                for k, env in enumerate(self._envs)
            ]
        for conn in self._conns:
            conn.send((cmd, dict(enumerate(per_env))))
        out: dict = {}
        for conn in self._conns:
            out.update(conn.recv())
        return [out[k] for k in range(self.n_envs)]

    def reset(self, seeds: list[int], options: dict | None = None):
        """Reset every environment; returns obs (K, N, O) and states (K, S)."""
        res = self._broadcast("reset", [(s, options) for s in seeds])
        return np.stack([r[0] for r in res]), np.stack([r[1] for r in res])

    def step(self, actions: np.ndarray):
        """Step with actions (K, N); returns obs, states, rewards (K,), dones (K,), infos."""
        res = self._broadcast("step", list(actions))
        return (
            np.stack([r[0] for r in res]),
            np.stack([r[1] for r in res]),
            np.array([r[2] for r in res], np.float64),
            np.array([r[3] for r in res]),
            [r[4] for r in res],
        )

    def close(self) -> None:
        if self.workers == 0:
            for env in self._envs:
                env.close()
            return
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._procs, self._conns = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

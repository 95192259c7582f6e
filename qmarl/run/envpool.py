"""K PettingZoo environments stepped in lockstep: in this process, in worker processes, or in
Ray actors anywhere in a cluster.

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

import contextlib
import multiprocessing as mp
import time
from collections.abc import Callable

import numpy as np

from qmarl.errors import QmarlError
from qmarl.models.codec import REWARD_TERMS

__all__ = ["BACKENDS", "EnvPool", "env_sizes", "init_ray"]

BACKENDS = ("local", "ray")
RAY_RESTARTS = 3
"""replacements of dead Ray workers per worker slot before a run stops"""
START_TIMEOUT = 120.0
"""seconds at least that a new worker may take to start (import MuJoCo, build its environments)"""


class _Hung(Exception):
    """A worker gave no answer within ``worker_timeout``."""


def _deadline(timeout: float, calls: int = 1) -> float | None:
    """The monotonic time by which ``calls`` answers of a worker are due (None: no limit)."""
    return time.monotonic() + timeout * calls if timeout > 0 else None


def _left(deadline: float | None) -> float | None:
    return None if deadline is None else max(deadline - time.monotonic(), 0.0)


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


class _Envs:
    """Some of the pool's environments, by index: the body of a worker (a process or an actor)."""

    def __init__(self, env_fn, indices):
        self.envs = {k: env_fn() for k in indices}

    def reset(self, payload: dict) -> dict:
        return {k: _reset(self.envs[k], *args) for k, args in payload.items()}

    def step(self, payload: dict) -> dict:
        return {k: _step(self.envs[k], actions) for k, actions in payload.items()}

    def replay(self, history: dict) -> None:
        """Rebuild each environment's state: its last reset, then every step since."""
        for k, (args, steps) in history.items():
            _reset(self.envs[k], *args)
            for actions in steps:
                _step(self.envs[k], actions)

    def pid(self) -> int:
        import os

        return os.getpid()

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


def init_ray(address: str = "", num_cpus: int | None = None):
    """The ``ray`` module, connected: to the running instance if this process has one, else to
    the cluster at ``address`` (``auto``: the one ``ray start`` runs on this machine; ``host:port``
    or ``ray://host:port``: its head), else a new local instance with ``num_cpus`` CPUs (its files
    in a short temporary folder, removed at exit). Returns ``(ray, started)``."""
    try:
        import ray
    except ImportError:
        raise QmarlError(
            "the ray backend needs Ray: pip install 'qmarl-factory[distributed]'"
        ) from None
    if ray.is_initialized():
        return ray, False
    import logging

    opts = {"ignore_reinit_error": True, "log_to_driver": False, "include_dashboard": False}
    opts["logging_level"] = logging.WARNING
    if address:
        _probe(address)
        try:
            ray.init(address=address, **opts)
        except (ConnectionError, ValueError, RuntimeError, TimeoutError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise QmarlError(
                f"--ray-address {address!r}: cannot join a Ray cluster there ({first})"
            ) from None
        return ray, True
    import atexit
    import shutil
    import tempfile

    temp = tempfile.mkdtemp(prefix="qmarl-ray-")  # Unix socket paths must stay short
    atexit.register(shutil.rmtree, temp, True)
    ray.init(num_cpus=num_cpus, _temp_dir=temp, **opts)
    return ray, True


def _probe(address: str, timeout: float = 5.0) -> None:
    """Refuse a ``host:port`` nothing listens on in one line (Ray itself would retry for minutes)."""
    import socket

    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not port.isdigit():
        raise QmarlError(f"--ray-address {address!r}: must be auto, host:port or ray://host:port")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise QmarlError(
            f"--ray-address {address!r}: no Ray head answers there ({reason}); start one with "
            "`ray start --head` or pass its address"
        ) from None


class _RayWorkers:
    """The pool's workers as Ray actors (one CPU each, spread over the nodes)."""

    def __init__(
        self, env_fn, groups: list[list[int]], address: str, restarts: int, timeout: float
    ):
        self.ray, self.started = init_ray(address, num_cpus=len(groups))
        self.timeout = timeout
        self.env_fn, self.groups, self.restarts_left = env_fn, groups, [restarts] * len(groups)
        cpus = int(self.ray.cluster_resources().get("CPU", 0))
        if cpus < len(groups):  # an actor would wait for a CPU forever
            self.close_ray()
            raise QmarlError(
                f"the Ray cluster has {cpus} CPU(s); {len(groups)} environment workers need one "
                "each (fewer --workers, or more nodes)"
            )
        self.actor_class = self.ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(_Envs)
        self.actors = [self._spawn(g) for g in groups]
        self.fresh = set(
            range(len(groups))
        )  # workers still starting: their first call waits longer
        # per environment: its last reset's (seed, options) and the actions stepped since
        self.history: dict[int, tuple[tuple, list]] = {}
        self.replaced = 0  # dead workers replaced so far (a fact of how, logged, never a result)

    def _spawn(self, group: list[int]):
        return self.actor_class.remote(self.env_fn, group)

    def _get(self, ref, deadline: float | None):
        """``ray.get(ref)`` by ``deadline``; a worker past it raises :class:`_Hung`."""
        try:
            return self.ray.get(ref, timeout=_left(deadline))
        except self.ray.exceptions.GetTimeoutError:
            raise _Hung(f"no answer in {self.timeout:g} s (worker_timeout)") from None

    def _due(self, w: int, calls: int = 1) -> float | None:
        if self.timeout <= 0:
            return None
        if w in self.fresh:
            return _deadline(max(self.timeout, START_TIMEOUT), calls)
        return _deadline(self.timeout, calls)

    def call(self, cmd: str, per_env: list) -> dict:
        refs = [
            (getattr(actor, cmd).remote({k: per_env[k] for k in group}), self._due(w))
            for w, (actor, group) in enumerate(zip(self.actors, self.groups, strict=True))
        ]
        out: dict = {}
        for w, (ref, deadline) in enumerate(refs):
            try:
                out.update(self._get(ref, deadline))
            except (self.ray.exceptions.RayActorError, _Hung) as exc:
                out.update(self._replace(w, cmd, per_env, exc))
            self.fresh.discard(w)
        for k, payload in enumerate(per_env):
            if cmd == "reset":
                self.history[k] = (payload, [])
            else:
                self.history[k][1].append(np.array(payload))
        return out

    def _replace(self, w: int, cmd: str, per_env: list, exc: Exception) -> dict:
        """A new actor for dead worker ``w``: its environments rebuilt from their seeds, then
        ``cmd`` run again; a :class:`QmarlError` once the slot has no restarts left."""
        import logging

        group = self.groups[w]
        while True:
            if self.restarts_left[w] <= 0:
                cause = str(exc).strip().splitlines()[0] if str(exc).strip() else "no reason given"
                how = "hung" if isinstance(exc, _Hung) else "died"
                raise QmarlError(
                    f"Ray environment worker {w} (environments {group}) {how} ({cause}) with no "
                    f"restarts left ({self.replaced} replaced in this run); stopped: the run's "
                    "last checkpoint is intact, continue it with --resume"
                )
            self.restarts_left[w] -= 1
            self.replaced += 1
            logging.getLogger("qmarl").warning(
                "Ray environment worker %d %s; replaced, its environments rebuilt from their seeds",
                w,
                "hung" if isinstance(exc, _Hung) else "died",
            )
            with contextlib.suppress(Exception):
                self.ray.kill(self.actors[w])
            self.actors[w] = actor = self._spawn(group)
            self.fresh.add(w)
            try:
                history = {k: self.history[k] for k in group if k in self.history}
                if cmd == "step" and history:
                    steps = 1 + max(len(h[1]) for h in history.values())
                    self._get(actor.replay.remote(history), self._due(w, steps))
                payload = {k: per_env[k] for k in group}
                return self._get(getattr(actor, cmd).remote(payload), self._due(w))
            except (self.ray.exceptions.RayActorError, _Hung) as again:
                exc = again

    def pids(self) -> list[int]:
        return self.ray.get([a.pid.remote() for a in self.actors])

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ray.get([a.close.remote() for a in self.actors], timeout=30)
        for actor in self.actors:
            with contextlib.suppress(Exception):
                self.ray.kill(actor)
        self.actors = []
        self.close_ray()

    def close_ray(self) -> None:
        """Shut Ray down if this pool started it (a cluster or a caller's instance stays)."""
        if self.started:
            self.ray.shutdown()
            self.started = False


def _worker(conn, env_fn, indices):
    envs = _Envs(env_fn, indices)
    try:
        while True:
            cmd, payload = conn.recv()
            if cmd in ("reset", "step"):
                conn.send(getattr(envs, cmd)({k: payload[k] for k in indices}))
            elif cmd == "close":
                break
    finally:
        envs.close()
        conn.close()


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
        self._procs, self._conns, self._ray = [], [], None
        self._fresh = True  # local workers still starting
        if self.workers == 0:
            self._envs = [probe] + [env_fn() for _ in range(n_envs - 1)]
            return
        probe.close()
        groups = [list(range(w, n_envs, self.workers)) for w in range(self.workers)]
        if backend == "ray":
            self._ray = _RayWorkers(env_fn, groups, ray_address, ray_restarts, worker_timeout)
            return
        ctx = mp.get_context("fork")
        for idx in groups:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, env_fn, idx), daemon=True)
            proc.start()
            self._procs.append(proc)
            self._conns.append(parent)

    def worker_pids(self) -> list[int]:
        """Process ids of the workers (Ray actors or local processes; empty without workers)."""
        if self._ray is not None:
            return self._ray.pids()
        return [p.pid for p in self._procs]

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
        if self._ray is not None:
            out = self._ray.call(cmd, per_env)
            return [out[k] for k in range(self.n_envs)]
        for conn in self._conns:
            conn.send((cmd, dict(enumerate(per_env))))
        timeout = self.worker_timeout
        if timeout > 0 and self._fresh:
            timeout = max(timeout, START_TIMEOUT)
        deadline = _deadline(timeout)
        out: dict = {}
        for w, conn in enumerate(self._conns):
            try:
                if deadline is not None and not conn.poll(_left(deadline)):
                    raise _Hung(f"no answer in {self.worker_timeout:g} s (worker_timeout)")
                out.update(conn.recv())
            except (EOFError, OSError, _Hung) as exc:
                how = "hung" if isinstance(exc, _Hung) else "died"
                if not isinstance(exc, _Hung):
                    self._procs[w].join(timeout=1)
                cause = (
                    str(exc) if isinstance(exc, _Hung) else f"exit code {self._procs[w].exitcode}"
                )
                self._kill_local()
                raise QmarlError(
                    f"local environment worker {w} (environments "
                    f"{list(range(w, self.n_envs, self.workers))}) {how} ({cause}); stopped: the "
                    "run's last checkpoint is intact, continue it with --resume"
                ) from None
        self._fresh = False
        return [out[k] for k in range(self.n_envs)]

    def _kill_local(self) -> None:
        for proc in self._procs:
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=5)
        self._procs, self._conns = [], []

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
        if self._ray is not None:
            self._ray.close()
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

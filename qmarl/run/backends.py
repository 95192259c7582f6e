"""Where the env pool's environments run: one protocol, three backends.

A :class:`Backend` runs the pool's commands on its environments: ``call("reset", [(seed,
options), ...])`` and ``call("step", [actions, ...])`` return one answer per environment, in
order; ``pids()`` and ``close()``. :class:`InProcess` holds them in this process,
:class:`LocalWorkers` in daemon processes of this machine (one that hangs past
``worker_timeout`` or dies stops the run with a one-line error), :class:`RayWorkers` in Ray
actors anywhere in a cluster (one that dies or hangs is replaced and its environments rebuilt
from their seeds by replaying the episode's actions: a round is a pure function of its input,
so the run goes on with the same bits, or after too many deaths stops with a one-line error).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from typing import Protocol

import numpy as np

from qmarl.errors import QmarlError
from qmarl.models.codec import REWARD_TERMS

__all__ = ["Backend", "InProcess", "LocalWorkers", "RayWorkers", "init_ray"]

RAY_RESTARTS = 3
"""replacements of dead Ray workers per worker slot before a run stops"""
START_TIMEOUT = 120.0
"""seconds at least that a new worker may take to start (import MuJoCo, build its environments)"""


class Backend(Protocol):
    """What the env pool asks of the place its environments run."""

    def call(self, cmd: str, per_env: list) -> list:
        """``cmd`` ("reset" or "step") on every environment; their answers, in order."""

    def pids(self) -> list[int]:
        """Process ids of the workers (empty in this process)."""

    def close(self) -> None:
        """Close every environment and stop the workers."""


class _Hung(Exception):
    """A worker gave no answer within ``worker_timeout``."""


def _deadline(timeout: float, calls: int = 1) -> float | None:
    """The monotonic time by which ``calls`` answers of a worker are due (None: no limit)."""
    return time.monotonic() + timeout * calls if timeout > 0 else None


def _left(deadline: float | None) -> float | None:
    return None if deadline is None else max(deadline - time.monotonic(), 0.0)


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


class RayWorkers:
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

    def call(self, cmd: str, per_env: list) -> list:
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
        return [out[k] for k in range(len(per_env))]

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


class InProcess:
    """The pool's environments in this process (``workers = 0``)."""

    def __init__(self, envs: list):
        self.envs = envs

    def call(self, cmd: str, per_env: list) -> list:
        if cmd == "reset":
            return [_reset(env, *per_env[k]) for k, env in enumerate(self.envs)]
        return [_step(env, per_env[k]) for k, env in enumerate(self.envs)]

    def pids(self) -> list[int]:
        return []

    def close(self) -> None:
        for env in self.envs:
            env.close()


class LocalWorkers:
    """The pool's workers as daemon processes of this machine (forked, one pipe each); one that
    hangs past ``timeout`` or dies stops the run with a one-line :class:`QmarlError`."""

    def __init__(self, env_fn, groups: list[list[int]], timeout: float):
        self.groups, self.timeout = groups, timeout
        self.n_envs = sum(len(g) for g in groups)
        self.procs, self.conns = [], []
        self.fresh = True  # workers still starting
        ctx = mp.get_context("fork")
        for idx in groups:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, env_fn, idx), daemon=True)
            proc.start()
            self.procs.append(proc)
            self.conns.append(parent)

    def call(self, cmd: str, per_env: list) -> list:
        for conn in self.conns:
            conn.send((cmd, dict(enumerate(per_env))))
        timeout = self.timeout
        if timeout > 0 and self.fresh:
            timeout = max(timeout, START_TIMEOUT)
        deadline = _deadline(timeout)
        out: dict = {}
        for w, conn in enumerate(self.conns):
            try:
                if deadline is not None and not conn.poll(_left(deadline)):
                    raise _Hung(f"no answer in {self.timeout:g} s (worker_timeout)")
                out.update(conn.recv())
            except (EOFError, OSError, _Hung) as exc:
                how = "hung" if isinstance(exc, _Hung) else "died"
                if not isinstance(exc, _Hung):
                    self.procs[w].join(timeout=1)
                cause = (
                    str(exc) if isinstance(exc, _Hung) else f"exit code {self.procs[w].exitcode}"
                )
                self._kill()
                raise QmarlError(
                    f"local environment worker {w} (environments {self.groups[w]}) {how} "
                    f"({cause}); stopped: the run's last checkpoint is intact, continue it with "
                    "--resume"
                ) from None
        self.fresh = False
        return [out[k] for k in range(self.n_envs)]

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def _kill(self) -> None:
        for proc in self.procs:
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=5)
        self.procs, self.conns = [], []

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self.procs, self.conns = [], []

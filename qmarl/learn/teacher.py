"""The planner as a teacher: behaviour cloning of its choices, before and beside the policy
gradient (``[train] teacher = "planner"``; docs/learning.md, "The planner as a teacher").

The ceiling scheme :class:`qmarl.models.lookahead.PlannerActor` plays ``teacher_episodes`` episodes of
the run's factory (by default 5 % of the run's training episodes, on top of them); every
decision it takes is one labelled example ``(z^n, a^n_*)``: the AMR's own observation and the
action the planner chose for it with the whole state and its look-ahead. The learner's actor sees only ``z^n``, so what it can clone is the part of the
planner's play an observation explains (when to ask for quality control, which quantity, which
warehouse). The actor clones them (:mod:`qmarl.learn.cloning`: eq. BC, or BC_T at a temperature)
before the first update and beside the policy gradient after it ("kickstarting").

The teacher's episodes are reset with their own seeds (``TEACHER_SEED_OFFSET``), never a
training or an evaluation seed, and its look-ahead uses its own generator, so the
demonstrations are a pure function of the run's config and seed. They are written to the run
directory (``teacher.npz``) or to ``teacher_demos``, a file several runs may share, and read
back only when what they were made of matches this run.

They are the same for every scheme and run that asks for the same ones, so they are also kept
in a content-addressed cache beside the physics cache (:func:`resolve_cache_dir`:
``$QMARL_TEACHER_CACHE``, else ``$XDG_CACHE_HOME/qmarl-factory/teacher-demos/``; ``off``: none),
one ``<key>.npz`` per key, the SHA-256 of everything they depend on (:func:`cache_key`: the
env, the planner's options, the seeds, the source of the environment's package, its floor
plan's files and of qmarl's modules that play them, the versions of the libraries). A cache
file is read without pickle and checked (its key, what it was made of, a SHA-256 of its
arrays, their shapes and values); one that fails is ignored with one line and written anew.

Played, the episodes spread over ``teacher_workers`` processes (forked, one episode at a time):
the planner of episode ``e`` is fresh from the run's seed and skips the draws of the ``e``
episodes before it (:meth:`~qmarl.models.lookahead.PlannerActor.skip`), so the demonstrations
are the bits of one process playing them in order (checked: an episode of another length than
the environment's horizon makes them played again in this process).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from qmarl.config import TrainConfig
from qmarl.errors import ConfigError, QmarlError
from qmarl.io import atomic_write_bytes
from qmarl.models.schemes import get_scheme
from qmarl.run.build import build_models
from qmarl.run.envpool import EnvPool, env_sizes
from qmarl.run.rollout import Policy, rollout

__all__ = [
    "CACHE_ENV",
    "TEACHER_SEED_OFFSET",
    "Demonstrations",
    "cache_key",
    "default_cache_dir",
    "demonstrations",
    "resolve_cache_dir",
]

TEACHER_SEED_OFFSET = 13_000_027  # teacher episodes never reuse training or evaluation seeds
CACHE_ENV = "QMARL_TEACHER_CACHE"
"""environment variable naming the demonstrations' cache folder (or ``off``)"""
CACHE_FOLDER = "teacher-demos"
FORMAT = 1  # bump when what a demonstrations file holds changes
# qmarl's code that plays the demonstrations (paths relative to the package; a folder: its *.py)
_SOURCES = ("models", "run", "learn/teacher.py", "config.py", "errors.py", "runtime.py")
_LIBRARIES = ("numpy", "torch", "mujoco", "numba", "scipy", "dm_control", "gymnasium")


@dataclass
class Demonstrations:
    """The teacher's decisions: every agent's observation and the action chosen for it."""

    obs: np.ndarray
    """(D, O) float32: the observations ``z^n``"""
    actions: np.ndarray
    """(D,) int64: the teacher's actions ``a^n_*``"""
    returns: np.ndarray
    """(episodes,) the teacher's total reward per episode (what its play scored)"""
    meta: dict
    """what they were made of: env, planner options, seeds (checked when read back)"""


def teacher_seed(cfg: TrainConfig, e: int) -> int:
    """The reset seed of the run's ``e``-th teacher episode (its demonstrations, then DAgger's
    episodes after them): never a training or evaluation seed."""
    return TEACHER_SEED_OFFSET + cfg.seed * 1009 + e


def teacher_meta(cfg: TrainConfig) -> dict:
    """The inputs the demonstrations of ``cfg`` are a function of."""
    seeds = [teacher_seed(cfg, e) for e in range(cfg.demonstration_episodes)]
    planner = get_scheme("planner").resolve(cfg.model.get("planner", {}))
    env = {k: v for k, v in cfg.env.items() if k != "physics_cache"}
    return {
        "teacher": cfg.teacher,
        "env": env,
        "planner": planner,
        "seed": cfg.seed,
        "seeds": seeds,
    }


def demonstrations(
    cfg: TrainConfig,
    env_fn: Callable,
    path: str | Path | None,
    log=print,
    progress=False,
    cache: str | Path | None = None,
) -> Demonstrations:
    """The teacher's demonstrations for ``cfg``: read from ``path`` when it holds the ones of
    this config, else from the shared cache (``cache``: a folder or ``off``; None:
    :func:`resolve_cache_dir`'s), else played (``cfg.demonstration_episodes`` planner episodes
    on ``cfg.teacher_workers`` processes, with a progress bar when ``progress``) and written to
    both (``path`` None: to the cache only)."""
    meta = json.loads(json.dumps(teacher_meta(cfg)))  # as a file holds it (lists, not tuples)
    path = Path(path) if path is not None else None
    if path is not None and path.exists():
        demos = _read(path)
        if demos.meta == meta:
            return demos
        if cfg.teacher_demos:  # a shared file made for another run: refuse, never overwrite
            diff = next((k for k in meta if demos.meta.get(k) != meta[k]), "format")
            raise ConfigError(
                f"{path}: teacher demonstrations of another run (their '{diff}' differs from "
                f"this config's); remove the file or point train.teacher_demos elsewhere"
            )
    folder = resolve_cache_dir(cache)
    key = cached = None
    if folder is not None:
        key, sizes = _key_and_sizes(meta, env_fn)
        cached = folder / f"{key}.npz"
        demos = _read_cached(cached, key, meta, log, sizes)
        if demos is not None:
            log(f"teacher: the {cfg.teacher}'s {len(meta['seeds'])} episodes from {cached}")
            if path is not None:
                _write(path, demos)
            return demos
    demos = _play(cfg, env_fn, meta, log, progress)
    if path is not None:
        _write(path, demos)
    if cached is not None:
        try:
            _write(cached, demos, key)
        except QmarlError as exc:  # a cache the disk refuses costs a replay next time, no more
            log(f"teacher: not cached ({exc})")
    return demos


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/qmarl-factory/teacher-demos`` (``~/.cache`` without XDG), beside the
    physics cache."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "qmarl-factory" / CACHE_FOLDER


def resolve_cache_dir(spec: str | os.PathLike | None = None) -> Path | None:
    """The demonstrations' cache folder for ``spec``: None -> ``$QMARL_TEACHER_CACHE`` or
    :func:`default_cache_dir`; ``"off"`` -> None (no cache); else that folder."""
    if spec is None:
        spec = os.environ.get(CACHE_ENV) or None
        if spec is None:
            return default_cache_dir()
    text = os.fspath(spec)
    if text.strip().lower() == "off":
        return None
    return Path(text).expanduser()


def cache_key(meta: dict, env_fn: Callable) -> str:
    """SHA-256 of everything the demonstrations of ``meta`` depend on: ``meta`` itself (env,
    planner options, seeds), the source of the environment's package and its floor plan's
    files, qmarl's modules that play them, the libraries' versions (:data:`FORMAT` too)."""
    return _key_and_sizes(meta, env_fn)[0]


def _key_and_sizes(meta: dict, env_fn: Callable) -> tuple[str, list[int]]:
    """:func:`cache_key` and the environment's sizes (agents, observation, state, actions)."""
    env = env_fn()
    try:
        inner = getattr(env, "unwrapped", env)  # (a wrapper's code is not what makes them)
        package = type(inner).__module__.partition(".")[0]
        plan = getattr(getattr(inner, "scenario", None), "path", None)
        sizes = env_sizes(env)
    finally:
        env.close()
    facts = {
        "format": FORMAT,
        "meta": meta,
        "sizes": sizes,
        "code": _code_digest(package, str(plan) if plan else ""),
    }
    return hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest(), sizes


@lru_cache(maxsize=8)
def _code_digest(package: str, plan: str) -> str:
    """SHA-256 of the source of the modules of ``package`` (the environment's) that this
    process has loaded once an environment is built (the code that plays the demonstrations,
    not the package's other tools: an edit of its network or rendering modules keeps the key),
    of qmarl's :data:`_SOURCES`, the MJCF files beside the floor plan ``plan`` and the versions
    of :data:`_LIBRARIES`."""
    from importlib import metadata

    h = hashlib.sha256()
    qmarl_root = Path(__file__).resolve().parents[1]
    files = [(qmarl_root, qmarl_root / name) for name in _SOURCES]
    module = sys.modules.get(package)
    if module is not None and getattr(module, "__file__", None):
        root = Path(module.__file__).resolve().parent
        loaded = {
            Path(m.__file__).resolve()
            for name, m in list(sys.modules.items())
            if (name == package or name.startswith(package + ".")) and getattr(m, "__file__", None)
        }
        files += [(root, f) for f in sorted(loaded) if f.suffix == ".py"]
    if plan:
        folder = Path(plan).resolve().parent
        files += [(folder, p) for p in sorted({*folder.glob("*.xml"), Path(plan).resolve()})]
    for root, path in files:
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            if f.is_file():
                h.update(f"{root.name}/{f.relative_to(root)}".encode() + b"\0" + f.read_bytes())
    versions = []
    for lib in _LIBRARIES:
        try:
            versions.append(metadata.version(lib))
        except metadata.PackageNotFoundError:
            versions.append(None)
    h.update(json.dumps([list(_LIBRARIES), versions, sys.version_info[:3]]).encode())
    return h.hexdigest()


# -- playing them -----------------------------------------------------------------------------
def _play(cfg: TrainConfig, env_fn: Callable, meta: dict, log, progress: bool) -> Demonstrations:
    """The planner's episodes on ``meta["seeds"]``: in ``cfg.teacher_workers`` processes, or
    in this one (see the module docstring: the same bits either way)."""
    seeds = meta["seeds"]
    workers = min(teacher_workers(cfg), len(seeds))
    log(
        f"teacher: the {cfg.teacher} plays {len(seeds)} episodes"
        + (f" in {workers} processes" if workers > 1 else "")
    )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), unit="ep", desc="teacher", dynamic_ncols=True)
    try:
        episodes = _play_in_workers(cfg, env_fn, seeds, workers, bar) if workers > 1 else None
        if episodes is None:
            if bar is not None:
                bar.reset()
            episodes = _play_here(cfg, env_fn, seeds, bar)
    finally:
        if bar is not None:
            bar.close()
    obs, actions, returns = zip(*episodes, strict=True)
    return Demonstrations(
        np.concatenate(obs).astype(np.float32),
        np.concatenate(actions).astype(np.int64),
        np.array(returns),
        meta,
    )


def teacher_workers(cfg: TrainConfig) -> int:
    """The processes that play the teacher's episodes: ``cfg.teacher_workers``, or (0) one per
    core this process may run on."""
    if cfg.teacher_workers:
        return cfg.teacher_workers
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # (not on every platform)
        return os.cpu_count() or 1


def _planner_policy(cfg: TrainConfig, sizes) -> Policy:
    """The planner scheme of ``cfg`` (fresh from its seed) as a greedy policy."""
    planner, _, _ = build_models(replace(cfg, scheme="planner"), sizes)
    return Policy(planner, cfg.device)


def _episode(pool: EnvPool, policy: Policy, seed: int):
    """One greedy planner episode: (observations (T N, O), actions (T N,), total reward)."""
    ep = rollout(pool, policy, [seed], greedy=True)
    obs = ep.stacked("obs").reshape(-1, pool.obs_dim)
    return obs, ep.stacked("actions").reshape(-1), ep.total_reward()


def _play_here(cfg: TrainConfig, env_fn: Callable, seeds: list[int], bar) -> list:
    """The episodes in order in this process, one planner going on from one to the next."""
    with EnvPool(env_fn, 1, 0) as pool:
        policy = _planner_policy(cfg, pool.sizes)
        out = []
        for seed in seeds:
            out.append(_episode(pool, policy, seed))
            if bar is not None:
                bar.update()
    return out


_WORKER: dict = {}  # a teacher worker's environment and what it needs of the run


def _worker_start(cfg: TrainConfig, env_fn: Callable) -> None:
    import multiprocessing.util

    pool = EnvPool(env_fn, 1, 0)
    multiprocessing.util.Finalize(pool, pool.close, exitpriority=10)  # (at the worker's exit)
    _WORKER.update(cfg=cfg, pool=pool, horizon=getattr(pool.local_envs()[0], "horizon", None))


def _worker_episode(task: tuple[int, int]):
    """Episode ``e`` of the teacher on ``seed``, by a planner fresh from the run's seed that
    skipped the draws of the ``e`` episodes of ``horizon`` rounds before it; with the rounds it
    played (the parent checks them)."""
    e, seed = task
    pool, horizon = _WORKER["pool"], _WORKER["horizon"]
    policy = _planner_policy(_WORKER["cfg"], pool.sizes)
    policy.actor.skip(e * horizon)
    obs, actions, total = _episode(pool, policy, seed)
    return (obs, actions, total), len(actions) // pool.n_agents, horizon


def _play_in_workers(cfg, env_fn, seeds: list[int], workers: int, bar) -> list | None:
    """The episodes in ``workers`` forked processes (None when an episode's length was not the
    horizon its successors assumed: then they are played in this process)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    out = []
    ex = ProcessPoolExecutor(workers, mp.get_context("fork"), _worker_start, (cfg, env_fn))
    try:
        for episode, rounds, horizon in ex.map(_worker_episode, enumerate(seeds)):
            if horizon is None or rounds != horizon:
                return None
            out.append(episode)
            if bar is not None:
                bar.update()
    except BrokenProcessPool as exc:
        raise QmarlError(f"teacher: a worker process died ({exc}); nothing was written") from None
    finally:
        ex.shutdown(wait=True, cancel_futures=True)  # (an error or a return: no more episodes)
    return out


# -- files ------------------------------------------------------------------------------------
def _checksum(demos: Demonstrations, key: str) -> str:
    h = hashlib.sha256()
    for a in (demos.obs, demos.actions, demos.returns):
        h.update(f"{a.dtype.str}{a.shape}".encode() + np.ascontiguousarray(a).tobytes())
    h.update(json.dumps(demos.meta, sort_keys=True).encode() + key.encode())
    return h.hexdigest()


def _write(path: Path, demos: Demonstrations, key: str = "") -> None:
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        obs=demos.obs,
        actions=demos.actions,
        returns=demos.returns,
        meta=np.array(json.dumps(demos.meta)),
        key=np.array(key),
        sha256=np.array(_checksum(demos, key)),
    )
    atomic_write_bytes(path, buf.getvalue())


def _read(path: Path) -> Demonstrations:
    try:
        with np.load(path, allow_pickle=False) as f:
            return Demonstrations(f["obs"], f["actions"], f["returns"], json.loads(str(f["meta"])))
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise ConfigError(f"{path}: not a teacher demonstrations file ({exc})") from None


def _read_cached(path: Path, key: str, meta: dict, log, sizes) -> Demonstrations | None:
    """The demonstrations of the cache file ``path`` when it is the one of ``key`` and
    ``meta``, intact and well-formed for an environment of ``sizes``; else None (a file that
    is there but fails: one line)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            demos = Demonstrations(f["obs"], f["actions"], f["returns"], json.loads(str(f["meta"])))
            stored_key, stored_sum = str(f["key"]), str(f["sha256"])
        why = _invalid(demos, meta, sizes)
        if stored_key != key:
            why = "made for another key"
        elif why is None and stored_sum != _checksum(demos, key):
            why = "its checksum does not match its contents"
    except Exception as exc:  # noqa: BLE001 (whatever a damaged file raises: never trusted)
        why = f"unreadable: {type(exc).__name__}: {str(exc)[:80]}"
    if why is None:
        return demos
    log(f"teacher: cache file {path} ignored ({why}); the demonstrations are played again")
    return None


def _invalid(demos: Demonstrations, meta: dict, sizes) -> str | None:
    """Why ``demos`` are not well-formed demonstrations of ``meta`` in an environment of
    ``sizes`` (agents, observation, state, actions); None: they are."""
    obs, actions, returns = demos.obs, demos.actions, demos.returns
    agents, obs_dim, _, n_actions = sizes
    if demos.meta != meta:
        return "made of other inputs"
    if obs.dtype != np.float32 or obs.shape[1:] != (obs_dim,) or not np.isfinite(obs).all():
        return f"its observations are not a finite float32 matrix of {obs_dim} columns"
    if actions.dtype != np.int64 or actions.shape != (len(obs),):
        return "its actions do not match its observations"
    if len(actions) and not (0 <= actions.min() and actions.max() < n_actions):
        return f"its actions are not in [0, {n_actions})"
    episodes = len(meta["seeds"])
    if returns.shape != (episodes,) or len(obs) % (episodes * agents):
        return "its episodes do not match its seeds"
    return None

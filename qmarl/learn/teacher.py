"""The planner as a teacher: behaviour cloning of its choices, before and beside the policy
gradient (``[train] teacher = "planner"``; docs/learning.md, "The planner as a teacher").

The ceiling scheme :class:`qmarl.models.lookahead.PlannerActor` plays ``teacher_episodes`` episodes of
the run's factory (by default 5 % of the run's training episodes, on top of them); every
decision it takes is one labelled example ``(z^n, a^n_*)``: the AMR's own observation and the
action the planner chose for it with the whole state and its look-ahead. The learner's actor sees only ``z^n``, so what it can clone is the part of the
planner's play an observation explains (when to ask for quality control, which quantity, which
warehouse). The cloning loss is the cross-entropy

    L_BC(theta) = -(1 / D) sum_{(z, a*)} log pi_theta(a* | z)                       (BC)

minimised for ``teacher_steps`` Adam steps before the first update (pre-training), and added to
Algorithm 1's actor loss with weight ``teacher_weight`` in every update after it (the policy is
kept near the teacher while the policy gradient corrects it: "kickstarting", Schmitt et al.
2018), scaled like the actor loss, by the rounds and the agents of one episode.

The teacher's episodes are reset with their own seeds (``TEACHER_SEED_OFFSET``), never a
training or an evaluation seed, and its look-ahead uses its own generator, so the
demonstrations are a pure function of the run's config and seed: they are written to the run
directory (``teacher.npz``) or to ``teacher_demos``, a file several runs may share, and read
back only when what they were made of matches this run.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from qmarl.config import TrainConfig
from qmarl.errors import ConfigError
from qmarl.io import atomic_write_bytes
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, rollout

__all__ = ["TEACHER_SEED_OFFSET", "Demonstrations", "cloning_loss", "demonstrations"]

TEACHER_SEED_OFFSET = 13_000_027  # teacher episodes never reuse training or evaluation seeds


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


def teacher_meta(cfg: TrainConfig) -> dict:
    """The inputs the demonstrations of ``cfg`` are a function of."""
    from qmarl.models.schemes import get_scheme

    seeds = [TEACHER_SEED_OFFSET + cfg.seed * 1009 + e for e in range(cfg.demonstration_episodes)]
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
    cfg: TrainConfig, env_fn: Callable, path: str | Path | None, log=print, progress=False
) -> Demonstrations:
    """The teacher's demonstrations for ``cfg``: read from ``path`` when it holds the ones of
    this config, else played (``cfg.demonstration_episodes`` planner episodes, with a progress
    bar when ``progress``) and written there (``path`` None: kept in memory only)."""
    from qmarl.run.build import build_models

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
    obs, actions, returns = [], [], []
    with EnvPool(env_fn, 1, 0) as pool:
        planner, _, _ = build_models(replace(cfg, scheme="planner"), pool.sizes)
        policy = Policy(planner, cfg.device)
        log(f"teacher: the {cfg.teacher} plays {len(meta['seeds'])} episodes")
        seeds = meta["seeds"]
        if progress:
            from tqdm import tqdm

            seeds = tqdm(seeds, unit="ep", desc="teacher", dynamic_ncols=True)
        for seed in seeds:
            ep = rollout(pool, policy, [seed], greedy=True)
            obs.append(ep.stacked("obs").reshape(-1, pool.obs_dim))
            actions.append(ep.stacked("actions").reshape(-1))
            returns.append(ep.total_reward())
    demos = Demonstrations(
        np.concatenate(obs).astype(np.float32),
        np.concatenate(actions).astype(np.int64),
        np.array(returns),
        meta,
    )
    if path is not None:
        _write(path, demos)
    return demos


def cloning_loss(actor: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``L_BC = -mean log pi(a* | z)`` (eq. BC of the module docstring) on a batch."""
    log_pi = torch.log_softmax(actor(obs), dim=-1)
    return -log_pi.gather(1, actions[:, None]).mean()


def pretrain(actor, demos: Demonstrations, cfg: TrainConfig, gen: torch.Generator, log=print):
    """``cfg.teacher_steps`` Adam steps (learning rate ``actor_lr``) on minibatches of
    ``teacher_batch`` demonstrations; returns the loss before and after and the share of the
    demonstrations whose greedy action the actor now agrees with."""
    obs = torch.as_tensor(demos.obs, device=cfg.device)
    actions = torch.as_tensor(demos.actions, device=cfg.device)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    with torch.no_grad():
        before = cloning_loss(actor, obs, actions).item()
    for _ in range(cfg.teacher_steps):
        loss = cloning_loss(actor, *minibatch(obs, actions, cfg.teacher_batch, gen))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = cloning_loss(actor, obs, actions).item()
        agree = float((actor(obs).argmax(dim=-1) == actions).float().mean())
    log(
        f"teacher: cloned {len(actions)} decisions in {cfg.teacher_steps} steps: loss "
        f"{before:.3f} -> {after:.3f}, greedy agreement {agree:.1%}"
    )
    return {"loss_before": before, "loss_after": after, "agreement": agree}


def minibatch(obs: torch.Tensor, actions: torch.Tensor, size: int, gen: torch.Generator):
    """``size`` demonstrations drawn uniformly with replacement (all of them if fewer)."""
    if size <= 0 or size >= len(actions):
        return obs, actions
    idx = torch.randint(len(actions), (size,), generator=gen).to(actions.device)
    return obs[idx], actions[idx]


def _write(path: Path, demos: Demonstrations) -> None:
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        obs=demos.obs,
        actions=demos.actions,
        returns=demos.returns,
        meta=np.array(json.dumps(demos.meta)),
    )
    atomic_write_bytes(path, buf.getvalue())


def _read(path: Path) -> Demonstrations:
    try:
        with np.load(path, allow_pickle=False) as f:
            return Demonstrations(f["obs"], f["actions"], f["returns"], json.loads(str(f["meta"])))
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: not a teacher demonstrations file ({exc})") from None

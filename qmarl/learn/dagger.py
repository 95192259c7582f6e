"""DAgger with the planner: the teacher labels the states the learner itself visits
(``[train] teacher_dagger``; Ross, Gordon and Bagnell 2011, "A reduction of imitation learning
and structured prediction to no-regret online learning").

Cloning the teacher's own episodes (:mod:`qmarl.learn.teacher`) teaches the actor what to do in
the states the teacher visits; the actor's own play leaves them, and where it goes it has no
label. DAgger closes that gap: ``teacher_dagger`` times during the run, spread evenly over its
updates, the actor plays one greedy episode of its own on a teacher seed, and at every round the
planner chooses what it would do in that state (from the whole state and its look-ahead,
:meth:`~qmarl.models.lookahead.PlannerActor.plan`, which leaves the environment as it was); the
actor's actions drive the episode, the planner's become the labels. Every label joins the
demonstrations, so the kickstarting loss (``teacher_weight``) clones the aggregate

    D_i = D_0 + {(z^n_t, a^n_*(s_t)) : s_t visited by pi_theta_i}                       (DAgger)

The episodes are reset with seeds after the teacher's own (:func:`~qmarl.learn.teacher.teacher_seed`), never a
training or evaluation seed; the planner of iteration ``i`` is fresh from the run's seed and
``i``, so a run stays a pure function of its config and seed. The labels are kept in the
checkpoint, so a resumed run goes on with the aggregate of an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from qmarl.learn.cloning import demo_prior
from qmarl.learn.teacher import _planner_policy, teacher_seed
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, rollout

__all__ = ["DAgger", "dagger_updates"]


def dagger_updates(updates: int, iterations: int) -> list[int]:
    """The updates (0-based) after which an iteration plays: ``iterations`` evenly spaced over
    ``updates``, the first after ``updates / (iterations + 1)`` of them; at most one per update."""
    at = {round((i + 1) * updates / (iterations + 1)) - 1 for i in range(iterations)}
    return sorted({max(0, u) for u in at})


class DAgger:
    """The aggregate of the planner's labels on the actor's own episodes (module docstring)."""

    def __init__(self, cfg, env_fn):
        self.cfg, self.env_fn = cfg, env_fn
        self.at = set(dagger_updates(cfg.updates, cfg.teacher_dagger))
        self.obs: list[np.ndarray] = []  # per iteration: (T N, O) visited observations
        self.labels: list[np.ndarray] = []  # per iteration: (T N,) the planner's actions
        self.pool: EnvPool | None = None

    def after_update(self, trainer, update: int) -> bool:
        """Play an iteration when ``update`` is one of the schedule's; adds its labels to the
        trainer's kickstarting batch. Returns whether it played."""
        if update not in self.at:
            return False
        self._add(trainer, *self._episode(trainer.actor, len(self.obs)))
        return True

    def _episode(self, actor, i: int) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.cfg
        if self.pool is None:
            self.pool = EnvPool(self.env_fn, 1, 0)
        pool = self.pool
        env = pool.local_envs()[0]
        planner = _planner_policy(replace(cfg, seed=cfg.seed * 1009 + i), pool.sizes).actor
        learner = Policy(actor, cfg.device)
        labels: list[np.ndarray] = []

        def act(flat: np.ndarray) -> np.ndarray:
            labels.append(np.asarray(planner.plan(env, flat.reshape(pool.n_agents, -1))))
            return learner.act(flat, greedy=True)

        seed = teacher_seed(cfg, cfg.demonstration_episodes + i)
        was_training = actor.training
        actor.eval()
        try:
            ep = rollout(pool, None, [seed], remote=act)
        finally:
            actor.train(was_training)
        return ep.stacked("obs").reshape(-1, pool.obs_dim), np.concatenate(labels)

    def _add(self, trainer, obs: np.ndarray, labels: np.ndarray) -> None:
        """Keep an iteration's labels and add them to the trainer's kickstarting batch."""
        self.obs.append(obs)
        self.labels.append(labels)
        loss = trainer.actor_loss
        dev = self.cfg.device
        o = torch.as_tensor(obs, dtype=loss.demos[0].dtype, device=dev)
        a = torch.as_tensor(labels, dtype=loss.demos[1].dtype, device=dev)
        parts = [torch.cat([loss.demos[0], o]), torch.cat([loss.demos[1], a])]
        prior = demo_prior(trainer.actor, o)
        parts.append(None if prior is None else torch.cat([loss.demos[2], prior]))
        loss.demos = tuple(parts)

    # -- checkpoints ------------------------------------------------------------------------
    def state(self) -> dict:
        """The labels so far (tensors: a checkpoint holds them)."""
        return {
            "obs": [torch.as_tensor(o) for o in self.obs],
            "labels": [torch.as_tensor(a) for a in self.labels],
        }

    def restore(self, trainer, state: dict | None) -> None:
        """The labels of a checkpoint's iterations, added to the trainer's kickstarting batch."""
        for o, a in zip((state or {}).get("obs", []), (state or {}).get("labels", []), strict=True):
            self._add(trainer, np.asarray(o), np.asarray(a))

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None

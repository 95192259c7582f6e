"""The losses of the paper's Algorithm 1 and its named options, as objects beside the
advantage estimators (:mod:`qmarl.learn.advantage`).

* :class:`CriticLoss` -- ``sum_t y_t^2`` with ``y_t = r_t + gamma V_target(s_{t+1}) - V(s_t)``
  (eq. for L_critic), or with ``advantage = "gae"`` ``sum_t (V(s_t) - return_t)^2``; it also
  returns the weight of the actor's log-probabilities (``y_t`` or the GAE advantage).
* :class:`ActorLoss` -- MAPG's ``-sum_t sum_n weight_t log pi(a^n_t | z^n_t)`` (eq. for
  L_actor), or PPO's clipped surrogate (``clip_ratio > 0``), minus the entropy bonus, plus the
  teacher's cloning loss (kickstarting, :mod:`qmarl.learn.teacher`).

Both read one collected batch ``b`` (``obs (T, K, N, O)``, ``states``, ``actions``, ...) and
keep no state between calls but what they are given.
"""

from __future__ import annotations

import torch

from qmarl.config import TrainConfig
from qmarl.learn.advantage import factor_advantages, factor_log_probs, td_errors
from qmarl.learn.cloning import cloning_loss_of_logits, demo_prior, minibatch

__all__ = ["ActorLoss", "CriticLoss"]


class CriticLoss:
    """The critic's loss and the actor's weight for a batch (see the module docstring)."""

    def __init__(self, cfg: TrainConfig, critic, target):
        self.cfg, self.critic, self.target = cfg, critic, target

    def __call__(self, b: dict, rewards, adv, returns):
        """(critic loss, actor weight): ``sum_t y_t^2`` and ``y_t`` (td, eq. for L_critic), or
        ``sum_t (V(s_t) - return_t)^2`` and the GAE advantage ``A_t`` (gae)."""
        cfg = self.cfg
        if cfg.advantage == "td":
            y = td_errors(
                self.critic,
                self.target,
                b["states"],
                b["obs"],
                rewards,
                b["next_states"],
                b["next_obs"],
                b["dones"],
                cfg.gamma,
            )
            return (y**2).sum(dim=0).mean(), y.detach()
        t, k, n, o = b["obs"].shape
        s, z = b["states"].reshape(t * k, -1), b["obs"].reshape(t * k, n, o)
        if returns.dim() == 3:  # credit = factors: one value per reward term
            v = self.critic.term_totals(s, z).reshape(t, k, -1)
            return ((v - returns) ** 2).sum(dim=(0, 2)).mean(), factor_advantages(adv)
        v = self.critic(s, z)
        return ((v.reshape(t, k) - returns) ** 2).sum(dim=0).mean(), adv


class ActorLoss:
    """The actor's loss for a batch (see the module docstring); ``demos`` are the teacher's
    ``(obs, actions)`` tensors (None without a teacher), minibatches drawn with ``gen``."""

    def __init__(self, cfg: TrainConfig, actor, layout, demos=None, gen=None):
        self.cfg, self.actor, self.layout, self.gen = cfg, actor, layout, gen
        self.demos = None if demos is None else (*demos, demo_prior(actor, demos[0]))
        self._obs: torch.Tensor | None = None  # the batch whose rule prior is ``_prior`` (held)
        self._prior: torch.Tensor | None = None

    def __call__(self, b: dict, weight: torch.Tensor, old_logp):
        """(actor loss, entropy, old log-probabilities): MAPG's
        ``-sum_t sum_n weight_t log pi(a^n_t | z^n_t)`` (eq. for L_actor), or PPO's clipped
        surrogate (``clip_ratio > 0``, ratios to the first epoch's ``old_logp``), minus the
        entropy bonus."""
        cfg = self.cfg
        t, k, n, o = b["obs"].shape
        factored = weight.dim() == 4  # credit = factors: (T, K, N, 3), one weight per factor
        if cfg.normalize_advantage and weight.numel() > 1:
            dims = tuple(range(weight.dim() - 1)) if factored else None
            mean = weight.mean() if dims is None else weight.mean(dim=dims)
            std = weight.std() if dims is None else weight.std(dim=dims)
            weight = (weight - mean) / (std + 1e-8)
        obs = b["obs"].reshape(t * k * n, o)
        if b["obs"] is not self._obs:  # a new batch: its rule prior once for all its epochs
            self._obs, self._prior = b["obs"], demo_prior(self.actor, obs)
        demos = None
        if cfg.teacher_weight > 0 and self.demos is not None:  # kickstarting (qmarl.learn.teacher)
            demos = minibatch(self.demos, cfg.teacher_batch, self.gen)
        logits, demo_logits = self._logits(obs, self._prior, demos)
        log_pi = torch.log_softmax(logits, dim=-1)
        actions = b["actions"].reshape(-1).long()
        if factored:
            logp = factor_log_probs(log_pi, actions, self.layout).reshape(t, k, n, -1)
        else:
            logp = log_pi.gather(1, actions[:, None]).reshape(t, k, n)
        w = weight if weight.dim() >= 3 else weight[..., None]
        if cfg.clip_ratio > 0:  # PPO's clipped surrogate; at epoch 0 its gradient is MAPG's
            if old_logp is None:
                old_logp = logp.detach()
            ratio = torch.exp(logp - old_logp)
            clipped = ratio.clamp(1 - cfg.clip_ratio, 1 + cfg.clip_ratio)
            surrogate = torch.minimum(ratio * w, clipped * w)
        else:
            surrogate = w * logp
        if factored:
            surrogate = surrogate.sum(dim=-1)
        actor_loss = -surrogate.sum(dim=(0, 2)).mean()
        entropy = -(log_pi.exp() * log_pi).sum(dim=-1).mean()
        if cfg.entropy_coef > 0:
            actor_loss = actor_loss - cfg.entropy_coef * entropy * t * n
        if demos is not None:
            bc = cloning_loss_of_logits(demo_logits, demos[1], cfg.teacher_temperature)
            actor_loss = actor_loss + cfg.teacher_weight * bc * t * n
        return actor_loss, entropy, old_logp

    def _logits(self, obs, prior, demos):
        """The actor's logits of the batch's observations and of the demonstrations' minibatch
        (None without one), from one forward pass over both: the actor's cost is mostly per
        call, not per row (docs/benchmarks.md)."""
        n = len(obs)
        if demos is not None:
            obs = torch.cat([obs, demos[0]])
            prior = None if prior is None else torch.cat([prior, demos[2]])
        logits = self.actor(obs) if prior is None else self.actor(obs, prior=prior)
        return logits[:n], (logits[n:] if demos is not None else None)

"""Behaviour cloning of a teacher's demonstrations (:mod:`qmarl.learn.teacher`): the loss,
pre-training on it, its minibatches.

Every demonstration is a labelled example ``(z^n, a^n_*)``: an AMR's own observation and the
action the teacher chose for it. The cloning loss is the cross-entropy

    L_BC(theta) = -(1 / D) sum_{(z, a*)} log pi_theta(a* | z)                       (BC)

or, at a temperature ``T = teacher_temperature`` other than 1,

    L_BC_T(theta) = -(1 / D) sum_{(z, a*)} log softmax(logits_theta(z) / T)[a*]      (BC_T)

whose minimiser over all policies is ``softmax(logits / T) = p*(a | z)``, the teacher's choice
distribution given the observation, so that ``pi = softmax(logits) ∝ p*(a | z)^T``: for ``T > 1``
the actor is sharper than what it clones (the planner's choices are not a function of ``z^n``:
cloned at ``T = 1``, sampled play spreads over them as widely as the planner's choices do on
similar observations). It is minimised for ``teacher_steps`` Adam steps before the first
update (pre-training), and added to Algorithm 1's actor loss with weight ``teacher_weight`` in
every update after it (the policy is kept near the teacher while the policy gradient corrects
it: "kickstarting", Schmitt et al. 2018), scaled like the actor loss, by the rounds and the
agents of one episode.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from qmarl.config import TrainConfig

if TYPE_CHECKING:
    from qmarl.learn.teacher import Demonstrations

__all__ = ["cloning_loss", "cloning_loss_of_logits", "demo_prior", "minibatch", "pretrain"]


def cloning_loss(
    actor: torch.nn.Module,
    obs: torch.Tensor,
    actions: torch.Tensor,
    prior: torch.Tensor | None = None,
    temperature: float = 1.0,
) -> torch.Tensor:
    """``L_BC = -mean log pi(a* | z)`` (eq. BC of the module docstring) on a batch, or
    ``L_BC_T`` at a ``temperature`` other than 1; ``prior``: the rule prior of ``obs``
    (:func:`demo_prior`), for an actor that has one."""
    logits = actor(obs) if prior is None else actor(obs, prior=prior)
    return cloning_loss_of_logits(logits, actions, temperature)


def cloning_loss_of_logits(
    logits: torch.Tensor, actions: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """``L_BC`` (eq. BC), or ``L_BC_T`` (eq. BC_T) at a ``temperature`` other than 1, from the
    actor's logits of the demonstrations' observations."""
    if temperature != 1.0:
        logits = logits / temperature
    return -torch.log_softmax(logits, dim=-1).gather(1, actions[:, None]).mean()


def demo_prior(actor: torch.nn.Module, obs: torch.Tensor) -> torch.Tensor | None:
    """The rule prior of observations ``obs`` (None for an actor without one): a function of the
    observation alone, so computed once for the demonstrations (then indexed with the
    minibatches) or for an update's batch (then kept for its epochs)."""
    prior = getattr(actor, "prior", None)
    if prior is None:
        return None
    with torch.no_grad():
        return prior(obs)


def pretrain(actor, demos: Demonstrations, cfg: TrainConfig, gen: torch.Generator, log=print):
    """``cfg.teacher_steps`` Adam steps (learning rate ``actor_lr``) on minibatches of
    ``teacher_batch`` demonstrations; returns the loss before and after and the share of the
    demonstrations whose greedy action the actor now agrees with."""
    obs = torch.as_tensor(demos.obs, device=cfg.device)
    actions = torch.as_tensor(demos.actions, device=cfg.device)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr, foreach=False)
    tensors = (obs, actions, demo_prior(actor, obs))
    temp = cfg.teacher_temperature
    with torch.no_grad():
        before = cloning_loss(actor, *tensors, temperature=temp).item()
    for _ in range(cfg.teacher_steps):
        loss = cloning_loss(actor, *minibatch(tensors, cfg.teacher_batch, gen), temperature=temp)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = cloning_loss(actor, *tensors, temperature=temp).item()
        agree = float((actor(obs).argmax(dim=-1) == actions).float().mean())
    log(
        f"teacher: cloned {len(actions)} decisions in {cfg.teacher_steps} steps: loss "
        f"{before:.3f} -> {after:.3f}, greedy agreement {agree:.1%}"
    )
    return {"loss_before": before, "loss_after": after, "agreement": agree}


def minibatch(tensors: tuple, size: int, gen: torch.Generator) -> tuple:
    """``size`` demonstrations drawn uniformly with replacement (all of them if fewer): the same
    rows of each of ``tensors`` (observations, actions, ...; a None stays None)."""
    n = len(tensors[0])
    if size <= 0 or size >= n:
        return tensors
    idx = torch.randint(n, (size,), generator=gen).to(tensors[0].device)
    return tuple(None if x is None else x[idx] for x in tensors)

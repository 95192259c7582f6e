"""Playing a policy: the one action rule and the one episode loop.

``choose_actions`` is how every caller turns actor logits into actions: argmax of pi (the
paper's inference protocol) or one draw from ``pi = softmax(logits)`` with an explicit
generator. :class:`Policy` wraps an actor with that rule (the trainer, evaluation, the
reproduction, rendering and the policy server all act through it). ``rollout`` plays one
episode in every environment of an :class:`~qmarl.run.envpool.EnvPool` in lockstep and returns its
rounds; callbacks see the reset and every round (frames, checks), and ``remote`` replaces the
in-process actor (a policy server).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from qmarl.errors import QmarlError
from qmarl.models.nets import RandomActor
from qmarl.run.envpool import EnvPool

__all__ = ["Episode", "Policy", "Round", "choose_actions", "rollout"]


def choose_actions(
    logits: torch.Tensor, greedy: bool, generator: torch.Generator | None
) -> torch.Tensor:
    """Actions (B,) on the CPU for logits (B, A): ``argmax_a pi(a | z)`` when ``greedy``, else
    one sample of ``pi = softmax(logits)`` (computed in float64) drawn with ``generator``."""
    if greedy:
        return logits.argmax(dim=-1).cpu()
    probs = torch.softmax(logits.double().cpu(), dim=-1)
    return torch.multinomial(probs, 1, generator=generator)[:, 0]


class Policy:
    """The decentralised part: a shared actor mapping each agent's observation to an action.

    The random walk (Comp4) samples even when asked for greedy actions: its argmax would be a
    constant action.
    """

    def __init__(
        self, actor: torch.nn.Module, device: str = "cpu", generator: torch.Generator | None = None
    ):
        self.actor, self.device = actor, torch.device(device)
        self.generator = generator or torch.Generator().manual_seed(0)
        self.always_samples = isinstance(actor, RandomActor)

    @torch.no_grad()
    def logits(self, obs: np.ndarray) -> torch.Tensor:
        """The actor's logits (B, A) for observations (B, O)."""
        return self.actor(torch.as_tensor(obs, dtype=torch.float32, device=self.device))

    def choose(self, logits: torch.Tensor, greedy: bool) -> np.ndarray:
        """:func:`choose_actions` with this policy's generator and its random-walk rule."""
        return choose_actions(logits, greedy and not self.always_samples, self.generator).numpy()

    def act(self, obs: np.ndarray, greedy: bool) -> np.ndarray:
        """Actions for a batch of observations: argmax of pi (evaluation) or a sample (training)."""
        return self.choose(self.logits(obs), greedy)


@dataclass
class Round:
    """One decision round of the pool's K environments (N agents each)."""

    obs: np.ndarray
    """(K, N, O) the observations the actions were chosen on"""
    states: np.ndarray
    """(K, S) the states ``s_t`` before the round"""
    actions: np.ndarray
    """(K, N) the actions taken"""
    rewards: np.ndarray
    """(K,) the shared rewards ``r_t``"""
    next_obs: np.ndarray
    """(K, N, O) the observations after the round"""
    next_states: np.ndarray
    """(K, S) the states ``s_{t+1}``"""
    dones: np.ndarray
    """(K,) whether the episode ended with this round"""
    infos: list[dict]
    """per environment: the first agent's infos plus ``reward_shares`` (see ``EnvPool.step``)"""

    @property
    def shares(self) -> np.ndarray:
        """(K, N) each agent's share of the shared reward."""
        return np.array([info["reward_shares"] for info in self.infos])

    @property
    def terms(self) -> np.ndarray:
        """(K, N, 4) each agent's share split into eq. 6's weighted terms (quality, delay,
        balance, warehouse), where the environment reports them (``credit = "factors"``)."""
        try:
            return np.array([info["reward_terms"] for info in self.infos])
        except KeyError:
            raise QmarlError(
                "credit = factors needs infos[agent]['reward_terms'] from the environment; "
                "this environment does not report them"
            ) from None


@dataclass
class Episode:
    """One episode of every environment of a pool, round by round."""

    rounds: list[Round]

    def stacked(self, key: str) -> np.ndarray:
        """(T, ...) one field of :class:`Round` (or ``shares``) stacked over the rounds."""
        return np.stack([getattr(r, key) for r in self.rounds])

    def total_reward(self, env: int = 0) -> float:
        """The sum of environment ``env``'s shared rewards, added round by round."""
        return sum(float(r.rewards[env]) for r in self.rounds)

    @property
    def final_infos(self) -> list[dict]:
        """The infos of the last round (they hold ``infos["factory"]["episode"]``)."""
        return self.rounds[-1].infos


def rollout(
    pool: EnvPool,
    policy: Policy | None,
    seeds: list[int],
    greedy: bool = False,
    *,
    remote: Callable[[np.ndarray], np.ndarray] | None = None,
    options: dict | None = None,
    on_reset: Callable[[np.ndarray], None] | None = None,
    on_round: Callable[[Round], None] | None = None,
    timing: dict | None = None,
) -> Episode:
    """Play one episode in each environment of ``pool`` (reset with ``seeds`` and ``options``).

    Every round, one batched call chooses every agent's action in every environment:
    ``policy.act(obs, greedy)``, or ``remote(obs (K N, O)) -> actions (K N,)`` when given.
    ``on_reset(obs)`` runs after the reset, ``on_round(round)`` after every round (it may
    raise to stop the episode). ``timing["env"]`` and ``timing["actor"]`` accumulate the
    seconds spent stepping environments and choosing actions.
    """
    t0 = time.perf_counter()
    obs, states = pool.reset(seeds, options)
    if timing is not None:
        timing["env"] += time.perf_counter() - t0
    if on_reset is not None:
        on_reset(obs)
    act = remote if remote is not None else (lambda flat: policy.act(flat, greedy=greedy))
    if remote is None and getattr(policy.actor, "plans", False):  # qmarl.models.lookahead
        envs = pool.local_envs()

        def act(flat: np.ndarray) -> np.ndarray:
            obs = flat.reshape(pool.n_envs, pool.n_agents, -1)
            return np.concatenate([policy.actor.plan(e, o) for e, o in zip(envs, obs, strict=True)])

    rounds: list[Round] = []
    done = np.zeros(pool.n_envs, bool)
    while not done.all():
        t0 = time.perf_counter()
        flat = obs.reshape(-1, pool.obs_dim)
        actions = np.asarray(act(flat)).reshape(pool.n_envs, pool.n_agents)
        t1 = time.perf_counter()
        next_obs, next_states, rewards, done, infos = pool.step(actions)
        if timing is not None:
            timing["actor"] += t1 - t0
            timing["env"] += time.perf_counter() - t1
        rounds.append(Round(obs, states, actions, rewards, next_obs, next_states, done, infos))
        if on_round is not None:
            on_round(rounds[-1])
        obs, states = next_obs, next_states
    return Episode(rounds)

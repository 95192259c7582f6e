"""``planner``: a non-learning ceiling that looks ahead in the environment itself.

Every round it searches the joint action ``a = (a^1, ..., a^N)`` that maximises the expected
discounted return of the next ``depth + 1`` rounds,

    Q(s, a) = E[ r(s, a) + sum_{h=1..depth} gamma^h r(s_h, rule(z_h)) ],

where the rounds after the first are played by the hand rule (:class:`qmarl.models.nets.RuleActor`,
the *base policy* of a rollout algorithm) and the expectation is a mean over ``samples`` sampled
futures (common random numbers: every candidate sees the same sampled draws). The search is
coordinate ascent from the rule's own joint action: for each AMR in turn every one of its
actions is tried with the others fixed, the best kept, for at most ``passes`` passes. So the
planner is never worse than the rule on its own sampled futures, and any gain over the rule
measures how much a policy could still win by coordination and look-ahead.

With ``margin`` > 0 an AMR's action is changed only for a gain in ``Q`` above it,

    a^n <- a'  only if  Q(s, a') > Q(s, a) + margin,

so near-ties (actions a few sampled futures cannot tell apart) keep the base rule's choice:
the plan is then a steadier function of the state. That is for the planner as a *teacher*
(:mod:`qmarl.learn.teacher`): at margin 0 it chooses the same action for an AMR on the same state
with other sampled futures 61 % of the time, and a clone of such labels spreads its probability
over the near-ties (docs/learning.md, "Round 9").

It sees the whole state (the environment's ``snapshot()``) but not the future: the sampled
futures come from its own seeded generator (``restore(snapshot, seed)``), never from the
episode's draws. It needs the environments in-process (``workers = 0``), and each planned
round costs ``samples * (depth + 1) * (1 + passes * N * (A - 1))`` environment steps at most:
it is a reference for results tables (like ``rule``), not a policy one would deploy or serve.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from qmarl.errors import QmarlError
from qmarl.models.nets import RuleActor

__all__ = ["PlannerActor"]


class PlannerActor(nn.Module):
    """The ``planner`` scheme (see the module docstring). ``plan(env, obs)`` chooses a round's
    joint action; it has no parameters and no logits of its own."""

    plans = True  # qmarl.run.rollout asks it for joint actions through plan(env, obs)

    def __init__(
        self,
        rule: RuleActor,
        n_actions: int,
        samples: int,
        depth: int,
        passes: int,
        gamma: float,
        seed: int,
        margin: float = 0.0,
    ):
        super().__init__()
        for name, v, lo in (("samples", samples, 1), ("depth", depth, 0), ("passes", passes, 1)):
            if v < lo:
                raise QmarlError(f"planner: {name} must be >= {lo}, got {v}")
        if not 0.0 <= gamma <= 1.0:
            raise QmarlError(f"planner: gamma must be in [0, 1], got {gamma}")
        if not 0.0 <= margin < float("inf"):
            raise QmarlError(f"planner: margin must be a finite number >= 0, got {margin}")
        self.rule, self.n_actions = rule, n_actions
        self.samples, self.depth, self.passes, self.gamma = samples, depth, passes, gamma
        self.margin = float(margin)  # the least gain in Q that changes an AMR's action
        self.rng = np.random.default_rng(seed)
        self.steps = 0  # environment steps spent looking ahead (a cost, never a result)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        raise QmarlError(
            "the planner looks ahead in its environment: it acts only in qmarl's rollouts "
            "(train, evaluate, reproduce), not from an observation alone (e.g. a policy server)"
        )

    def plan(self, env, obs: np.ndarray) -> np.ndarray:
        """The joint action (N,) for ``env``'s current round, whose observations are ``obs``
        (N, O); ``env`` is left exactly as it was."""
        snap = env.snapshot()
        seeds = self._futures()
        best = self.rule.choose(obs).astype(int)
        best_q = self._q(env, snap, seeds, best)
        for _ in range(self.passes):
            improved = False
            for k in range(len(best)):
                for a in range(self.n_actions):
                    if a == best[k]:
                        continue
                    joint = best.copy()
                    joint[k] = a
                    q = self._q(env, snap, seeds, joint)
                    if q > best_q + max(self.margin, 1e-12):
                        best, best_q, improved = joint, q, True
            if not improved:
                break
        env.restore(snap)
        return best

    def _futures(self) -> list[int]:
        """The seeds of one round's ``samples`` sampled futures, the next draws of ``rng``."""
        return [int(s) for s in self.rng.integers(0, 2**63 - 1, self.samples)]

    def skip(self, rounds: int) -> None:
        """Draw what ``rounds`` calls of :meth:`plan` would draw, so that a planner fresh from
        its seed continues where one that planned ``rounds`` rounds stands (the teacher's
        episodes played in several processes: ``qmarl.learn.teacher``)."""
        for _ in range(rounds):
            self._futures()

    def _q(self, env, snap: dict, seeds: list[int], joint: np.ndarray) -> float:
        """``Q(s, joint)``: the mean over the sampled futures of the discounted return of
        ``joint`` now and the rule for ``depth`` rounds after it."""
        agents = env.possible_agents
        first = agents[0]
        total = 0.0
        for seed in seeds:
            env.restore(snap, seed=seed)
            actions = joint
            ret, disc = 0.0, 1.0
            for h in range(self.depth + 1):
                obs, rewards, terms, truncs, _ = env.step(
                    {a: int(actions[n]) for n, a in enumerate(agents)}
                )
                self.steps += 1
                ret += disc * float(rewards[first])
                disc *= self.gamma
                if terms[first] or truncs[first] or h == self.depth:
                    break
                actions = self.rule.choose(np.stack([obs[a] for a in agents]))
            total += ret
        return total / len(seeds)

"""A tiny deterministic multi-agent problem with a known best joint action (for tests/demos).

Each of N agents sees its index in binary (padded to ``obs_dim``) and the time ``t / T``; the
shared reward per step is the number of agents whose action equals their target action
``targets[n]``. The optimal return is ``N * T``. Same PettingZoo ``ParallelEnv`` API (and
``state()``) as the factory, so the trainer cannot tell them apart.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from qmarl.metrics import EPISODE_KEYS

__all__ = ["TargetGame"]


class TargetGame(ParallelEnv):
    metadata = {"render_modes": [], "name": "target_game_v0"}

    def __init__(
        self,
        n_agents: int = 2,
        n_actions: int = 8,
        horizon: int = 4,
        obs_dim: int = 8,
        targets=None,
    ):
        self.n, self.n_actions, self.horizon, self.obs_dim = n_agents, n_actions, horizon, obs_dim
        self.targets = (
            list(targets)
            if targets is not None
            else [(3 + 5 * k) % n_actions for k in range(n_agents)]
        )
        self.possible_agents = [f"agent{k}" for k in range(n_agents)]
        self.agents: list[str] = []
        self._obs = spaces.Box(0.0, 1.0, (obs_dim,), np.float32)
        self._act = spaces.Discrete(n_actions)
        self.state_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.t = 0

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act

    @property
    def optimal_return(self) -> float:
        return float(self.n * self.horizon)

    def _observations(self):
        bits = max(1, int(np.ceil(np.log2(self.n))))
        out = {}
        for k, a in enumerate(self.possible_agents):
            o = np.zeros(self.obs_dim, np.float32)
            o[:bits] = [(k >> (bits - 1 - b)) & 1 for b in range(bits)]
            o[-1] = self.t / self.horizon
            out[a] = o
        return out

    def reset(self, seed=None, options=None):
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def state(self):
        return np.array([self.t / self.horizon, 0.5], np.float32)

    def step(self, actions):
        hits = sum(int(actions[a]) == self.targets[k] for k, a in enumerate(self.possible_agents))
        self.t += 1
        done = self.t >= self.horizon
        agents = list(self.agents)
        if done:
            self.agents = []
        episode = dict.fromkeys(EPISODE_KEYS, 0)
        info = {"factory": {"episode": episode}}
        return (
            self._observations(),
            {a: float(hits) for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            {a: info for a in agents},
        )

"""The one action rule and the one episode loop (qmarl.run.rollout), on the toy target game."""

import os
import time

import numpy as np
import pytest
import torch

from qmarl.errors import QmarlError
from qmarl.models.nets import RandomActor
from qmarl.run.envpool import EnvPool
from qmarl.run.rollout import Policy, choose_actions, rollout
from qmarl.run.toy_env import TargetGame


def test_choose_actions_greedy_is_argmax_and_sampled_follows_pi_with_its_generator():
    logits = torch.tensor([[0.0, 2.0, -1.0], [3.0, 0.0, 0.0]])
    assert choose_actions(logits, True, None).tolist() == [1, 0]
    draws = [
        choose_actions(logits, False, torch.Generator().manual_seed(s)).tolist() for s in range(400)
    ]
    same_seed = choose_actions(logits, False, torch.Generator().manual_seed(7)).tolist()
    assert same_seed == draws[7]
    freq = np.mean([d[0] == 1 for d in draws])  # pi(1 | row 0) = e^2 / (1 + e^2 + e^-1) = 0.844
    assert abs(freq - 0.844) < 0.06


def test_the_random_walk_samples_even_when_greedy():
    policy = Policy(RandomActor(4, 8), generator=torch.Generator().manual_seed(3))
    actions = policy.act(np.zeros((64, 4), np.float32), greedy=True)
    assert len(set(actions.tolist())) > 4


class _Target(torch.nn.Module):
    """Logits that favour each agent's target action of the toy game (index from the bits)."""

    def __init__(self, game: TargetGame):
        super().__init__()
        self.targets = torch.tensor(game.targets)

    def forward(self, obs):
        index = (obs[:, 0] > 0.5).long()
        return torch.nn.functional.one_hot(self.targets[index], 8).float() * 5.0


def test_rollout_plays_one_episode_per_env_in_lockstep_with_callbacks():
    game = TargetGame(n_agents=2, horizon=4)
    seen = {"resets": 0, "rounds": 0}

    def on_reset(obs):
        seen["resets"] += 1
        assert obs.shape == (3, 2, 8)

    def on_round(r):
        seen["rounds"] += 1

    timing = {"env": 0.0, "actor": 0.0}
    with EnvPool(lambda: TargetGame(n_agents=2, horizon=4), 3, 0) as pool:
        ep = rollout(
            pool,
            Policy(_Target(game)),
            [0, 1, 2],
            greedy=True,
            on_reset=on_reset,
            on_round=on_round,
            timing=timing,
        )
        remote = rollout(pool, None, [0, 1, 2], remote=lambda flat: np.full(len(flat), 7))
    assert seen == {"resets": 1, "rounds": 4} and len(ep.rounds) == 4
    assert ep.stacked("actions").shape == (4, 3, 2) and ep.stacked("shares").shape == (4, 3, 2)
    assert ep.stacked("dones")[:, 0].tolist() == [False, False, False, True]
    assert np.array_equal(ep.rounds[1].obs, ep.rounds[0].next_obs)
    assert ep.total_reward(1) == game.optimal_return  # greedy on the target logits: every hit
    assert remote.total_reward() == 0.0  # action 7 is no agent's target
    assert timing["env"] > 0 and timing["actor"] > 0


class _Stalls(TargetGame):
    """A toy game whose step sleeps for an hour (``hang``) or ends its process."""

    def __init__(self, hang: bool):
        super().__init__()
        self.hang = hang

    def step(self, actions):
        if self.hang:
            time.sleep(3600)
        os._exit(3)


@pytest.mark.parametrize(
    "hang,how", [(True, "hung \\(no answer in 2 s"), (False, "died \\(exit code 3")]
)
def test_a_local_worker_that_hangs_or_dies_stops_with_one_line(hang, how):
    pool = EnvPool(lambda: _Stalls(hang), 2, 2, worker_timeout=2.0)
    try:
        pool.reset([0, 1])
        actions = np.zeros((2, pool.n_agents), np.int64)
        with pytest.raises(
            QmarlError, match=f"local environment worker 0 .*{how}.*--resume"
        ) as err:
            pool.step(actions)
        assert "\n" not in str(err.value)
        assert pool.worker_pids() == []  # the workers are gone, none left running
    finally:
        pool.close()

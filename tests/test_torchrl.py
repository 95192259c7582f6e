"""TorchRL interop: the factory wrapped in TorchRL's own PettingZoo wrapper, as a user would."""

import pytest

import factory3d

torchrl = pytest.importorskip(
    "torchrl", reason="torchrl is not installed (pip install -c constraints.txt -e '.[rl]')"
)

from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

# TorchRL warns that it is tested against an older PettingZoo; this test is the check.
pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")


@pytest.mark.parametrize(
    "scenario,n_amrs,drive",
    [("lcd_factory", 3, "planar"), ("lcd_factory_xl", 5, "planar"), ("lcd_factory", 6, "abstract")],
)
def test_pettingzoo_wrapper_groups_the_fleet_as_one_amr_group(scenario, n_amrs, drive):
    env = factory3d.make_env(
        scenario, n_amrs=n_amrs, episode_rounds=3, drive=drive, physics_cache="off", seed=0
    )
    agents = list(env.possible_agents)
    wrapped = PettingZooWrapper(env=env, return_state=True, categorical_actions=True, seed=0)

    # TorchRL groups agents by the name before the last underscore: one shared group.
    assert wrapped.group_map == {"amr": agents}
    assert agents == [f"amr_{k}" for k in range(n_amrs)]

    check_env_specs(wrapped, seed=0)

    td = wrapped.rollout(5, break_when_any_done=True)
    rounds = 3  # the episode ends after episode_rounds, before the 5-step cap
    assert td.batch_size == (rounds,)
    obs_dim = env.observation_space(agents[0]).shape[0]
    assert td["amr", "observation"].shape == (rounds, n_amrs, obs_dim)
    assert td["amr", "action"].shape == (rounds, n_amrs)
    assert int(td["amr", "action"].max()) < env.action_space(agents[0]).n
    assert td["state"].shape == (rounds, env.state_space.shape[0])
    reward = td["next", "amr", "reward"]
    assert reward.shape == (rounds, n_amrs, 1)
    assert bool((reward <= 0).all())  # the paper's reward is never positive (eq. 6)
    assert bool((reward == reward[:, :1]).all())  # one shared reward per round
    assert bool(td["next", "done"][-1]) and not bool(td["next", "done"][:-1].any())

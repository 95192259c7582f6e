"""The PettingZoo environment: API conformance, determinism, validation, the paper's model."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from factory3d import ActionError, ScenarioError, make_env
from factory3d.env.factory_env import TABLE4

CONFIGS = [
    ("lcd_factory", "planar", None),
    ("lcd_factory", "wheels", 3),
    ("lcd_factory_xl", "planar", 12),
    ("lcd_factory_xl", "wheels", 3),
]


@pytest.mark.parametrize("scenario,drive,n", CONFIGS)
def test_pettingzoo_parallel_api(scenario, drive, n):
    env = make_env(scenario, drive=drive, n_amrs=n, episode_rounds=3)
    parallel_api_test(env, num_cycles=3)


@pytest.mark.parametrize("scenario,drive,n", CONFIGS)
def test_pettingzoo_seed_test(scenario, drive, n):
    parallel_seed_test(
        lambda: make_env(scenario, drive=drive, n_amrs=n, episode_rounds=2), num_cycles=1
    )


def test_pettingzoo_seed_test_with_the_physics_cache_cold_then_warm(tmp_path):
    # the seed test's first environment simulates and stores what its second looks up: infos
    # must not say which (cold), nor differ when both look up (warm)
    path = str(tmp_path / "rounds.sqlite")
    for _ in ("cold", "warm"):
        parallel_seed_test(
            lambda: make_env("lcd_factory", n_amrs=3, episode_rounds=3, physics_cache=path),
            num_cycles=3,
        )
    env = make_env("lcd_factory", n_amrs=3, physics_cache=path)
    assert len(env.physics.cache) > 0  # the cache was in play


def test_spaces_follow_the_scenario():
    small, big = make_env("lcd_factory"), make_env("lcd_factory_xl")
    assert small.observation_space("amr_0").shape == (3 + 1 + 2 + 2,)  # 8 qubits for the actor
    assert small.state_space.shape == (2 * 6 + 2 + 2,)  # 16 entries: 8 dense-encoded qubits
    assert small.action_space("amr_0").n == 2 * 2 * 2
    assert big.observation_space("amr_11").shape == (4 + 1 + 3 + 2,)
    assert big.action_space("amr_0").n == 3 * 2 * 2 and big.state_space.shape == (2 * 12 + 3 + 2,)
    assert small.observation_space("amr_0") is small.observation_space("amr_5")


def test_decode_action_round_trips():
    env = make_env("lcd_factory", quantity_levels=3)
    seen = set()
    for a in range(env.n_actions):
        i, qty, q = env.decode_action(a)
        level = int(np.flatnonzero(env.levels == qty)[0])
        assert env.encode_action(i, level, q) == a
        seen.add((i, level, q))
    assert len(seen) == 2 * 3 * 2
    with pytest.raises(ActionError, match="out of range"):
        env.decode_action(12)


def _run(env, actions, steps):
    out = []
    for _ in range(steps):
        out.append(env.step(dict(actions)))
    return out


def test_same_seed_same_episode():
    def episode():
        env = make_env("lcd_factory", seed=3, episode_rounds=3)
        obs, _ = env.reset(seed=11)
        rng = np.random.default_rng(5)
        trace = [obs]
        while env.agents:
            step = env.step({a: int(rng.integers(env.n_actions)) for a in env.agents})
            trace.append(step)
        return trace

    a, b = episode(), episode()
    assert repr(a) == repr(b)


def test_invalid_actions_raise_and_leave_the_state_unchanged():
    env = make_env("lcd_factory", seed=0)
    env.reset(seed=0)
    before, obs_before = env.state().copy(), env._observations()
    good = {a: 0 for a in env.agents}
    for bad, pattern in [
        (good | {"amr_0": 8}, "out of range"),
        (good | {"amr_0": -1}, "out of range"),
        (good | {"amr_9": 0}, "unknown agent id 'amr_9'"),
        ({a: 0 for a in env.agents[1:]}, "missing action for agent 'amr_0'"),
        (good | {"amr_2": 1.5}, "must be an integer"),
        ([0] * 6, "must be a dict"),
    ]:
        with pytest.raises(ActionError, match=pattern):
            env.step(bad)
    assert np.array_equal(env.state(), before) and env.t == 0
    assert all(np.array_equal(obs_before[a], env._observations()[a]) for a in env.agents)


def test_bad_options_are_refused():
    with pytest.raises(ScenarioError, match="unknown environment option 'n_robots'"):
        make_env("lcd_factory", n_robots=3)
    with pytest.raises(ScenarioError, match="drive must be"):
        make_env("lcd_factory", drive="tracks")


def test_quality_control_raises_precision_to_100_and_adds_tau_qual():
    env = make_env("lcd_factory", seed=1, precisions=(0.619,))
    env.reset(seed=1)
    qc = {a: env.encode_action(0, 0, 1 if k % 2 else 0) for k, a in enumerate(env.agents)}
    _, _, _, _, infos = env.step(qc)
    for k, agent in enumerate(env.possible_agents):
        info = infos[agent]
        expected = -(info["travel_time"] / env.tau_ref + 3.0 * (k % 2))
        assert np.isclose(info["u_d"], expected)
        if k % 2:
            assert info["precision"] == 100.0
        else:
            assert info["precision"] < 100.0


def test_congestion_costs_delay():
    def mean_delay(dests, n=None):
        env = make_env("lcd_factory", seed=0, n_amrs=n)
        env.reset(seed=0)
        _, _, _, _, infos = env.step(
            {a: env.encode_action(d, 0, 0) for a, d in zip(env.agents, dests, strict=True)}
        )
        return np.mean([infos[a]["u_d"] for a in env.agents]), np.mean(
            [infos[a]["wait_time"] for a in env.agents]
        )

    alone_w1, _ = mean_delay([0], n=1)
    all_w1, wait_all_w1 = mean_delay([0] * 6)
    all_w2, _ = mean_delay([1] * 6)
    split, wait_split = mean_delay([0, 1] * 3)
    assert all_w2 < split  # u^d is negative: all six at the far dock cost more than a split
    assert all_w1 < 1.3 * alone_w1  # six at the near dock queue: 30 % more delay than one alone
    # six queued at one dock wait longer than a split (13.8 s against 9.4 s per AMR; the split's
    # W2-bound robots cross the W1-bound ones north of the bays and wait for each other)
    assert wait_all_w1 > 1.3 * wait_split


def test_infos_carry_table_iv_metrics_and_episode_totals():
    env = make_env("lcd_factory", seed=2, episode_rounds=2)
    env.reset(seed=2)
    rewards = []
    while env.agents:
        _, rew, term, trunc, infos = env.step({a: 5 for a in env.agents})
        rewards.append(rew["amr_0"])
        assert all(r == rew["amr_0"] and r <= 0 for r in rew.values())
    fac = infos["amr_0"]["factory"]
    for key in (*TABLE4, "sim_time", "timed_out"):
        assert key in fac
    ep = fac["episode"]
    assert np.isclose(ep["total_reward"], sum(rewards))
    assert all(trunc.values()) and not any(term.values()) and env.agents == []
    assert {"travel_time", "wait_time", "robot_contacts", "distance"} <= set(infos["amr_3"])

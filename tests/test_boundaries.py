"""The seams between the packages: what factory3d reports is what qmarl reads."""

import numpy as np

import factory3d
from qmarl.metrics import EPISODE_KEYS, ROUND_KEYS, TABLE4_KEYS, TABLE4_LABELS


def test_table_iv_keys_are_the_same_list_in_both_packages():
    assert tuple(factory3d.TABLE4) == TABLE4_KEYS == tuple(TABLE4_LABELS)


def test_env_infos_carry_every_key_the_learner_reads():
    env = factory3d.make_env("lcd_factory", seed=3, episode_rounds=2)
    env.reset(seed=3)
    rounds = []
    while env.agents:
        *_, infos = env.step({a: 3 for a in env.agents})
        rounds.append(infos)
    for infos in rounds:
        for agent, info in infos.items():
            missing = set(ROUND_KEYS) - set(info["factory"])
            assert not missing, (agent, missing)
    episode = rounds[-1]["amr_0"]["factory"]["episode"]
    assert not set(EPISODE_KEYS) - set(episode)
    # every Table IV total is a finite number the learner can average
    assert all(np.isfinite(float(episode[k])) for k in TABLE4_KEYS)

"""The factory is learnable: a short run of a default config beats the random walk.

Slow: it trains 800 physics rounds of comp1 (the quantum actor with a classical critic; measured
with its CLI default's actor, trainable input and output scaling: greedy -19.2 and sampled -19.6
against the random walk's -32.3 over the same 10 held-out ten-round episodes); the exact round
cache in a temporary file keeps the evaluation cheap.
proposed needs more than this budget with the default config (-36.4 / -34.1 here, -31.1 / -26.6
after three times as many rounds; docs/learning.md has its 300-episode results). Everything is
seeded, so the numbers are the same on every run.
"""

import numpy as np
import pytest

from qmarl.cli.common import env_factory
from qmarl.config import load_config
from qmarl.learn.trainer import Trainer
from qmarl.run.evaluate import evaluate_policy


@pytest.mark.slow
def test_default_comp1_beats_the_random_walk_after_a_short_run(tmp_path):
    cfg = load_config("configs/comp1.toml")
    # the plain learner: with its default rule prior it would start near the rule
    cfg.model = cfg.model | {"comp1": cfg.model["comp1"] | {"prior": "none"}}
    cfg.teacher = "none"  # and without the planner as its teacher
    cfg.updates, cfg.envs, cfg.seed = 40, 2, 0  # 80 ten-round episodes
    cfg.env = cfg.env | {"episode_rounds": 10}
    env_fn = env_factory(cfg, physics_cache=str(tmp_path / "rounds.sqlite"))
    trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
    trainer.train()
    results = {}
    for name, actor in (("comp1", trainer.actor), ("comp4", None)):
        if actor is None:
            from qmarl.models.nets import RandomActor

            actor = RandomActor(8, 8)
        for greedy in (True, False):
            eps = evaluate_policy(actor, env_fn, episodes=10, seed=0, greedy=greedy)
            results[name, greedy] = np.mean([e["total_reward"] for e in eps])
    random_walk = results["comp4", True]
    assert results["comp1", True] > random_walk + 5, results
    assert results["comp1", False] > random_walk + 5, results


def test_rule_beats_the_random_walk_on_every_held_out_episode(tmp_path):
    cfg = load_config("configs/rule.toml")
    cfg.env = cfg.env | {"episode_rounds": 6}
    env_fn = env_factory(cfg, physics_cache=str(tmp_path / "rounds.sqlite"))
    from qmarl.learn.trainer import build_models
    from qmarl.models.nets import RandomActor
    from qmarl.run.envpool import env_sizes

    env = env_fn()
    rule, _, _ = build_models(cfg, env_sizes(env))
    env.close()
    ours = evaluate_policy(rule, env_fn, episodes=4, seed=1)
    rand = evaluate_policy(RandomActor(8, 8), env_fn, episodes=4, seed=1)
    for a, b in zip(ours, rand, strict=True):
        assert a["total_reward"] > b["total_reward"]

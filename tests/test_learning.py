"""The factory is learnable: a short run of the default config beats the random walk.

Slow: it trains 800 physics rounds (measured: greedy -23.3 and sampled -25.1 against the
random walk's -32.5 over the same 10 held-out ten-round episodes); the exact round cache in a
temporary file keeps the evaluation cheap. Everything is seeded, so the numbers are the same on every run.
"""

import numpy as np
import pytest

from qmarl.cli.common import env_factory
from qmarl.config import load_config
from qmarl.ctde import Trainer
from qmarl.evaluate import evaluate_policy


@pytest.mark.slow
def test_default_proposed_beats_the_random_walk_after_a_short_run(tmp_path):
    cfg = load_config("configs/proposed.toml")
    cfg.episodes, cfg.envs, cfg.seed = 40, 2, 0  # 80 ten-round episodes
    cfg.env = cfg.env | {"episode_rounds": 10}
    env_fn = env_factory(cfg, physics_cache=str(tmp_path / "rounds.sqlite"))
    trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
    trainer.train()
    results = {}
    for name, actor in (("proposed", trainer.actor), ("comp4", None)):
        if actor is None:
            from qmarl.nets import RandomActor

            actor = RandomActor(8, 8)
        for greedy in (True, False):
            eps = evaluate_policy(actor, env_fn, episodes=10, seed=0, greedy=greedy)
            results[name, greedy] = np.mean([e["total_reward"] for e in eps])
    random_walk = results["comp4", True]
    assert results["proposed", True] > random_walk + 5, results
    assert results["proposed", False] > random_walk + 5, results


def test_rule_beats_the_random_walk_on_every_held_out_episode(tmp_path):
    cfg = load_config("configs/rule.toml")
    cfg.env = cfg.env | {"episode_rounds": 6}
    env_fn = env_factory(cfg, physics_cache=str(tmp_path / "rounds.sqlite"))
    from qmarl.ctde import build_models
    from qmarl.envpool import env_sizes
    from qmarl.nets import RandomActor

    env = env_fn()
    rule, _, _ = build_models(cfg, env_sizes(env))
    env.close()
    ours = evaluate_policy(rule, env_fn, episodes=4, seed=1)
    rand = evaluate_policy(RandomActor(8, 8), env_fn, episodes=4, seed=1)
    for a, b in zip(ours, rand, strict=True):
        assert a["total_reward"] > b["total_reward"]

"""Look-ahead in the environment (snapshot/restore), the planner ceiling, the rule prior."""

import numpy as np
import pytest
import torch

from factory3d import make_env
from qmarl.config import TrainConfig
from qmarl.errors import ConfigError, QmarlError
from qmarl.learn.trainer import build_models
from qmarl.models.nets import count_parameters
from qmarl.models.schemes import get_scheme
from qmarl.run.envpool import EnvPool
from qmarl.run.evaluate import evaluate_policy

SIZES = (6, 8, 16, 8)  # the default plan: 6 AMRs, observation 8, state 16, 8 actions


def abstract_env(**kw):
    return make_env("lcd_factory", drive="abstract", **({"episode_rounds": 6} | kw))


def play(env, actions_of_round, seed=3, detours=None):
    """Rewards and observations of one episode; ``detours(env, t)`` may step and restore."""
    obs, _ = env.reset(seed=seed)
    out = []
    for t in range(env.horizon):
        if detours is not None:
            detours(env, t)
        acts = {a: int(actions_of_round[t, k]) for k, a in enumerate(env.possible_agents)}
        obs, rew, _, _, infos = env.step(acts)
        out.append(
            (rew["amr_0"], np.stack(list(obs.values())), env.state(), infos["amr_0"]["factory"])
        )
    return out


def test_restore_puts_the_episode_back_to_the_same_bits():
    env = abstract_env()
    acts = np.random.default_rng(0).integers(0, env.n_actions, (env.horizon, env.n))

    def detours(env, t):  # try two other rounds, one of them with a sampled future, and undo
        snap = env.snapshot()
        for seed in (None, 17):
            env.restore(snap, seed=seed)
            env.step({a: (t + k) % env.n_actions for k, a in enumerate(env.possible_agents)})
        env.restore(snap)

    straight, detoured = play(env, acts), play(env, acts, detours=detours)
    for (r1, o1, s1, f1), (r2, o2, s2, f2) in zip(straight, detoured, strict=True):
        assert r1 == r2 and np.array_equal(o1, o2) and np.array_equal(s1, s2)
        assert f1 == f2 or repr(f1) == repr(f2)


def test_a_seeded_restore_samples_a_future_of_its_own():
    env = abstract_env()
    env.reset(seed=5)
    snap = env.snapshot()
    acts = {a: 4 for a in env.possible_agents}
    rewards = {}
    for seed in (None, 1, 1, 2):
        env.restore(snap, seed=seed)
        env.step(acts)
        rewards.setdefault(seed, []).append(env.state().copy())
    assert np.array_equal(rewards[1][0], rewards[1][1])  # the same seed, the same future
    assert not np.array_equal(rewards[1][0], rewards[2][0])
    assert not np.array_equal(rewards[None][0], rewards[1][0])  # not the episode's own draws


def test_planner_never_scores_its_choice_below_the_rules_and_leaves_the_env_as_it_was():
    planner, _ = get_scheme("planner").build(SIZES, seed=0)
    env = abstract_env()
    obs, _ = env.reset(seed=2)
    obs = np.stack([obs[a] for a in env.possible_agents])
    before = env.snapshot()
    seeds_state = planner.rng.bit_generator.state
    joint = planner.plan(env, obs)
    after = env.snapshot()
    for key in ("c_amr", "p_amr", "c_wh"):
        assert np.array_equal(before[key], after[key])
    assert before["rng"] == after["rng"] and before["t"] == after["t"]
    # the same sampled futures as the plan used
    planner.rng.bit_generator.state = seeds_state
    seeds = [int(s) for s in planner.rng.integers(0, 2**63 - 1, planner.samples)]
    rule_joint = planner.rule.choose(obs)
    q_plan = planner._q(env, before, seeds, joint)
    q_rule = planner._q(env, before, seeds, rule_joint)
    assert q_plan >= q_rule
    assert joint.shape == (6,) and ((0 <= joint) & (joint < 8)).all()


def test_a_fresh_planner_that_skips_rounds_draws_what_one_that_planned_them_draws():
    planned, _ = get_scheme("planner").build(SIZES, seed=4, options={"depth": 0})
    env = abstract_env(episode_rounds=3)
    obs, _ = env.reset(seed=1)
    for _ in range(3):  # an episode of three planned rounds
        joint = planned.plan(env, np.stack([obs[a] for a in env.possible_agents]))
        obs, *_ = env.step({a: int(joint[k]) for k, a in enumerate(env.possible_agents)})
    fresh, _ = get_scheme("planner").build(SIZES, seed=4, options={"depth": 0})
    assert fresh.rng.bit_generator.state != planned.rng.bit_generator.state
    fresh.skip(3)
    assert fresh.rng.bit_generator.state == planned.rng.bit_generator.state


def test_a_margin_keeps_the_base_rules_choice_on_near_ties():
    """``margin``: an AMR leaves its action only for a gain in Q above it; so a margin above
    every gain plays the base rule, and a small one plays the rule on more AMRs than margin 0
    while still scoring its plan at least the rule's on the plan's own sampled futures."""
    env = abstract_env()
    obs, _ = env.reset(seed=2)
    obs = np.stack([obs[a] for a in env.possible_agents])
    snap, plans = env.snapshot(), {}
    for margin in (0.0, 0.05, 1e6):
        planner, _ = get_scheme("planner").build(SIZES, seed=0, options={"margin": margin})
        futures = planner.rng.bit_generator.state
        plans[margin] = planner.plan(env, obs)
        planner.rng.bit_generator.state = futures  # the plan's own sampled futures
        seeds = planner._futures()
        gain = planner._q(env, snap, seeds, plans[margin]) - planner._q(
            env, snap, seeds, planner.rule.choose(obs)
        )
        env.restore(snap)
        assert gain >= 0.0 and (gain > margin or gain == 0.0)
    rule = planner.rule.choose(obs)
    assert np.array_equal(plans[1e6], rule)
    assert not np.array_equal(plans[0.0], rule)  # this state has gains to take
    assert (plans[0.05] == rule).sum() > (plans[0.0] == rule).sum()  # a near-tie kept
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(QmarlError, match="margin must be a finite number >= 0"):
            get_scheme("planner").build(SIZES, seed=0, options={"margin": bad})


def test_planner_beats_the_rule_on_held_out_episodes():
    def evaluate(scheme):
        cfg = TrainConfig(scheme=scheme, env={"drive": "abstract", "episode_rounds": 8})
        actor, _, _ = build_models(cfg, list(SIZES))
        eps = evaluate_policy(actor, lambda: abstract_env(episode_rounds=8), episodes=3, seed=0)
        return np.mean([e["total_reward"] for e in eps])

    rule, planner = evaluate("rule"), evaluate("planner")
    assert planner > rule + 0.5, (planner, rule)


def test_planner_needs_its_environments_in_process_and_has_no_logits():
    planner, critic = get_scheme("planner").build(SIZES, seed=0)
    assert critic is None and count_parameters(planner) == 0
    with pytest.raises(QmarlError, match="not from an observation alone"):
        planner(torch.zeros(2, 8))
    with (
        EnvPool(abstract_env, 2, workers=1) as pool,
        pytest.raises(QmarlError, match="workers = 0"),
    ):
        pool.local_envs()
    with pytest.raises(QmarlError, match="samples must be >= 1"):
        get_scheme("planner").build(SIZES, seed=0, options={"samples": 0})


@pytest.mark.parametrize("scheme", ["proposed", "comp2"])
def test_rule_prior_adds_the_rules_agreement_and_no_parameter(scheme):
    base_opts = {"readout": "factored"}
    base, _ = get_scheme(scheme).build(SIZES, seed=0, options=base_opts, value_terms=4)
    prior, _ = get_scheme(scheme).build(
        SIZES, seed=0, options=base_opts | {"prior": "rule", "prior_weight": 2.0}, value_terms=4
    )
    rule, _ = get_scheme("rule").build(SIZES, seed=0)
    assert count_parameters(prior) == count_parameters(base)
    obs = torch.rand(7, 8, generator=torch.Generator().manual_seed(1))
    diff = (prior(obs) - base(obs)).detach()
    chosen = rule(obs).argmax(dim=1)
    # 2 per factor that agrees with the rule: 6 on the rule's action, 0 on one that agrees on none
    assert torch.allclose(diff[torch.arange(7), chosen], torch.full((7,), 6.0))
    assert torch.allclose(diff, 2.0 * torch.round(diff / 2.0), atol=1e-5)  # 0, 2, 4 or 6
    assert ((diff > -1e-5) & (diff < 6 + 1e-5)).all() and (diff.abs() < 1e-5).any()
    strong, _ = get_scheme(scheme).build(
        SIZES, seed=0, options=base_opts | {"prior": "rule", "prior_weight": 100.0}, value_terms=4
    )
    assert torch.equal(strong(obs).argmax(dim=1), chosen)


def test_rule_prior_refuses_bad_options():
    with pytest.raises(ConfigError, match="prior must be one of none, rule"):
        get_scheme("comp1").build(SIZES, seed=0, options={"prior": "planner"})
    with pytest.raises(ConfigError, match="prior_weight must be >= 0"):
        get_scheme("comp3").build(SIZES, seed=0, options={"prior": "rule", "prior_weight": -1.0})

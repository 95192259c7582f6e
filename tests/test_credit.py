"""Per-factor credit (``credit = "factors"``): each action factor is credited with the reward
terms it moves (qmarl.models.codec.FACTOR_CREDIT), against a critic that predicts every term."""

import functools

import pytest
import torch

from qmarl.config import TrainConfig
from qmarl.errors import ConfigError
from qmarl.learn.advantage import credit_matrix, factor_advantages, factor_log_probs, gae
from qmarl.learn.trainer import Trainer, build_models
from qmarl.models.codec import FACTOR_CREDIT, REWARD_TERMS, FactoryLayout
from qmarl.models.nets import count_parameters

SIZES = [6, 8, 16, 8]
LAYOUT = FactoryLayout.from_sizes(6, 8, 8)


def _factors_cfg(scheme: str, **kw) -> TrainConfig:
    return TrainConfig(
        scheme=scheme,
        advantage="gae",
        credit="factors",
        model={scheme: {"readout": "factored"}},
        **kw,
    )


def test_every_credited_term_is_a_reward_term_and_every_term_is_credited():
    m = credit_matrix()
    assert m.shape == (len(REWARD_TERMS), 3)
    assert all(t in REWARD_TERMS for terms in FACTOR_CREDIT.values() for t in terms)
    assert (m.sum(dim=1) > 0).all()  # no term is credited to nobody
    # the quantity does not move the trip, the destination not the AMR's own balance
    assert m[REWARD_TERMS.index("delay"), 1] == 0
    assert m[REWARD_TERMS.index("balance"), 0] == 0


@pytest.mark.parametrize("scheme", ["proposed", "comp1", "comp2", "comp3"])
def test_factor_log_probs_of_a_factored_actor_sum_to_the_joint_log_prob(scheme):
    actor, critic, _ = build_models(_factors_cfg(scheme), SIZES)
    obs = torch.rand(7, 8, generator=torch.Generator().manual_seed(1))
    log_pi = torch.log_softmax(actor(obs), dim=-1)
    actions = torch.arange(7) % 8
    parts = factor_log_probs(log_pi, actions, LAYOUT)
    assert parts.shape == (7, 3)
    joint = log_pi.gather(1, actions[:, None])[:, 0]
    torch.testing.assert_close(parts.sum(dim=1), joint, atol=1e-5, rtol=0)
    assert critic.n_terms == len(REWARD_TERMS)


def test_the_quantum_critic_reads_the_terms_on_more_qubits_without_more_parameters():
    plain, _, _ = build_models(TrainConfig(scheme="proposed"), SIZES)
    actor, critic, _ = build_models(_factors_cfg("proposed"), SIZES)
    assert count_parameters(actor) + count_parameters(critic) == 108
    s = torch.rand(3, 16, generator=torch.Generator().manual_seed(2))
    z = torch.rand(3, 6, 8)
    terms = critic.term_totals(s, z)
    assert terms.shape == (3, 4) and not torch.allclose(terms[:, 0], terms[:, 1])
    torch.testing.assert_close(critic(s, z), terms.sum(dim=1))


def _batch(t=5, k=2, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    dones = torch.zeros(t, k)
    dones[-1] = 1.0
    return {
        "obs": torch.rand(t, k, n, 8, generator=g),
        "next_obs": torch.rand(t, k, n, 8, generator=g),
        "states": torch.rand(t, k, 16, generator=g),
        "next_states": torch.rand(t, k, 16, generator=g),
        "dones": dones,
    }, -torch.rand(t, k, n, 4, generator=g)


@pytest.mark.parametrize("scheme", ["proposed", "comp2"])
def test_per_term_gae_sums_to_gae_on_the_shares(scheme):
    """GAE is linear in rewards and values: the terms' advantages add up to the share's."""
    _, critic, _ = build_models(_factors_cfg(scheme), SIZES)
    b, terms = _batch()
    adv_terms, ret_terms = gae(critic, b, terms, 0.99, 0.95)
    adv, ret = gae(critic, b, terms.sum(dim=-1), 0.99, 0.95)
    assert adv_terms.shape == terms.shape and ret_terms.shape == (5, 2, 4)
    # (float32: the values are up to beta_c = 35 per term, a few ulps of 1e-5 apart at most)
    torch.testing.assert_close(adv_terms.sum(dim=-1), adv, atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(ret_terms.sum(dim=-1), ret, atol=1e-5, rtol=1e-6)


def test_a_factor_is_blind_to_the_terms_it_does_not_move():
    _, critic, _ = build_models(_factors_cfg("proposed"), SIZES)
    b, terms = _batch(seed=3)
    noisy = terms.clone()
    noisy[..., REWARD_TERMS.index("delay")] += 5.0 * torch.randn(noisy.shape[:-1])
    before = factor_advantages(gae(critic, b, terms, 0.99, 0.95)[0])
    after = factor_advantages(gae(critic, b, noisy, 0.99, 0.95)[0])
    torch.testing.assert_close(after[..., 1], before[..., 1])  # quantity: unchanged
    assert not torch.allclose(after[..., 0], before[..., 0])  # destination: moved


def test_factors_credit_needs_a_factored_actor_and_gae():
    with pytest.raises(ConfigError, match="readout"):
        build_models(TrainConfig(scheme="proposed", advantage="gae", credit="factors"), SIZES)
    with pytest.raises(ConfigError, match="credit = factors needs advantage = gae"):
        TrainConfig(scheme="proposed", credit="factors").validate()


def test_factors_credit_trains_on_the_factory():
    import factory3d

    env_fn = functools.partial(factory3d.make_env, "lcd_factory", episode_rounds=3)
    weights = {}
    for credit in ("shares", "factors"):
        cfg = _factors_cfg("proposed", updates=2, seed=4, epochs=2, clip_ratio=0.2)
        cfg.credit = credit
        trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
        rows = trainer.train()
        assert len(rows) == 2 and all(torch.isfinite(torch.tensor(r["critic_loss"])) for r in rows)
        weights[credit] = torch.cat([p.detach().flatten() for p in trainer.actor.parameters()])
    assert not torch.allclose(weights["shares"], weights["factors"])

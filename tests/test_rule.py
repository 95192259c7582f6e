"""The hand rule: its defaults are the yardstick (the learners' prior and the planner's base),
bit for bit; each named option changes the choice as its docstring says; bad options refused."""

from __future__ import annotations

import numpy as np
import pytest

from qmarl.errors import ConfigError
from qmarl.models.codec import FactoryLayout
from qmarl.models.schemes import _rule_actor, get_scheme

SIZES = (6, 8, 16, 8)  # 6 AMRs, the full observation, 2 warehouses, 2 quantity levels


def yardstick_choose(obs, layout, gain=10.0, p_min=0.12, p_max=0.36, qc_below=0.0):
    """The rule's choice as it was before its named options (a verbatim copy): the reference
    every default must reproduce."""
    lay = layout
    n = lay.n_levels
    levels = np.linspace(p_min, p_max, n) if n > 1 else np.array([p_min])
    bits = obs[:, : lay.bits] > 0.5
    k = (bits * (1 << np.arange(lay.bits - 1, -1, -1))).sum(axis=1)
    share = np.exp(-gain * obs[:, lay.warehouses])
    share /= share.sum(axis=1, keepdims=True)
    pos = (k + 0.5) / lay.n_agents
    dest = np.minimum((np.cumsum(share, axis=1) < pos[:, None]).sum(axis=1), lay.n_warehouses - 1)
    own = obs[:, lay.own_load]
    fits = levels[None, :] <= own[:, None] + 1e-9
    level = np.where(fits.any(axis=1), fits.sum(axis=1) - 1, 0)
    if qc_below > 0:
        qc = (obs[:, lay.precision] < qc_below).astype(int)
    else:
        qc = np.zeros(len(obs), dtype=int)
    return lay.action(dest, level, qc)


def random_observations(n: int, seed: int = 0) -> np.ndarray:
    """``n`` observations of the full layout: random index bits, loads, precisions, t/T, with
    some loads exactly on the level boundaries, empty and full."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0.0, 1.0, (n, 8))
    obs[:, :3] = rng.integers(0, 2, (n, 3))
    obs[:, 6] = rng.choice([0.619, 0.958, 0.971, 0.75, 1.0], n) * rng.choice([1, 1, 0.9], n)
    edges = np.array([0.0, 0.12, 0.36, 1.0, 0.5])
    pick = rng.random((n, 3)) < 0.1
    obs[:, 3:6] = np.where(pick, rng.choice(edges, (n, 3)), obs[:, 3:6])
    return obs.astype(np.float32)


def test_the_default_rule_is_the_yardstick_bit_for_bit():
    obs = random_observations(5000)
    layout = FactoryLayout.from_sizes(6, 8, 8, 16)
    want = yardstick_choose(obs, layout)
    assert np.array_equal(_rule_actor(SIZES).choose(obs), want)
    assert np.array_equal(get_scheme("rule").build(SIZES, seed=0)[0].choose(obs), want)
    # every new option spelt out at its default, and qc_below on its own, change nothing
    defaults = {"qc_defects": 0.0, "fit_after_qc": False, "reserve": 0.0, "fill_reserve": 0.0}
    rule = get_scheme("rule").build(SIZES, seed=0, options=defaults | {"large_above": 1.0})[0]
    assert np.array_equal(rule.choose(obs), want)
    qc = get_scheme("rule").build(SIZES, seed=0, options={"qc_below": 0.7, "gain": 5.0})[0]
    assert np.array_equal(qc.choose(obs), yardstick_choose(obs, layout, gain=5.0, qc_below=0.7))


def test_the_paper_observation_never_asks_for_qc_by_default():
    obs = random_observations(500)[:, :6]  # (bits, own load, warehouses): no precision
    layout = FactoryLayout.from_sizes(6, 6, 8, 8)
    rule = get_scheme("rule").build((6, 6, 8, 8), seed=0)[0]
    assert np.array_equal(rule.choose(obs), yardstick_choose(obs, layout))


def rule(**options):
    return get_scheme("rule").build(SIZES, seed=0, options=options)[0]


def one(rule_actor, own, w1=0.5, w2=0.5, precision=0.958, bits=(0, 0, 0)):
    """(destination, level, QC) the rule chooses for one observation."""
    obs = np.array([[*bits, own, w1, w2, precision, 0.0]], dtype=np.float32)
    return tuple(int(x[0]) for x in rule_actor.layout.split(rule_actor.choose(obs)))


def test_qc_defects_asks_for_qc_on_a_load_carrying_many_defects():
    # 0.5 * (1 - 0.958) = 0.021 of defects: not enough; 0.9 * (1 - 0.75) = 0.225: QC
    assert one(rule(qc_defects=0.15), own=0.5)[2] == 0
    assert one(rule(qc_defects=0.15), own=0.9, precision=0.75)[2] == 1
    assert one(rule(), own=0.9, precision=0.75)[2] == 0
    # a high-precision load, however heavy, does not: 1.0 * (1 - 0.971) = 0.029
    assert one(rule(qc_defects=0.15), own=1.0, precision=0.971)[2] == 0


def test_fit_after_qc_fits_the_quantity_to_what_qc_leaves():
    # 0.4 on board at 61.9 %: QC leaves 0.248 < 0.36, so the small level (without it: the large)
    assert one(rule(qc_below=0.7), own=0.4, precision=0.619)[1:] == (1, 1)
    assert one(rule(qc_below=0.7, fit_after_qc=True), own=0.4, precision=0.619)[1:] == (0, 1)
    # no QC requested: the observed load counts
    assert one(rule(qc_below=0.7, fit_after_qc=True), own=0.4, precision=0.958)[1:] == (1, 0)


def test_reserve_keeps_some_load_on_board():
    assert one(rule(), own=0.5)[1] == 1  # 0.36 fits 0.5
    assert one(rule(reserve=0.3), own=0.5)[1] == 0  # 0.36 + 0.3 does not
    assert one(rule(reserve=0.3), own=0.7)[1] == 1


def test_fill_reserve_conveys_less_to_a_fuller_warehouse():
    r = rule(fill_reserve=0.4)  # reserve 0.4 * (f - 1/2): +0.16 at f = 0.9, -0.16 at f = 0.1
    assert one(r, own=0.45, w1=0.9, w2=0.9)[1] == 0  # 0.36 + 0.16 > 0.45
    assert one(rule(), own=0.45, w1=0.9, w2=0.9)[1] == 1
    assert one(r, own=0.25, w1=0.1, w2=0.1)[1] == 1  # 0.36 - 0.16 <= 0.25
    assert one(rule(), own=0.25, w1=0.1, w2=0.1)[1] == 0


def test_large_above_takes_the_largest_level_on_a_heavy_load():
    assert one(rule(reserve=0.5), own=0.8)[1] == 0
    assert one(rule(reserve=0.5, large_above=0.75), own=0.8)[1] == 1
    assert one(rule(reserve=0.5, large_above=0.75), own=0.7)[1] == 0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"qc_defects": -0.1}, r"rule qc_defects must be in \[0, 1\], got -0.1"),
        ({"reserve": 2.0}, r"rule reserve must be in \[-1, 1\], got 2.0"),
        ({"fill_reserve": 9.0}, r"rule fill_reserve must be in \[-4, 4\], got 9.0"),
        ({"large_above": 1.5}, r"rule large_above must be in \[0, 1\], got 1.5"),
        ({"fit_after_qc": "yes"}, "fit_after_qc': must be a bool, got 'yes'"),
    ],
)
def test_out_of_range_options_are_refused_in_one_line(options, message):
    with pytest.raises(ConfigError, match=message) as info:
        rule(**options)
    assert "\n" not in str(info.value)


def test_the_tuned_rule_is_the_one_in_configs_rule_toml():
    from qmarl.config import load_config

    opts = load_config("configs/rule.toml").model["rule"]
    tuned = rule(**opts)
    assert tuned.qc_below == 0.7 and tuned.fit_after_qc and tuned.reserve == 0.3
    obs = random_observations(2000, seed=1)
    assert not np.array_equal(tuned.choose(obs), _rule_actor(SIZES).choose(obs))


def test_the_tuned_rule_in_code_is_the_one_configs_rule_toml_sets():
    from qmarl.config import load_config
    from qmarl.models.schemes import TUNED_RULE

    assert load_config("configs/rule.toml").model["rule"] == TUNED_RULE


def test_prior_and_planner_base_take_the_tuned_rule():
    import torch

    from qmarl.models.schemes import TUNED_RULE, _rule

    tuned = _rule(SIZES, 0, **TUNED_RULE)[0]
    obs = random_observations(2000, seed=5)
    assert (tuned.choose(obs) != _rule_actor(SIZES).choose(obs)).any()
    actor, _ = get_scheme("comp2").build(SIZES, seed=0, options={"prior": "rule_tuned"})
    assert np.array_equal(actor.rule.choose(obs), tuned.choose(obs))
    default, _ = get_scheme("comp2").build(SIZES, seed=0, options={"prior": "rule"})
    assert np.array_equal(default.rule.choose(obs), _rule_actor(SIZES).choose(obs))
    x = torch.as_tensor(obs, dtype=torch.float32)
    assert not torch.equal(actor.prior(x), default.prior(x))
    planner, _ = get_scheme("planner").build(SIZES, seed=0, options={"base": "rule_tuned"})
    assert np.array_equal(planner.rule.choose(obs), tuned.choose(obs))
    with pytest.raises(ConfigError, match="base must be one of rule, rule_tuned, got 'best'"):
        get_scheme("planner").build(SIZES, seed=0, options={"base": "best"})
    with pytest.raises(ConfigError, match="prior must be one of none, rule, rule_tuned"):
        get_scheme("comp2").build(SIZES, seed=0, options={"prior": "best"})

"""The paper's load, quality and utility model against hand-computed cases."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from factory3d.env import logistics as L


def test_clip_load_records_overflow_and_underflow():
    c, over, under = L.clip_load(
        np.array([100.0, 400.0, 50.0]),
        np.array([30.0, 0.0, 80.0]),
        np.array([10.0, 200.0, 0.0]),
        500.0,
    )
    assert np.allclose(c, [80.0, 500.0, 0.0])
    assert np.allclose(over, [0.0, 100.0, 0.0])
    assert np.allclose(under, [0.0, 0.0, 30.0])


def test_clip_at_exact_bounds_is_not_a_violation():
    c, over, under = L.clip_load(
        np.array([500.0, 0.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]), 500.0
    )
    assert np.allclose(c, [500.0, 0.0]) and not over.any() and not under.any()


def test_quality_control_removes_defects_and_sets_precision_to_one():
    load, prec, defects = L.quality_control(
        np.array([200.0, 200.0]), np.array([0.619, 0.619]), np.array([1, 0])
    )
    assert np.allclose(load, [200 * 0.619, 200.0])
    assert np.allclose(prec, [1.0, 0.619])
    assert np.allclose(defects, [200 * 0.381, 0.0])


def test_qc_request_adds_tau_qual_to_the_delay():
    base = L.delay_utility(30.0, 20.0, 0, 3.0)
    with_qc = L.delay_utility(30.0, 20.0, 1, 3.0)
    assert base == -1.5 and with_qc == -4.5


def test_precision_mixing_and_utilities():
    assert np.isclose(L.mix_precision(100.0, 1.0, 100.0, 0.5), 0.75)
    assert np.isclose(L.mix_precision(0.0, 0.3, 0.0, 0.9), 0.9)
    assert np.isclose(L.precision_utility(0.958), -0.042)
    assert np.isclose(L.amr_balance_utility(50.0, 200.0, 500.0), -0.5)
    assert np.isclose(L.warehouse_balance_utility(0.0, 400.0, 2000.0), -0.2)
    # eq. 6 with the paper's weights, two AMRs and one warehouse, by hand:
    r = L.reward(
        np.array([-0.1, 0.0]),
        np.array([-1.0, -4.0]),
        np.array([0.0, -0.5]),
        np.array([-0.2]),
        0.1,
        1.0,
        10.0,
    )
    assert np.isclose(r, (-0.1 - 0.1) + (0.0 - 0.4 - 0.5) + 10 * -0.2)


def test_precision_schedule_phases():
    rng = np.random.default_rng(0)
    sched = L.PrecisionSchedule.robustness(rounds_per_phase=15)
    assert set(sched.draw(rng, 3, 50)) <= set(L.DEFAULT_PRECISIONS)
    assert (sched.draw(rng, 15, 10) == 0.619).all()
    assert (sched.draw(rng, 31, 10) == 0.958).all() and (sched.draw(rng, 59, 10) == 0.971).all()
    init = sched.draw_initial(rng, 100)
    assert 0.619 <= init.min() and init.max() <= 0.971 and len(set(init)) > 50


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    c_amr=st.lists(st.floats(0, 500), min_size=3, max_size=3),
    p_amr=st.lists(st.floats(0.5, 1.0), min_size=3, max_size=3),
    c_wh=st.lists(st.floats(0, 2000), min_size=2, max_size=2),
    requested=st.lists(st.floats(0, 400), min_size=3, max_size=3),
    qc=st.lists(st.integers(0, 1), min_size=3, max_size=3),
    dest=st.lists(st.integers(0, 1), min_size=3, max_size=3),
    trip=st.lists(st.floats(0, 600), min_size=3, max_size=3),
    intake=st.lists(st.floats(0, 300), min_size=3, max_size=3),
    outflow=st.lists(st.floats(0, 800), min_size=2, max_size=2),
)
def test_reward_is_never_positive(c_amr, p_amr, c_wh, requested, qc, dest, trip, intake, outflow):
    c_amr, p_amr, requested, qc = map(np.array, (c_amr, p_amr, requested, qc))
    load, prec, _ = L.quality_control(c_amr, p_amr, qc)
    delivered = np.minimum(requested, load)
    inflow = np.bincount(np.array(dest), weights=delivered, minlength=2)
    _, wo, wu = L.clip_load(np.array(c_wh), np.array(outflow), inflow, 2000.0)
    _, ao, _ = L.clip_load(load - delivered, 0.0, np.array(intake), 500.0)
    r = L.reward(
        L.precision_utility(prec),
        L.delay_utility(np.array(trip), 25.0, qc, 3.0),
        L.amr_balance_utility(ao, requested - delivered, 500.0),
        L.warehouse_balance_utility(wo, wu, 2000.0),
        0.1,
        1.0,
        10.0,
    )
    assert r <= 0.0


def test_agent_reward_shares_sum_to_the_shared_reward():
    rng = np.random.default_rng(0)
    u_q, u_d, u_b = -rng.random(6), -1 - rng.random(6), -rng.random(6)
    u_w = -rng.random(2)
    shares = L.agent_rewards(u_q, u_d, u_b, u_w, 0.1, 1.0, 10.0)
    assert shares.shape == (6,)
    assert np.isclose(shares.sum(), L.reward(u_q, u_d, u_b, u_w, 0.1, 1.0, 10.0), atol=1e-12)
    # an agent's own terms move only its own share
    u_q2 = u_q.copy()
    u_q2[2] -= 0.5
    diff = L.agent_rewards(u_q2, u_d, u_b, u_w, 0.1, 1.0, 10.0) - shares
    assert np.allclose(diff, np.eye(6)[2] * -0.5)

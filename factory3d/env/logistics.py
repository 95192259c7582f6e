"""The paper's load, quality and utility model (section IV-A/B), pure numpy.

Each function is one quantity of the paper; equation numbers refer to the LaTeX source
(eq. 1: load dynamics, eq. 2: precision, eq. 3: delay, eqs. 4-5: load balance, eq. 6: reward).
Where the paper is garbled or silent, the reading taken is stated here and in docs/model.md;
every utility is <= 0, so the reward r <= 0 as the paper requires.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DEFAULT_PRECISIONS",
    "PrecisionSchedule",
    "REWARD_TERMS",
    "agent_reward_terms",
    "agent_rewards",
    "amr_balance_utility",
    "amr_intake",
    "clip_load",
    "delay_utility",
    "mix_precision",
    "precision_utility",
    "quality_control",
    "reward",
    "warehouse_balance_utility",
    "warehouse_outflow",
]

DEFAULT_PRECISIONS = (0.619, 0.958, 0.971)  # Table II: precision of the defect detector
REWARD_TERMS = ("quality", "delay", "balance", "warehouse")  # eq. 6's weighted terms, in order


def clip_load(c, a, b, c_max):
    """Eq. 1: ``c' = clip(c - a + b, 0, c_max)``, with what the clip removes.

    Returns ``(c', overflow, underflow)``: ``overflow = max(0, c - a + b - c_max)`` is the amount
    that did not fit, ``underflow = max(0, a - c - b)`` the amount asked for but not there.
    """
    raw = np.asarray(c, float) - a + b
    return np.clip(raw, 0.0, c_max), np.maximum(raw - c_max, 0.0), np.maximum(-raw, 0.0)


def amr_intake(rng: np.random.Generator, n: int, w_load: float, b_max: float) -> np.ndarray:
    """``b^{A,n} ~ U(0, w_load * b_max)``: goods loaded onto each AMR at the pick-up dock (kg)."""
    return rng.uniform(0.0, w_load * b_max, size=n)


def warehouse_outflow(rng: np.random.Generator, m: int, mean: float, std: float) -> np.ndarray:
    """``a^{W,m}``: goods the downstream process takes from each warehouse per round (kg),
    normal(mean, std) clipped at 0 (the paper leaves the warehouse outflow unspecified)."""
    return np.maximum(rng.normal(mean, std, size=m), 0.0)


def mix_precision(c_old, p_old, b_new, p_new):
    """Precision TP / (TP + FP) of a load made of ``c_old`` kg at ``p_old`` and ``b_new`` kg at
    ``p_new`` (mass-weighted; an empty load keeps the new precision)."""
    total = np.asarray(c_old, float) + b_new
    mixed = (c_old * p_old + b_new * p_new) / np.where(total > 0, total, 1.0)
    return np.where(total > 0, mixed, p_new)


def quality_control(load, precision, q):
    """Quality re-assurance (§IV-A-2): where ``q = 1`` engineers remove every defect (the false
    positives, ``load * (1 - precision)``) to the defect bin; the rest has precision 1.

    Returns ``(load', precision', defects)``.
    """
    q = np.asarray(q, bool)
    defects = np.where(q, load * (1.0 - precision), 0.0)
    return load - defects, np.where(q, 1.0, precision), defects


def precision_utility(precision, shifted: bool = True):
    """Eq. 2, shifted to be <= 0: ``u^q = TP / (TP + FP) - 1`` (the precision of the load the
    AMR conveys, minus the best possible). The shift keeps ``r <= 0`` and leaves its gradient.
    ``shifted=False``: eq. 2 as printed, ``u^q = TP / (TP + FP)`` (then ``r`` can be > 0)."""
    return np.asarray(precision, float) - (1.0 if shifted else 0.0)


def delay_utility(tau_trip, tau_ref, q, tau_qual):
    """Eq. 3 with physics: ``u^d = -(tau_trip / tau_ref + tau_qual * q)``.

    The paper's 1 (one time step) becomes the simulated round trip over the free-flow
    reference trip, so an uncongested direct trip costs about 1 and queues or detours more.
    """
    return -(np.asarray(tau_trip, float) / tau_ref + tau_qual * np.asarray(q, float))


def amr_balance_utility(overflow, underflow, c_max):
    """Eq. 4, read as a penalty: ``u^b = -(overflowed + underflowed load) / c^A_max``.

    The paper's indicator form penalises the amount clipped at capacity and the event of an
    empty AMR; the amounts removed by the clip of eq. 1 are exactly those, normalised by the
    capacity so that one full load of imbalance costs 1.
    """
    return -(np.asarray(overflow, float) + underflow) / c_max


def warehouse_balance_utility(overflow, underflow, c_max):
    """Eq. 5, read like eq. 4: ``u^W = -(overflowed + underflowed load) / c^W_max``."""
    return -(np.asarray(overflow, float) + underflow) / c_max


def reward(u_q, u_d, u_b, u_w, w_d: float, w_b: float, w_w: float) -> float:
    """Eq. 6: ``r = sum_n (u^q + w_d u^d + w_b u^b) + w_W sum_m u^W``."""
    return float(np.sum(u_q + w_d * np.asarray(u_d) + w_b * np.asarray(u_b)) + w_w * np.sum(u_w))


def agent_rewards(u_q, u_d, u_b, u_w, w_d: float, w_b: float, w_w: float) -> np.ndarray:
    """Eq. 6 split per AMR: ``r^n = u^q_n + w_d u^d_n + w_b u^b_n + (w_W / N) sum_m u^W_m``.

    The shares sum to the shared reward ``r``; they are reported for learners that assign
    credit per agent (the paper's learner uses only ``r``).
    """
    own = np.asarray(u_q, float) + w_d * np.asarray(u_d) + w_b * np.asarray(u_b)
    return own + w_w * float(np.sum(u_w)) / len(own)


def agent_reward_terms(u_q, u_d, u_b, u_w, w_d: float, w_b: float, w_w: float) -> np.ndarray:
    """Eq. 6's per-AMR share split into its weighted terms, (N, 4) in :data:`REWARD_TERMS`
    order: ``(u^q_n, w_d u^d_n, w_b u^b_n, (w_W / N) sum_m u^W_m)``. Each row sums to the AMR's
    :func:`agent_rewards` share (up to float round-off); a learner that knows which of its choices
    moves which term can assign credit per term (``credit = "factors"`` in qmarl)."""
    u_q = np.asarray(u_q, float)
    n = len(u_q)
    wh = np.full(n, w_w * float(np.sum(u_w)) / n)
    return np.stack([u_q, w_d * np.asarray(u_d, float), w_b * np.asarray(u_b, float), wh], axis=1)


class PrecisionSchedule:
    """Precision of the goods loaded in each round.

    ``phases``: list of ``(first_round, precisions)``; from ``first_round`` on, each AMR's
    intake precision is drawn uniformly from ``precisions`` (one value: constant). The default is
    one phase with the paper's set. ``initial``: ``"set"`` draws the episode's first loads from
    the first phase's set, ``"uniform"`` from U[min, max] of it (the robustness experiment).
    """

    def __init__(self, phases=((0, DEFAULT_PRECISIONS),), initial: str = "set"):
        self.phases = sorted((int(r), tuple(float(p) for p in ps)) for r, ps in phases)
        if not self.phases or self.phases[0][0] != 0:
            raise ValueError("a precision schedule needs a phase starting at round 0")
        for _, ps in self.phases:
            if not ps or any(not 0.0 < p <= 1.0 for p in ps):
                raise ValueError(f"precisions must be in (0, 1], got {ps}")
        if initial not in ("set", "uniform"):
            raise ValueError(f"initial must be 'set' or 'uniform', got {initial!r}")
        self.initial = initial

    @classmethod
    def robustness(cls, rounds_per_phase: int) -> PrecisionSchedule:
        """The paper's Fig. 5: random from the set, then 61.9 %, 95.8 % and 97.1 %, each phase
        ``rounds_per_phase`` rounds long (the caller's experiment owns that number)."""
        k = rounds_per_phase
        return cls(
            [(0, DEFAULT_PRECISIONS), (k, (0.619,)), (2 * k, (0.958,)), (3 * k, (0.971,))],
            initial="uniform",
        )

    def draw(self, rng: np.random.Generator, round_index: int, n: int) -> np.ndarray:
        # ps[rng.integers(len(ps))] is exactly what rng.choice(ps) draws, without its overhead
        if not hasattr(self, "_arrays"):
            self._arrays = [(r, np.asarray(ps)) for r, ps in self.phases]
        ps = next(a for r, a in reversed(self._arrays) if r <= round_index)
        return ps[rng.integers(0, len(ps), size=n)]

    def draw_initial(self, rng: np.random.Generator, n: int) -> np.ndarray:
        ps = np.asarray(self.phases[0][1])
        if self.initial == "uniform":
            return rng.uniform(ps.min(), ps.max(), size=n)
        return rng.choice(ps, size=n)

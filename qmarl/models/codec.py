"""The factory's documented observation and action layout, as the learner may rely on it.

``factory3d`` documents (env module docstring) each AMR's observation as ``(index bits,
own load / c^A_max, every warehouse's load / c^W_max, precision of the load, t / T)`` and the
action as ``a = (i * |P| + p) * 2 + q``. The learner sees only the PettingZoo sizes, so the
layout is recovered from them here, in one place, for the two users that need it: the
factored actor readout and the hand-written ``rule`` policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from qmarl.errors import ConfigError

__all__ = ["FACTOR_CREDIT", "REWARD_TERMS", "FactoryLayout"]

# eq. 6's weighted terms of one AMR's reward share, as the env reports them in
# ``infos[agent]["reward_terms"]`` (factory3d.env.logistics.REWARD_TERMS is the factory's copy;
# tests/test_boundaries.py checks that both agree)
REWARD_TERMS = ("quality", "delay", "balance", "warehouse")

# Which reward terms each action factor (destination, quantity, QC) moves, directly or through
# the loads it leaves (credit = "factors"): the destination sets the trip (eq. 3) and which
# warehouse fills (eq. 5); the quantity sets the AMR's clipped load (eq. 4) and the warehouse's
# inflow (eq. 5); QC changes the precision (eq. 2), the trip (detour and tau_qual, eq. 3) and,
# by removing defects, the load and what is delivered (eqs. 4-5). Paths left out: the quantity's
# effect on the mixed precision of a later load (eq. 2), whose expectation is unchanged when
# every intake draws its precision from the same set.
FACTOR_CREDIT = {
    "destination": ("delay", "warehouse"),
    "quantity": ("balance", "warehouse"),
    "qc": ("quality", "delay", "balance", "warehouse"),
}


@dataclass(frozen=True)
class FactoryLayout:
    """Positions in one AMR's observation and the factors of its action."""

    n_agents: int
    bits: int
    n_warehouses: int
    n_levels: int
    full: bool = True
    """the full observation (with precision and t / T); False: the paper's Table II sizes,
    ``observation = "paper"`` (index bits, own load, warehouse loads)"""

    @classmethod
    def from_sizes(
        cls, n_agents: int, n_obs: int, n_actions: int, n_state: int | None = None
    ) -> FactoryLayout:
        """The layout whose sizes these are: the full observation (state ``2 N + M + 2``) or
        the paper's (observation two entries fewer, state ``N + M``); the state size tells them
        apart (without it, the full one where it fits)."""
        bits = max(1, math.ceil(math.log2(max(n_agents, 1))))
        for full, extra in ((True, 3), (False, 1)):
            m = n_obs - bits - extra
            state_m = None if n_state is None else n_state - n_agents * (2 if full else 1)
            if full and state_m is not None:
                state_m -= 2
            if m >= 1 and n_actions % (2 * m) == 0 and state_m in (None, m):
                return cls(n_agents, bits, m, n_actions // (2 * m), full)
        raise ConfigError(
            f"observation size {n_obs} and {n_actions} actions for {n_agents} agents do not "
            "follow the factory layout (index bits, own load, warehouse loads[, precision, t/T])"
        )

    @property
    def own_load(self) -> int:
        return self.bits

    @property
    def warehouses(self) -> slice:
        return slice(self.bits + 1, self.bits + 1 + self.n_warehouses)

    @property
    def precision(self) -> int:
        if not self.full:
            raise ConfigError(
                "the paper's observation (observation = 'paper') has no precision entry"
            )
        return self.bits + 1 + self.n_warehouses

    @property
    def factors(self) -> tuple[int, int, int]:
        """Sizes of (destination warehouse i, quantity level p, QC request q)."""
        return self.n_warehouses, self.n_levels, 2

    def action(self, i, p, q):
        """``a = (i * |P| + p) * 2 + q`` (works elementwise on arrays)."""
        return (i * self.n_levels + p) * 2 + q

    def split(self, a):
        """``(i, p, q)`` of ``a`` (works elementwise on arrays)."""
        return a // (2 * self.n_levels), (a // 2) % self.n_levels, a % 2

    def factor_needs(self) -> list[list[int]]:
        """For each action factor (destination, quantity, QC), the observation entries a good
        choice of it depends on: the warehouse loads and the index bits (which AMR goes where),
        the AMR's own load (how much it can convey), the load's precision (whether QC pays)."""
        wh = list(range(self.warehouses.start, self.warehouses.stop))
        return [wh + list(range(self.bits)), [self.own_load], [self.precision] if self.full else []]

    def lightcone_order(self, n_qubits: int, radius: int, readout: list[list[int]]) -> list[int]:
        """A wiring of the observation onto the qubits: ``order[q]`` is the entry encoded on
        qubit ``q``, chosen so that every action factor's readout qubits (``readout[f]``) have
        the entries that factor needs (:meth:`factor_needs`) inside their light cone.

        After ``radius`` CZ rings, ``<Z_r>`` depends only on the inputs of the qubits within ring
        distance ``radius`` of ``r`` (docs/learning.md, diagnosis 6). The score counts, over
        factors, needed entries and that factor's readout qubits, the pairs within reach; it is
        maximised by pairwise swaps from the natural order, deterministically (first best swap).
        """
        n = n_qubits

        def reach(a: int, b: int) -> bool:
            d = abs(a - b) % n
            return min(d, n - d) <= radius

        pairs = [
            (e, r) for f, needs in enumerate(self.factor_needs()) for e in needs for r in readout[f]
        ]

        def score(order: list[int]) -> int:
            pos = {e: q for q, e in enumerate(order)}
            return sum(reach(pos[e], r) for e, r in pairs if e in pos)

        order = list(range(n))
        best = score(order)
        improved = True
        while improved:
            improved = False
            for i in range(n):
                for j in range(i + 1, n):
                    order[i], order[j] = order[j], order[i]
                    s = score(order)
                    if s > best:
                        best, improved = s, True
                    else:
                        order[i], order[j] = order[j], order[i]
        return order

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

__all__ = ["FactoryLayout"]


@dataclass(frozen=True)
class FactoryLayout:
    """Positions in one AMR's observation and the factors of its action."""

    n_agents: int
    bits: int
    n_warehouses: int
    n_levels: int

    @classmethod
    def from_sizes(cls, n_agents: int, n_obs: int, n_actions: int) -> FactoryLayout:
        bits = max(1, math.ceil(math.log2(max(n_agents, 1))))
        m = n_obs - bits - 3
        if m < 1 or n_actions % (2 * m):
            raise ConfigError(
                f"observation size {n_obs} and {n_actions} actions for {n_agents} agents do not "
                "follow the factory layout (index bits, own load, warehouse loads, precision, t/T)"
            )
        return cls(n_agents, bits, m, n_actions // (2 * m))

    @property
    def own_load(self) -> int:
        return self.bits

    @property
    def warehouses(self) -> slice:
        return slice(self.bits + 1, self.bits + 1 + self.n_warehouses)

    @property
    def precision(self) -> int:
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

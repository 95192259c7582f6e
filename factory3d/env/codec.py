"""The action codec: one discrete action of an AMR <-> its decision ``(i, p, q)`` (§IV-B).

An AMR's action is one of ``M * |P| * 2`` integers: the destination warehouse ``i < M``, the
conveyed quantity level ``p < |P|`` (kg, evenly spaced from ``p_min`` to ``p_max``) and the
quality-control request ``q in {0, 1}``, packed as ``a = (i * |P| + p) * 2 + q``.
"""

from __future__ import annotations

import numpy as np

from factory3d.errors import ActionError

__all__ = ["ActionCodec"]


class ActionCodec:
    """Packs and unpacks the actions of ``n_warehouses`` warehouses and the quantity
    ``levels`` (kg), and checks a joint action of the PettingZoo API."""

    def __init__(self, n_warehouses: int, levels: np.ndarray):
        self.m, self.levels = n_warehouses, np.asarray(levels, dtype=float)
        self.n_actions = self.m * len(self.levels) * 2

    def split(self, a: int) -> tuple[int, int, int]:
        """``(i, p, q)`` of ``a = (i * |P| + p) * 2 + q``."""
        n = len(self.levels)
        return a // (2 * n), (a // 2) % n, a % 2

    def encode(self, warehouse: int, level: int, qc: int) -> int:
        """``a = (i * |P| + p) * 2 + q``."""
        return (warehouse * len(self.levels) + level) * 2 + qc

    def decode(self, action: int) -> tuple[int, float, int]:
        """Action index -> (warehouse index i, quantity in kg, QC request q)."""
        a = int(action)
        if not 0 <= a < self.n_actions:
            raise ActionError(f"action {action!r} out of range [0, {self.n_actions})")
        i, p, q = self.split(a)
        return i, float(self.levels[p]), q

    def check(self, actions: dict, agents: list[str], possible_agents: list[str]) -> np.ndarray:
        """``(N, 3)`` rows ``(i, p, q)`` of a joint action ``{agent: int}`` of every live
        agent; raises :class:`ActionError` naming the first bad entry."""
        if not isinstance(actions, dict):
            raise ActionError(f"actions must be a dict agent -> int, got {type(actions).__name__}")
        unknown = sorted(set(actions) - set(agents))
        if unknown:
            raise ActionError(
                f"unknown agent id {unknown[0]!r}; agents are {agents[0]}..{agents[-1]}"
            )
        missing = [a for a in agents if a not in actions]
        if missing:
            raise ActionError(f"missing action for agent {missing[0]!r}")
        out = np.zeros((len(possible_agents), 3), dtype=int)
        for k, agent in enumerate(possible_agents):
            a = actions[agent]
            if isinstance(a, np.ndarray) and a.shape == ():
                a = a.item()
            if isinstance(a, bool) or not isinstance(a, int | np.integer):
                raise ActionError(f"action of {agent} must be an integer, got {a!r}")
            if not 0 <= a < self.n_actions:
                raise ActionError(f"action {a} of {agent} out of range [0, {self.n_actions})")
            out[k] = self.split(int(a))
        return out

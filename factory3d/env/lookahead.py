"""The planner's look-ahead API of :class:`~factory3d.env.factory_env.FactoryEnv`: undo a round
and drive joint errands without touching the episode.

A look-ahead planner tries actions with ``step`` and undoes them with ``restore(snapshot())``;
it asks for rounds by their joint errand (every AMR's destination and QC request), which is
also what the physics cache is keyed by. A round's physics is a pure function of its errands
(every round starts docked), so nothing of the rounds' model is in a snapshot.
"""

from __future__ import annotations

import numpy as np

from factory3d.errors import ActionError
from factory3d.fleet.errand import Errand, RoundResult, Stop

__all__ = ["LookaheadMixin"]


class LookaheadMixin:
    """Snapshots and joint errands of a :class:`~factory3d.env.factory_env.FactoryEnv`."""

    def snapshot(self) -> dict:
        """Everything a round changes, as copies. ``restore(snapshot)`` puts the episode back
        exactly (the same next draws, the same bits), so a planner can try actions with
        ``step`` and undo them. A round's physics is a pure function of its errands (every
        round starts docked), so nothing of the rounds' model is in it."""
        return {
            "t": self.t,
            "agents": list(self.agents),
            "c_amr": self.c_amr.copy(),
            "p_amr": self.p_amr.copy(),
            "c_wh": self.c_wh.copy(),
            "last_delay": self.last_delay.copy(),
            "reward_total": self._reward_total,
            "round_reward": self._round_reward,
            "episode": dict(self._episode),
            "per_agent": getattr(self, "_per_agent", None),
            "current_errand": self.current_errand,
            "rng": self.rng.bit_generator.state,
        }

    def restore(self, snapshot: dict, seed: int | None = None) -> None:
        """Return to ``snapshot``. With ``seed`` the draws from here on (outflow, intake,
        precision) come from a generator seeded with it instead: a sampled future, not the
        episode's own, which is what a planner that does not see the future may use."""
        self.t = snapshot["t"]
        self.agents = list(snapshot["agents"])
        self.c_amr = snapshot["c_amr"].copy()
        self.p_amr = snapshot["p_amr"].copy()
        self.c_wh = snapshot["c_wh"].copy()
        self.last_delay = snapshot["last_delay"].copy()
        self._reward_total = snapshot["reward_total"]
        self._round_reward = snapshot["round_reward"]
        self._episode = dict(snapshot["episode"])
        self._per_agent = snapshot["per_agent"]
        self.current_errand = snapshot["current_errand"]
        if seed is None:
            self.rng.bit_generator.state = snapshot["rng"]
        else:
            self.rng = np.random.default_rng(seed)

    @property
    def n_joint_errands(self) -> int:
        """``(2 M)^N``: every AMR's (destination warehouse, QC request), jointly."""
        return (2 * self.m) ** self.n

    def joint_errand(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(destinations, qc)`` of joint errand ``index``: base-2M digits, AMR 0 first,
        each digit ``i * 2 + q``."""
        if not 0 <= index < self.n_joint_errands:
            raise ActionError(f"joint errand {index} out of range [0, {self.n_joint_errands})")
        digits = np.array([(index // (2 * self.m) ** k) % (2 * self.m) for k in range(self.n)])
        return digits // 2, digits % 2

    def _need_physics(self, what: str) -> None:
        if self.abstract:
            raise ActionError(f"{what}: the abstract factory has no errands or physics rounds")

    def round_key(self, dest, qc) -> str:
        """The physics cache's key of joint errand ``(dest, qc)`` (see ``PhysicsRunner``)."""
        self._need_physics("round_key")
        return self.physics.round_key(self.joint_errands(np.asarray(dest), np.asarray(qc)))

    def run_errand(self, dest, qc) -> tuple[RoundResult, bool]:
        """Drive one joint errand (through the physics cache, as ``step`` does) without
        touching the episode; returns the result and whether it came from the cache."""
        dest, qc = np.asarray(dest, dtype=int), np.asarray(qc, dtype=int)
        if dest.shape != (self.n,) or qc.shape != (self.n,):
            raise ActionError(f"need {self.n} destinations and {self.n} QC flags")
        if not ((0 <= dest) & (dest < self.m)).all() or not np.isin(qc, (0, 1)).all():
            raise ActionError(f"destinations must be in [0, {self.m}) and QC flags 0 or 1")
        result = self.physics.run_round(self.joint_errands(dest, qc))
        return result, self.physics.last_cached

    def joint_errands(self, dest, qc) -> list[Errand]:
        """One :class:`Errand` per AMR k: [QC bay, defect point if ``qc[k]``], the dock of
        warehouse ``dest[k]``, its home bay: the stops of one decision (docs/model.md)."""
        self._need_physics("joint_errands")
        sc, c = self.scenario, self.scenario.constants
        out = []
        for k in range(self.n):
            stops = []
            if qc[k]:
                stops += [Stop(sc.qc, c["dwell_qc"]), Stop(sc.defect, c["dwell_qc"])]
            stops += [
                Stop(sc.warehouses[dest[k]], c["dwell_dock"]),
                Stop(self.physics.homes[k], c["dwell_dock"]),
            ]
            out.append(Errand(stops))
        return out

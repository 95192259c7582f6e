"""The paper's own factory as a drive model (``drive = "abstract"``): a round is one time step.

The paper's environment has no floor plan and no travel: every decision round lasts one time
step, and the delay utility is exactly eq. 3, ``u^d = -(1 + tau_qual q)``. :class:`AbstractRounds`
stands in for :class:`~factory3d.rounds.physics.PhysicsRunner` with that model: each AMR's trip
takes one time step (``travel_time = 1`` with the reference trip ``tau_ref = 1``, so the env's
``-(tau_trip / tau_ref + tau_qual q)`` is eq. 3 to the bit), nobody waits, touches or times out.
No MuJoCo model is compiled or stepped and no cache is consulted: a round costs microseconds.
"""

from __future__ import annotations

import numpy as np

from factory3d.fleet.errand import RoundResult

__all__ = ["TIME_STEP", "AbstractRounds"]

TIME_STEP = 1.0
"""the paper's time step: a round's trip, and the reference trip it is measured against"""


class AbstractRounds:
    """Rounds of the paper's abstract factory, for ``n`` AMRs (the runner's interface)."""

    drive = "abstract"
    cache = None  # nothing to memoise
    digest = "abstract"
    last_cached = False
    rounds_simulated = rounds_cached = 0
    event_callback = None  # no collisions or time-outs to report
    replay_events = False

    def __init__(self, n: int):
        self.n = n
        self.sim_time = 0.0

    def reset(self) -> None:
        self.sim_time = 0.0

    def tau_ref(self) -> float:
        """The reference trip: one time step."""
        return TIME_STEP

    def run_round(self, n: int) -> RoundResult:
        """One time step for every AMR: the paper's round."""
        if n != self.n:
            raise ValueError(f"{n} AMRs in a round of a {self.n}-AMR factory")
        zeros = np.zeros(n)
        return RoundResult(
            travel_time=np.full(n, TIME_STEP),
            distance=zeros,
            wait_time=zeros.copy(),
            robot_contacts=np.zeros(n, dtype=int),
            obstacle_contacts=np.zeros(n, dtype=int),
            timed_out=np.zeros(n, dtype=bool),
            sim_time=0.0,
            steps=0,
        )

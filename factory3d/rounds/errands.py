"""Joint errands for benchmarks and tests of the fleet: random traffic and a dock jam.

Both follow the env's errand shape (bay -> [QC bay -> defect point] -> warehouse dock -> bay),
so a benchmark drives the same kinds of round a policy would send.
"""

from __future__ import annotations

import numpy as np

from factory3d.rounds.physics import Errand, PhysicsRunner, Stop

__all__ = ["jam_errands", "random_errands"]


def random_errands(sc, runner: PhysicsRunner, rng: np.random.Generator) -> list[Errand]:
    """A random policy's joint errand: per AMR a uniform warehouse, QC with probability 1/2,
    then home (draws in AMR order: the warehouse, then the QC coin)."""
    c = sc.constants
    out = []
    for k in range(runner.n):
        w = sc.warehouses[int(rng.integers(len(sc.warehouses)))]
        qc = [Stop(sc.qc, c["dwell_qc"]), Stop(sc.defect, c["dwell_qc"])]
        stops = qc if rng.random() < 0.5 else []
        out.append(
            Errand([*stops, Stop(w, c["dwell_dock"]), Stop(runner.homes[k], c["dwell_dock"])])
        )
    return out


def jam_errands(sc, runner: PhysicsRunner) -> list[Errand]:
    """Every AMR to the first warehouse with quality control: queues at every shared dock."""
    c = sc.constants
    return [
        Errand(
            [
                Stop(sc.qc, c["dwell_qc"]),
                Stop(sc.defect, c["dwell_qc"]),
                Stop(sc.warehouses[0], c["dwell_dock"]),
                Stop(home, c["dwell_dock"]),
            ]
        )
        for home in runner.homes
    ]

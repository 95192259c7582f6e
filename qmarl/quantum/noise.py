"""Noise of a NISQ device: the channels, their rates, and named presets.

A :class:`NoiseModel` says what follows every gate of a circuit and what happens at readout:

* **depolarizing** after every one-qubit gate (rate ``p1``) and every two-qubit gate (``p2``):
  ``rho -> (1 - p) rho + p I / 2^k (x) Tr_wires rho`` on the gate's ``k`` wires (Qiskit Aer's
  ``depolarizing_error(p, k)``);
* **thermal relaxation** from ``t1`` and ``t2`` over the gate's duration (``gate_time_1q``,
  ``gate_time_2q``), on each of its wires: amplitude damping ``gamma = 1 - exp(-t / T1)`` then
  phase damping ``lambda = 1 - exp(-2 t / T2 + t / T1)``, which together decay coherences by
  ``exp(-t / T2)`` (Aer's ``amplitude_damping_error`` and ``phase_damping_error``; needs
  ``T2 <= 2 T1``);
* **readout** (bit-flip) error: each measured qubit's outcome flips with probability
  ``readout``, the same confusion matrix for 0 and 1.

The order after a gate is depolarizing, amplitude damping, phase damping. Times are in
seconds; ``t1 = t2 = inf`` means no relaxation.

``method`` is not physics but how the simulator computes the device's expectations (all exact):
``heisenberg`` (the default, :mod:`qmarl.quantum.pauli`), ``density`` (the fused density
matrix, :func:`qmarl.quantum.density.fused_density`) or ``density-reference`` (gate by gate);
``"nisq,method=density"`` selects one from a config's ``noise`` string.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

__all__ = ["METHODS", "PRESETS", "NoiseModel"]

METHODS = ("heisenberg", "density", "density-reference")


@dataclass(frozen=True)
class NoiseModel:
    """Rates of the channels after every gate and at readout (all 0: noiseless)."""

    p1: float = 0.0
    """depolarizing probability after every one-qubit gate"""
    p2: float = 0.0
    """depolarizing probability after every two-qubit gate"""
    t1: float = math.inf
    """energy relaxation time T1 (s)"""
    t2: float = math.inf
    """dephasing time T2 (s), at most 2 T1"""
    gate_time_1q: float = 0.0
    """duration of a one-qubit gate (s)"""
    gate_time_2q: float = 0.0
    """duration of a two-qubit gate (s)"""
    readout: float = 0.0
    """probability that a measured bit flips"""
    method: str = ""
    """how the simulator computes it: one of :data:`METHODS`; empty: ``heisenberg``"""

    def __post_init__(self):
        for name in ("p1", "p2", "readout"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"noise {name} must be a probability in [0, 1], got {v!r}")
        for name in ("t1", "t2"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0):
                raise ValueError(f"noise {name} must be a time > 0 (s), got {v!r}")
        for name in ("gate_time_1q", "gate_time_2q"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < math.inf):
                raise ValueError(f"noise {name} must be a time >= 0 (s), got {v!r}")
        if self.method and self.method not in METHODS:
            raise ValueError(
                f"noise method must be one of {', '.join(METHODS)}, got {self.method!r}"
            )
        if self.t2 > 2 * self.t1:
            raise ValueError(f"noise t2 = {self.t2:g} s exceeds 2 t1 = {2 * self.t1:g} s")

    @property
    def is_noiseless(self) -> bool:
        return self.p1 == self.p2 == self.readout == 0.0 and not self.relaxes

    @property
    def relaxes(self) -> bool:
        """Whether any gate takes time under a finite T1 or T2."""
        timed = self.gate_time_1q > 0 or self.gate_time_2q > 0
        return timed and (math.isfinite(self.t1) or math.isfinite(self.t2))

    def damping(self, two_qubit: bool) -> tuple[float, float]:
        """``(gamma, lambda)`` of the amplitude and phase damping after a gate."""
        t = self.gate_time_2q if two_qubit else self.gate_time_1q
        if t == 0:
            return 0.0, 0.0
        gamma = -math.expm1(-t / self.t1)
        lam = -math.expm1(-2 * t / self.t2 + t / self.t1)
        return gamma, max(lam, 0.0)

    @classmethod
    def parse(cls, text: str) -> NoiseModel:
        """A preset name (:data:`PRESETS`), ``name,key=value,...`` (a preset changed) or
        ``key=value,...`` (from noiseless); keys are the fields, e.g. ``p1=1e-3,readout=0.02``."""
        parts = [p.strip() for p in str(text).split(",") if p.strip()]
        base = cls()
        if parts and "=" not in parts[0]:
            name = parts.pop(0)
            if name not in PRESETS:
                raise ValueError(f"unknown noise preset {name!r}; known: {', '.join(PRESETS)}")
            base = PRESETS[name]
        known = {f.name for f in fields(cls)}
        values = {}
        for part in parts:
            key, _, raw = part.partition("=")
            if key not in known or not raw:
                raise ValueError(
                    f"noise {part!r}: expected key=value with key one of {', '.join(sorted(known))}"
                )
            if key == "method":
                values[key] = raw
                continue
            try:
                values[key] = float(raw)
            except ValueError:
                raise ValueError(f"noise {part!r}: {raw!r} is not a number") from None
        return replace(base, **values)


PRESETS: dict[str, NoiseModel] = {
    "none": NoiseModel(),
    # a good superconducting device today: 99.98 % / 99.5 % gates, T1 300 us, T2 200 us
    "low": NoiseModel(
        p1=2e-4,
        p2=5e-3,
        t1=300e-6,
        t2=200e-6,
        gate_time_1q=35e-9,
        gate_time_2q=300e-9,
        readout=0.01,
    ),
    # a noisier NISQ device: 99.9 % / 99 % gates, T1 100 us, T2 80 us, 2 % readout error
    "nisq": NoiseModel(
        p1=1e-3,
        p2=1e-2,
        t1=100e-6,
        t2=80e-6,
        gate_time_1q=50e-9,
        gate_time_2q=400e-9,
        readout=0.02,
    ),
}

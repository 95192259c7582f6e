"""The paper's trainable part (§IV-C, Fig. 3): a fixed, non-random stack of VQC blocks.

One block is RX on every qubit, RY on every qubit, RZ on every qubit, then a ring of CZ
(q0-q1, q1-q2, ..., q_{n-1}-q0; a single CZ for 2 qubits, none for 1). The stack is truncated
after ``n_rotations`` rotation gates, so the paper's "54 gates" on 8 qubits is two full blocks
(48 rotations) and the RX layer of qubits 0-5 of a third; a CZ ring follows complete blocks
only. Parameter ``theta[i]`` belongs to block ``i // (3n)``, axis ``(i // n) % 3``, qubit ``i % n``.
"""

from __future__ import annotations

import math

import torch

from qmarl.quantum.circuit import Op
from qmarl.quantum.statevector import basis_bits

__all__ = ["Ansatz"]

AXES = ("rx", "ry", "rz")


class Ansatz:
    """Block structure of the VQC: ``n_rotations`` trainable angles on ``n_qubits``."""

    def __init__(self, n_qubits: int, n_rotations: int | None = None, depth: int | None = None):
        if (n_rotations is None) == (depth is None):
            raise ValueError("give exactly one of n_rotations or depth")
        self.n_qubits = n_qubits
        self.n_rotations = int(n_rotations if n_rotations is not None else 3 * n_qubits * depth)
        if self.n_rotations < 1:
            raise ValueError(f"the ansatz needs at least one rotation, got {self.n_rotations}")
        per_block = 3 * n_qubits
        self.n_blocks = math.ceil(self.n_rotations / per_block)
        self.complete = [(b + 1) * per_block <= self.n_rotations for b in range(self.n_blocks)]

    def ring(self) -> list[tuple[int, int]]:
        """The CZ pairs of one block."""
        n = self.n_qubits
        if n == 1:
            return []
        if n == 2:
            return [(0, 1)]
        return [(q, (q + 1) % n) for q in range(n)]

    def cz_sign(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """The CZ ring as a (2**n,) diagonal of +-1."""
        bits = basis_bits(self.n_qubits, device)
        parity = torch.zeros(2**self.n_qubits, dtype=torch.long, device=device)
        for a, b in self.ring():
            parity ^= bits[:, a] & bits[:, b]
        return (1 - 2 * parity).to(dtype)

    def ops(self) -> list[Op]:
        """The ansatz gate by gate, for the reference path and QASM export."""
        n, out = self.n_qubits, []
        for i in range(self.n_rotations):
            out.append(Op(AXES[(i // n) % 3], (i % n,), ("theta", i)))
            if (i + 1) % (3 * n) == 0:
                out.extend(Op("cz", pair) for pair in self.ring())
        return out

    def block_angles(self, theta: torch.Tensor) -> torch.Tensor:
        """Angles (..., n_blocks, 3, n) with zeros (identity) past ``n_rotations``."""
        full = self.n_blocks * 3 * self.n_qubits
        pad = full - theta.shape[-1]
        if pad:
            theta = torch.cat([theta, theta.new_zeros(*theta.shape[:-1], pad)], dim=-1)
        return theta.reshape(*theta.shape[:-1], self.n_blocks, 3, self.n_qubits)

    def gates(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-block, per-qubit gate RZ(c) RY(b) RX(a) in closed form: (..., n_blocks, n, 2, 2).

        Every entry is a signed sum of two of the eight products ``(cos|sin)(c/2) (cos|sin)(b/2)
        (cos|sin)(a/2)``, so all gates are one outer product and one small real matmul.
        """
        half = self.block_angles(theta) / 2  # (..., L, 3, n)
        cs = torch.stack([torch.cos(half), torch.sin(half)], -1)  # (..., L, 3, n, 2)
        x, y, z = cs.unbind(-3)
        zyx = z[..., :, None, None] * (y[..., :, None] * x[..., None, :])[..., None, :, :]
        parts = zyx.flatten(-3) @ _gate_map_on(cs.device, cs.dtype)  # (..., L, n, 8)
        return torch.view_as_complex(parts.unflatten(-1, (4, 2))).unflatten(-1, (2, 2))


def _gate_map() -> torch.Tensor:
    """(8, 8): products P[4 z + 2 y + x] (0 = cos, 1 = sin) -> (re, im) of R00, R01, R10, R11."""
    a, b, c, d = [(0, 1), (7, 1)], [(3, 1), (4, -1)], [(2, 1), (5, 1)], [(6, 1), (1, -1)]
    cols = [a, b, [(i, -w) for i, w in c], d, c, d, a, [(i, -w) for i, w in b]]
    m = torch.zeros(8, 8, dtype=torch.float64)
    for col, terms in enumerate(cols):
        for i, w in terms:
            m[i, col] = w
    return m


_GATE_MAP = _gate_map()
_GATE_MAPS: dict = {}  # per (device, dtype)


def _gate_map_on(device, dtype) -> torch.Tensor:
    key = (str(device), dtype)
    if key not in _GATE_MAPS:
        with torch.inference_mode(False):
            _GATE_MAPS[key] = _GATE_MAP.to(device, dtype)
    return _GATE_MAPS[key]


class PlanCache:
    """What a fast path precomputes from the parameters ``theta`` alone (its ``plan_class``,
    built as ``plan_class(self, theta)``), kept while their values are unchanged: a training
    step rebuilds it once, a policy server between updates never. Subclasses set ``_plan =
    None`` and ``plans_built = 0`` (cache misses, for tests and benchmarks)."""

    plan_class: type

    def plan(self, theta: torch.Tensor):
        """The cached plan for ``theta`` (S, P), rebuilt only when its values changed."""
        p = self._plan
        if (
            p is None
            or p.theta.shape != theta.shape
            or p.theta.dtype != theta.dtype
            or p.theta.device != theta.device
            or not torch.equal(p.theta, theta)
        ):
            with torch.inference_mode(False), torch.no_grad():  # usable later with autograd
                p = self.plan_class(self, theta)
            self._plan = p
            self.plans_built += 1
        return p

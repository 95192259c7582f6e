"""Readout: Pauli-Z expectations, ZZ products and basis-state probabilities, exact or sampled.

Every readout here is diagonal in the computational basis, so it is one real (2**n, n_out)
matrix ``O`` and the expectation is ``|psi|^2 @ O``. Finite shots sample basis states with an
explicit ``torch.Generator`` and average ``O`` over the samples: the estimator of the same
quantity with standard error ``std(O) / sqrt(shots)``.
"""

from __future__ import annotations

import torch

from qmarl.quantum.statevector import basis_bits

__all__ = ["Readout", "expectations", "sample_expectations"]


class Readout:
    """Which quantities a circuit outputs.

    ``kind``: ``"z"`` (``<Z_q>`` for ``qubits``), ``"zz"`` (``<Z_i Z_j>`` for ``pairs``),
    ``"z+zz"`` (both, Z first) or ``"probs"`` (probability of basis states 0..n_outputs-1).
    """

    def __init__(self, kind="z", qubits=None, pairs=None, n_outputs=None):
        if kind not in ("z", "zz", "z+zz", "probs"):
            raise ValueError(f"unknown readout {kind!r}; choose z, zz, z+zz or probs")
        self.kind = kind
        self.qubits = list(qubits or [])
        self.pairs = [tuple(p) for p in (pairs or [])]
        self.n_probs = n_outputs
        if kind == "probs" and not n_outputs:
            raise ValueError("a probs readout needs n_outputs")

    @property
    def n_outputs(self) -> int:
        if self.kind == "probs":
            return int(self.n_probs)
        return len(self.qubits) * ("z" in self.kind.split("+")) + len(self.pairs) * (
            "zz" in self.kind.split("+")
        )

    @property
    def measured_qubits(self) -> list:
        """The qubit (or qubit pair, or basis index for probs) behind each output column."""
        if self.kind == "probs":
            return list(range(self.n_probs))
        out: list = []
        if "z" in self.kind.split("+"):
            out += self.qubits
        if "zz" in self.kind.split("+"):
            out += self.pairs
        return out

    def matrix(self, n_qubits: int, dtype=torch.float32, device=None) -> torch.Tensor:
        """The diagonal observables as a (2**n, n_outputs) real matrix."""
        if self.kind == "probs":
            if self.n_probs > 2**n_qubits:
                raise ValueError(f"{self.n_probs} basis states do not exist on {n_qubits} qubits")
            return torch.eye(2**n_qubits, self.n_probs, dtype=dtype, device=device)
        z = (1 - 2 * basis_bits(n_qubits, device)).to(dtype)
        cols = []
        if "z" in self.kind.split("+"):
            cols += [z[:, q] for q in self.qubits]
        if "zz" in self.kind.split("+"):
            cols += [z[:, i] * z[:, j] for i, j in self.pairs]
        for q in self.qubits + [w for p in self.pairs for w in p]:
            if not 0 <= q < n_qubits:
                raise ValueError(f"readout qubit {q} does not exist on {n_qubits} qubits")
        return torch.stack(cols, dim=1)


def expectations(probs: torch.Tensor, observable: torch.Tensor) -> torch.Tensor:
    """Exact expectations (..., n_out) from basis probabilities (..., 2**n)."""
    return probs @ observable


def sample_expectations(
    probs: torch.Tensor, observable: torch.Tensor, shots: int, generator: torch.Generator
) -> torch.Tensor:
    """Finite-shot estimates (B, n_out): the mean of ``observable`` over ``shots`` samples."""
    if shots < 1:
        raise ValueError(f"shots must be >= 1, got {shots}")
    p = probs.detach().clamp_min(0)
    p = p / p.sum(-1, keepdim=True)
    idx = torch.multinomial(
        p, shots, replacement=True, generator=generator
    )  # generator on p's device
    samples = observable[idx]  # (B, shots, n_out)
    return samples.mean(dim=1).to(probs.dtype)

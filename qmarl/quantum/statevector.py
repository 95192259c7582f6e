"""Batched state vectors: gate-by-gate application (the reference) and product states.

A state of ``n`` qubits batched over ``B`` samples is a complex tensor of shape ``(B, 2**n)``;
basis index bit ``n-1-q`` holds qubit ``q`` (qubit 0 is the most significant bit).
"""

from __future__ import annotations

import torch

from qmarl.quantum.gates import complex_dtype_for

__all__ = [
    "apply_single",
    "apply_two",
    "basis_bits",
    "product_state",
    "zero_state",
]


def zero_state(n_qubits: int, batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """|0...0> for every sample, shape (batch, 2**n_qubits)."""
    state = torch.zeros(batch, 2**n_qubits, dtype=complex_dtype_for(dtype), device=device)
    state[:, 0] = 1
    return state


def basis_bits(n_qubits: int, device=None) -> torch.Tensor:
    """(2**n, n) int tensor: bit of qubit q in each basis index."""
    idx = torch.arange(2**n_qubits, device=device)
    shifts = torch.arange(n_qubits - 1, -1, -1, device=device)
    return (idx[:, None] >> shifts[None, :]) & 1


def apply_single(
    state: torch.Tensor, gate: torch.Tensor, qubit: int, n_qubits: int
) -> torch.Tensor:
    """Apply a (2, 2) or per-sample (B, 2, 2) gate to ``qubit``; returns a new state."""
    b = state.shape[0]
    view = state.reshape(b, 2**qubit, 2, 2 ** (n_qubits - qubit - 1))
    if gate.dim() == 2:
        out = torch.einsum("ij,bajc->baic", gate, view)
    else:
        out = torch.einsum("bij,bajc->baic", gate, view)
    return out.reshape(b, -1)


def apply_two(
    state: torch.Tensor, gate: torch.Tensor, q0: int, q1: int, n_qubits: int
) -> torch.Tensor:
    """Apply a 4x4 (or per-sample (B, 4, 4)) gate to qubits (q0, q1); q0 is its high bit."""
    b = state.shape[0]
    view = state.reshape(b, *([2] * n_qubits))
    view = torch.movedim(view, (q0 + 1, q1 + 1), (1, 2)).reshape(b, 4, -1)
    if gate.dim() == 2:
        out = torch.einsum("ij,bjk->bik", gate, view)
    else:
        out = torch.einsum("bij,bjk->bik", gate, view)
    rest = [2] * (n_qubits - 2)
    out = torch.movedim(out.reshape(b, 2, 2, *rest), (1, 2), (q0 + 1, q1 + 1))
    return out.reshape(b, -1)


def product_state(qubit_states: torch.Tensor, bits: torch.Tensor | None = None) -> torch.Tensor:
    """Kronecker product of per-qubit states (B, n, 2) -> (B, 2**n), qubit 0 most significant.

    Amplitude of basis state k is the product over qubits of the amplitude of k's bit: one
    gather and one product, rather than n-1 broadcasts with a trailing dimension of 2.
    ``bits`` is ``basis_bits(n).T`` (n, 2**n), precomputed by callers on a hot path.
    """
    b, n, _ = qubit_states.shape
    if bits is None:
        bits = basis_bits(n, qubit_states.device).T
    picked = torch.gather(qubit_states, 2, bits.expand(b, n, bits.shape[1]))  # (B, n, 2**n)
    return picked.prod(dim=1)

"""Gate matrices as torch tensors, batched over any leading dimensions of the angle.

Convention: a rotation is ``R_P(theta) = exp(-i theta P / 2)`` (PennyLane, Qiskit, torchquantum).
Qubit 0 is the most significant bit of a basis-state index (``|q0 q1 ... q_{n-1}>``).
The gate table (every gate's name, arity, matrix and QASM name) is
:data:`qmarl.quantum.circuit.GATE_TABLE`; the functions here build its parametrised matrices.
"""

from __future__ import annotations

import torch

__all__ = ["complex_dtype_for", "controlled", "rx", "ry", "rz"]


def complex_dtype_for(dtype: torch.dtype) -> torch.dtype:
    """complex64 for float32 (and complex64), complex128 for float64 (and complex128)."""
    if dtype in (torch.float64, torch.complex128):
        return torch.complex128
    return torch.complex64


def _mat(a, b, c, d) -> torch.Tensor:
    """Stack four equal-shape tensors into (..., 2, 2)."""
    return torch.stack([torch.stack([a, b], -1), torch.stack([c, d], -1)], -2)


def rx(theta: torch.Tensor) -> torch.Tensor:
    """RX(theta) = [[cos t/2, -i sin t/2], [-i sin t/2, cos t/2]], shape (..., 2, 2)."""
    c = torch.cos(theta / 2).to(complex_dtype_for(theta.dtype))
    s = torch.sin(theta / 2).to(complex_dtype_for(theta.dtype))
    return _mat(c, -1j * s, -1j * s, c)


def ry(theta: torch.Tensor) -> torch.Tensor:
    """RY(theta) = [[cos t/2, -sin t/2], [sin t/2, cos t/2]], shape (..., 2, 2)."""
    c = torch.cos(theta / 2).to(complex_dtype_for(theta.dtype))
    s = torch.sin(theta / 2).to(complex_dtype_for(theta.dtype))
    return _mat(c, -s, s, c)


def rz(theta: torch.Tensor) -> torch.Tensor:
    """RZ(theta) = diag(exp(-i t/2), exp(i t/2)), shape (..., 2, 2)."""
    half = (theta / 2).to(complex_dtype_for(theta.dtype))
    e = torch.exp(-1j * half)
    zero = torch.zeros_like(e)
    return _mat(e, zero, zero, torch.conj(e))


def controlled(u: torch.Tensor) -> torch.Tensor:
    """The 4x4 controlled-U (control is the first, more significant qubit) for a (..., 2, 2) U."""
    out = torch.zeros(*u.shape[:-2], 4, 4, dtype=u.dtype, device=u.device)
    out[..., 0, 0] = 1
    out[..., 1, 1] = 1
    out[..., 2:, 2:] = u
    return out

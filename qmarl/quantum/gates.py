"""Gate matrices as torch tensors, batched over any leading dimensions of the angle.

Convention: a rotation is ``R_P(theta) = exp(-i theta P / 2)`` (PennyLane, Qiskit, torchquantum).
Qubit 0 is the most significant bit of a basis-state index (``|q0 q1 ... q_{n-1}>``).
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "FIXED_GATES",
    "ROTATIONS",
    "complex_dtype_for",
    "controlled",
    "rotation",
    "rx",
    "ry",
    "rz",
]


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


ROTATIONS = {"rx": rx, "ry": ry, "rz": rz}


def rotation(axis: str, theta: torch.Tensor) -> torch.Tensor:
    """The rotation gate named ``axis`` ('rx', 'ry' or 'rz')."""
    return ROTATIONS[axis](theta)


_S2 = 1 / math.sqrt(2)
FIXED_GATES: dict[str, list[list[complex]]] = {
    "h": [[_S2, _S2], [_S2, -_S2]],
    "x": [[0, 1], [1, 0]],
    "y": [[0, -1j], [1j, 0]],
    "z": [[1, 0], [0, -1]],
    "s": [[1, 0], [0, 1j]],
    "t": [[1, 0], [0, complex(_S2, _S2)]],
}


def fixed(name: str, dtype: torch.dtype, device: torch.device | str | None = None) -> torch.Tensor:
    """A parameter-free single-qubit gate (h, x, y, z, s, t) as a (2, 2) tensor."""
    return torch.tensor(FIXED_GATES[name], dtype=complex_dtype_for(dtype), device=device)


def controlled(u: torch.Tensor) -> torch.Tensor:
    """The 4x4 controlled-U (control is the first, more significant qubit) for a (..., 2, 2) U."""
    out = torch.zeros(*u.shape[:-2], 4, 4, dtype=u.dtype, device=u.device)
    out[..., 0, 0] = 1
    out[..., 1, 1] = 1
    out[..., 2:, 2:] = u
    return out

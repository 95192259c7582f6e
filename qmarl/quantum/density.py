"""Exact noisy simulation by density matrix, batched over inputs, differentiable by autograd.

``rho`` is ``(B, 2^n, 2^n)`` with qubit 0 the most significant bit (as the state vector of
:mod:`qmarl.quantum.statevector`). A gate ``U`` maps ``rho -> U rho U^dagger``; every channel of
:class:`~qmarl.quantum.noise.NoiseModel` follows it on the gate's wires. The readout's
probabilities are the diagonal of ``rho`` after the symmetric bit-flip confusion of every qubit.
Because ``rho`` stays Hermitian, ``U rho U^dagger`` is computed as ``U (U rho)^dagger``: two
applications of ``U`` to the row index, with no separate column pass.
"""

from __future__ import annotations

import math

import torch

from qmarl.quantum import gates as G
from qmarl.quantum.circuit import Circuit, gate
from qmarl.quantum.noise import NoiseModel

__all__ = ["density_probs", "readout_confusion", "simulate_density"]


def _rows(rho: torch.Tensor, u: torch.Tensor, wires: tuple[int, ...], n: int) -> torch.Tensor:
    """``u`` (``(k, k)`` or per-sample ``(B, k, k)``, ``k = 2^len(wires)``) applied to the row
    index of ``rho`` on ``wires`` (the first wire is ``u``'s high bit)."""
    b, d = rho.shape[0], rho.shape[1]
    k = len(wires)
    t = rho.reshape(b, *([2] * n), d)
    front = list(range(1, 1 + k))
    t = torch.movedim(t, [1 + w for w in wires], front).reshape(b, 2**k, -1)
    t = u @ t
    t = torch.movedim(t.reshape(b, *([2] * n), d), front, [1 + w for w in wires])
    return t.reshape(b, d, d)


def _conjugate(rho: torch.Tensor, u: torch.Tensor, wires: tuple[int, ...], n: int) -> torch.Tensor:
    """``u rho u^dagger`` for a Hermitian ``rho``: ``u (u rho)^dagger``."""
    a = _rows(rho, u, wires, n)
    return _rows(a.conj().transpose(-1, -2), u, wires, n)


def _kraus(rho, ops: list[torch.Tensor], wire: int, n: int) -> torch.Tensor:
    return sum(_conjugate(rho, k, (wire,), n) for k in ops)


def _depolarize(rho: torch.Tensor, p: float, wires: tuple[int, ...], n: int) -> torch.Tensor:
    """``(1 - p) rho + p I / 2^k (x) Tr_wires rho``."""
    if p == 0:
        return rho
    b, d = rho.shape[0], rho.shape[1]
    k = len(wires)
    t = rho.reshape(b, *([2] * (2 * n)))
    rows = [1 + w for w in wires]
    cols = [1 + n + w for w in wires]
    # bring the wires' row and column axes to the end: (b, rest rows, rest cols, wires r, wires c)
    t = torch.movedim(t, rows + cols, list(range(2 * n + 1 - 2 * k, 2 * n + 1)))
    t = t.reshape(*t.shape[: 2 * n + 1 - 2 * k], 2**k, 2**k)
    traced = torch.diagonal(t, dim1=-2, dim2=-1).sum(-1)  # (b, rest rows, rest cols)
    eye = torch.eye(2**k, dtype=rho.dtype, device=rho.device) / 2**k
    mixed = traced[..., None, None] * eye
    mixed = mixed.reshape(*mixed.shape[:-2], *([2] * (2 * k)))
    mixed = torch.movedim(mixed, list(range(2 * n + 1 - 2 * k, 2 * n + 1)), rows + cols)
    return (1 - p) * rho + p * mixed.reshape(b, d, d)


def _relax(rho, gamma: float, lam: float, wire: int, n: int) -> torch.Tensor:
    """Amplitude damping ``gamma``, then phase damping ``lam``, on ``wire``."""
    c = G.complex_dtype_for(rho.dtype)
    if gamma > 0:
        k0 = torch.tensor([[1, 0], [0, math.sqrt(1 - gamma)]], dtype=c, device=rho.device)
        k1 = torch.tensor([[0, math.sqrt(gamma)], [0, 0]], dtype=c, device=rho.device)
        rho = _kraus(rho, [k0, k1], wire, n)
    if lam > 0:
        k0 = torch.tensor([[1, 0], [0, math.sqrt(1 - lam)]], dtype=c, device=rho.device)
        k1 = torch.tensor([[0, 0], [0, math.sqrt(lam)]], dtype=c, device=rho.device)
        rho = _kraus(rho, [k0, k1], wire, n)
    return rho


def simulate_density(
    circuit: Circuit,
    x: torch.Tensor | None,
    theta: torch.Tensor | None,
    noise: NoiseModel,
    batch: int | None = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """The density matrix ``(B, 2^n, 2^n)`` after ``circuit`` from ``|0...0>``, every gate
    followed by ``noise``'s channels on its wires."""
    ref = x if x is not None else theta
    real = ref.dtype if ref is not None else dtype
    device = ref.device if ref is not None else None
    b = x.shape[0] if x is not None else (batch or 1)
    n = circuit.n_qubits
    d = 2**n
    rho = torch.zeros(b, d, d, dtype=G.complex_dtype_for(real), device=device)
    rho[:, 0, 0] = 1
    circuit._real = real
    damp1, damp2 = noise.damping(False), noise.damping(True)
    for op in circuit.ops:
        g = gate(op.name)
        angle = circuit._angle(op, x, theta) if g.takes_angle else None
        u = g.unitary(op, angle, real, device)  # (k, k), or (B, k, k) for an input angle
        rho = _conjugate(rho, u, op.wires, n)
        two = g.arity == 2
        rho = _depolarize(rho, noise.p2 if two else noise.p1, op.wires, n)
        gamma, lam = damp2 if two else damp1
        for w in op.wires:
            rho = _relax(rho, gamma, lam, w, n)
    return rho


def readout_confusion(probs: torch.Tensor, flip: float, n: int) -> torch.Tensor:
    """Basis probabilities ``(..., 2^n)`` after every qubit's outcome flips with ``flip``."""
    if flip == 0:
        return probs
    lead = probs.shape[:-1]
    t = probs.reshape(-1, *([2] * n))
    m = torch.tensor([[1 - flip, flip], [flip, 1 - flip]], dtype=probs.dtype, device=probs.device)
    for q in range(n):
        t = torch.movedim(torch.tensordot(t, m, dims=([1 + q], [1])), -1, 1 + q)
    return t.reshape(*lead, 2**n)


def density_probs(
    circuit: Circuit, x: torch.Tensor | None, theta: torch.Tensor | None, noise: NoiseModel
) -> torch.Tensor:
    """Measured basis probabilities ``(B, 2^n)``: the noisy state's diagonal, then readout."""
    rho = simulate_density(circuit, x, theta, noise)
    probs = torch.diagonal(rho, dim1=-2, dim2=-1).real
    return readout_confusion(probs, noise.readout, circuit.n_qubits)

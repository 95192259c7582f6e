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

__all__ = ["density_probs", "fused_density", "readout_confusion", "simulate_density"]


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


def _damping_kraus(gamma: float, lam: float, dtype, device) -> list[torch.Tensor]:
    """The Kraus operators ``(2, 2, 2)`` of amplitude damping ``gamma`` and of phase damping
    ``lam``, in the order they act."""
    amp = [[[1, 0], [0, math.sqrt(1 - gamma)]], [[0, math.sqrt(gamma)], [0, 0]]]
    phase = [[[1, 0], [0, math.sqrt(1 - lam)]], [[0, 0], [0, math.sqrt(lam)]]]
    return [torch.tensor(k, dtype=dtype, device=device) for k in (amp, phase)]


def _relax(rho, gamma: float, lam: float, wire: int, n: int) -> torch.Tensor:
    """Amplitude damping ``gamma``, then phase damping ``lam``, on ``wire``."""
    kraus = _damping_kraus(gamma, lam, rho.dtype, rho.device)
    for rate, ops in zip((gamma, lam), kraus, strict=True):
        if rate > 0:
            rho = _kraus(rho, list(ops), wire, n)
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


# -- the fused path: superoperators ---------------------------------------------------------
# A channel on k qubits is a (4^k, 4^k) superoperator on the row-major vec of its 2^k x 2^k block:
# vec(A X B) = (A kron B^T) vec(X), so rho -> U rho U^dagger is kron(U, conj(U)).


def _sup_unitary(u: torch.Tensor) -> torch.Tensor:
    """``kron(U, conj U)`` for ``(k, k)`` or ``(B, k, k)`` ``U``."""
    k = u.shape[-1]
    out = u[..., :, None, :, None] * u.conj()[..., None, :, None, :]
    return out.reshape(*u.shape[:-2], k * k, k * k)


def _sup_depolarize(p: float, k: int, dtype, device) -> torch.Tensor:
    d = 2**k
    eye = torch.eye(d, dtype=dtype, device=device).reshape(-1)
    return (1 - p) * torch.eye(d * d, dtype=dtype, device=device) + p * torch.outer(eye, eye) / d


def _sup_relax(gamma: float, lam: float, dtype, device) -> torch.Tensor:
    out = torch.eye(4, dtype=dtype, device=device)
    for ks in _damping_kraus(gamma, lam, dtype, device):
        out = _sup_unitary(ks).sum(0) @ out
    return out


def _sup_pair(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The two-qubit superoperator of one-qubit superoperators ``a`` (first wire) and ``b``, on
    the vec of the 4 x 4 block with index ``(r_a r_b, c_a c_b)``."""
    a4 = a.reshape(*a.shape[:-2], 2, 2, 2, 2)  # (r_a', c_a', r_a, c_a)
    b4 = b.reshape(*b.shape[:-2], 2, 2, 2, 2)
    full = torch.einsum("...wxyz,...WXYZ->...wWxXyYzZ", a4, b4)
    return full.reshape(*full.shape[:-8], 16, 16)


def _apply_sup(rho: torch.Tensor, s: torch.Tensor, wires: tuple[int, ...], n: int):
    """A superoperator on ``wires`` (the first wire its high bit) applied to ``rho``."""
    b, d = rho.shape[0], rho.shape[1]
    k = len(wires)
    t = rho.reshape(b, *([2] * (2 * n)))
    src = [1 + w for w in wires] + [1 + n + w for w in wires]
    dst = list(range(2 * n + 1 - 2 * k, 2 * n + 1))
    t = torch.movedim(t, src, dst)
    shape = t.shape
    t = t.reshape(b, -1, 4**k)
    t = t @ s.transpose(-1, -2)
    return torch.movedim(t.reshape(shape), dst, src).reshape(b, d, d)


def fused_density(
    circuit: Circuit, x: torch.Tensor | None, theta: torch.Tensor | None, noise: NoiseModel
) -> torch.Tensor:
    """:func:`simulate_density`, computed with superoperators: the gates and channels on one
    qubit between two-qubit gates are multiplied into one 4 x 4 superoperator (per sample where
    an input sets an angle), which the next two-qubit gate on that qubit absorbs into its
    16 x 16 one; the first ones build the initial product state directly. The paper's circuits
    then cost one pass over ``rho`` per CZ and one per qubit at the end, instead of about ten
    per gate."""
    ref = x if x is not None else theta
    real = ref.dtype if ref is not None else torch.float64
    device = ref.device if ref is not None else None
    c = G.complex_dtype_for(real)
    b = x.shape[0] if x is not None else 1
    n = circuit.n_qubits
    circuit._real = real
    after1 = _sup_depolarize(noise.p1, 1, c, device)
    after1 = _sup_relax(*noise.damping(False), c, device) @ after1
    relax2 = _sup_relax(*noise.damping(True), c, device)
    after2 = _sup_pair(relax2, relax2) @ _sup_depolarize(noise.p2, 2, c, device)
    pending: list[torch.Tensor | None] = [None] * n
    rho = None  # built from the first superoperators once a two-qubit gate needs it

    def start() -> torch.Tensor:
        zero = torch.tensor([1, 0, 0, 0], dtype=c, device=device)
        out = None
        for q in range(n):
            s = pending[q]
            v = zero if s is None else s @ zero
            m = v.reshape(-1, 2, 2).expand(b, 2, 2)
            out = (
                m
                if out is None
                else (out[:, :, None, :, None] * m[:, None, :, None, :]).reshape(
                    b, out.shape[1] * 2, out.shape[2] * 2
                )
            )
            pending[q] = None
        return out

    for op in circuit.ops:
        g = gate(op.name)
        angle = circuit._angle(op, x, theta) if g.takes_angle else None
        u = g.unitary(op, angle, real, device)
        if g.arity == 1:
            q = op.wires[0]
            s = after1 @ _sup_unitary(u)
            pending[q] = s if pending[q] is None else s @ pending[q]
            continue
        if rho is None:
            rho = start()
        a, w = op.wires
        eye = torch.eye(4, dtype=c, device=device)
        before = _sup_pair(
            pending[a] if pending[a] is not None else eye,
            pending[w] if pending[w] is not None else eye,
        )
        pending[a] = pending[w] = None
        rho = _apply_sup(rho, after2 @ _sup_unitary(u) @ before, op.wires, n)
    if rho is None:
        rho = start()
    for q in range(n):
        if pending[q] is not None:
            rho = _apply_sup(rho, pending[q], (q,), n)
    return rho


def density_probs(
    circuit: Circuit,
    x: torch.Tensor | None,
    theta: torch.Tensor | None,
    noise: NoiseModel,
    method: str = "fused",
) -> torch.Tensor:
    """Measured basis probabilities ``(B, 2^n)``: the noisy state's diagonal, then readout.
    ``method``: ``"fused"`` (superoperators) or ``"reference"`` (gate by gate)."""
    if method not in ("fused", "reference"):
        raise ValueError(f"density method must be fused or reference, got {method!r}")
    sim = fused_density if method == "fused" else simulate_density
    rho = sim(circuit, x, theta, noise)
    probs = torch.diagonal(rho, dim1=-2, dim2=-1).real
    return readout_confusion(probs, noise.readout, circuit.n_qubits)

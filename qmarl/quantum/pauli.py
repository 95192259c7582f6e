"""Exact noisy expectations in the Heisenberg picture, on the Pauli basis (the fast noisy path).

Every channel of :class:`~qmarl.quantum.noise.NoiseModel` and every gate is a real *Pauli
transfer matrix* (PTM) ``R`` on the vector ``r_P = Tr(P rho)`` of Pauli expectations
(``P`` in ``{I, X, Y, Z}^n``, qubit 0 the first factor): a rotation turns a 2-D plane of the
Bloch vector, CZ is a signed permutation of the 16 two-qubit Paulis, depolarizing is diagonal,
amplitude and phase damping are per-qubit 4 x 4 maps, a readout bit flip scales Y and Z by
``1 - 2 f``. An expectation is ``<O> = o . r`` for ``O = sum_P o_P P``, so moving the channel
``R`` from the state onto the observable (the Heisenberg picture) is ``o -> R^T o``.

For a :class:`~qmarl.quantum.vqc.VQC` this splits the noisy circuit in two:

* the **encoder** is one- and zero-qubit gates only, each followed by one-qubit noise: the
  encoded state stays a product of per-qubit mixed states, each a Bloch 4-vector computed per
  sample in closed form (no density matrix);
* everything after it (the trainable ansatz, its noise and the readout error) does not depend
  on the input. The measured observables are moved back through it *once per parameter
  value*: the one-qubit gates and channels on a wire are multiplied into the next two-qubit
  gate's 16 x 16 PTM (the ones after a wire's last two-qubit gate into that gate's), so the
  paper's circuits cost one pass over the ``(J, 4^n)`` observable tensor per CZ (16 for the
  actor), whatever the batch. The result is cached while the parameters are unchanged (a
  rollout's every round).

Each sample's expectation is then the overlap of that tensor with its product state,
``sum_P o_P prod_q r_q[P_q]``: one GEMM of the two half-register products, restricted to the
Pauli letters the encoder can reach (``I, X, Z`` for RY angle encoding: 81 x 81 instead of
256 x 256). Exact (no sampling), differentiable by autograd through both halves, and equal
to the density-matrix simulator of :mod:`qmarl.quantum.density` to rounding
(``tests/test_noise_heisenberg.py``).
"""

from __future__ import annotations

import math

import torch

from qmarl.quantum.noise import NoiseModel

__all__ = ["HeisenbergEngine", "ptm_of_unitary", "rotation_ptms", "walsh_hadamard"]

_AXES = {"rx": 0, "ry": 1, "rz": 2}


def _pauli_matrices(dtype=torch.complex128) -> torch.Tensor:
    """I, X, Y, Z as (4, 2, 2)."""
    return torch.tensor(
        [[[1, 0], [0, 1]], [[0, 1], [1, 0]], [[0, -1j], [1j, 0]], [[1, 0], [0, -1]]], dtype=dtype
    )


def ptm_of_unitary(u: torch.Tensor) -> torch.Tensor:
    """The PTM ``R[i, j] = Re Tr(P_i U P_j U^dagger) / d`` of a one- or two-qubit unitary
    ``(..., d, d)``, ``d = 2`` or ``4`` (Pauli index ``4 a + b`` for wires ``(a, b)``)."""
    p = _pauli_matrices(u.dtype).to(u.device)
    if u.shape[-1] == 4:
        p = torch.kron(p[:, None], p[None, :]).reshape(16, 4, 4)  # P_a (x) P_b
    d = u.shape[-1]
    out = torch.einsum("iab,...bc,jcd,...ad->...ij", p, u, p, u.conj())
    return out.real / d


def _rotation_basis(dtype, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(E0, Ec, Es), each (3, 4, 4) for RX, RY, RZ: ``R(theta) = E0 + cos(theta) Ec +
    sin(theta) Es`` on ``(1, <X>, <Y>, <Z>)``; ``R_P(theta) = exp(-i theta P / 2)`` turns the
    Bloch vector about axis P by theta."""
    e0 = torch.zeros(3, 4, 4, dtype=dtype, device=device)
    ec = torch.zeros_like(e0)
    es = torch.zeros_like(e0)
    for axis, (i, j) in enumerate(((2, 3), (3, 1), (1, 2))):  # the plane each axis turns
        e0[axis, 0, 0] = 1
        k = 6 - i - j  # the axis itself
        e0[axis, k, k] = 1
        ec[axis, i, i] = ec[axis, j, j] = 1
        es[axis, j, i], es[axis, i, j] = 1, -1  # (i, j) -> (c i - s j, s i + c j)
    return e0, ec, es


def rotation_ptms(angles: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """PTMs ``(..., 4, 4)`` of rotations at ``angles`` (...) about ``axes`` (long, broadcast
    against ``angles``; 0, 1, 2 = RX, RY, RZ)."""
    e0, ec, es = _rotation_basis(angles.dtype, angles.device)
    c, s = torch.cos(angles)[..., None, None], torch.sin(angles)[..., None, None]
    return e0[axes] + c * ec[axes] + s * es[axes]


def _one_qubit_noise(noise: NoiseModel, two_qubit: bool, dtype, device) -> torch.Tensor:
    """The PTM of the relaxation after a gate; with ``two_qubit=False`` the one-qubit
    depolarizing before it as well (the order of :mod:`qmarl.quantum.density`)."""
    gamma, lam = noise.damping(two_qubit)
    a, ph = math.sqrt(1 - gamma), math.sqrt(1 - lam)
    amp = torch.diag(torch.tensor([1, a, a, 1 - gamma], dtype=dtype, device=device))
    amp[3, 0] = gamma  # <Z> -> (1 - gamma) <Z> + gamma: decay towards |0>
    phase = torch.diag(torch.tensor([1, ph, ph, 1], dtype=dtype, device=device))
    out = phase @ amp
    if not two_qubit:
        p = noise.p1
        out = out @ torch.diag(torch.tensor([1, 1 - p, 1 - p, 1 - p], dtype=dtype, device=device))
    return out


def _two_qubit_noise(noise: NoiseModel, dtype, device) -> torch.Tensor:
    """The 16 x 16 PTM after a two-qubit gate: depolarizing ``p2``, then relaxation per wire."""
    depol = torch.full((16,), 1 - noise.p2, dtype=dtype, device=device)
    depol[0] = 1
    relax = _one_qubit_noise(noise, True, dtype, device)
    return torch.kron(relax, relax) @ torch.diag(depol)


def _readout_ptm(flip: float, dtype, device) -> torch.Tensor:
    """A bit flip with probability ``flip`` before a Z measurement: Y, Z scaled by 1 - 2 f."""
    return torch.diag(torch.tensor([1, 1, 1 - 2 * flip, 1 - 2 * flip], dtype=dtype, device=device))


_CZ = ptm_of_unitary(torch.diag(torch.tensor([1, 1, 1, -1], dtype=torch.complex128)))


def walsh_hadamard(diag: torch.Tensor, n: int) -> torch.Tensor:
    """The coefficients ``(2^n, J)`` on ``{I, Z}^n`` (index bit 1 = Z, qubit 0 the high bit)
    of diagonal observables given by their values ``(2^n, J)``: ``O = sum_S o_S Z_S``."""
    j = diag.shape[1]
    t = diag.reshape(*([2] * n), j)
    h = torch.tensor([[0.5, 0.5], [0.5, -0.5]], dtype=diag.dtype, device=diag.device)  # I, Z
    for q in range(n):
        t = torch.movedim(torch.tensordot(h, t, dims=([1], [q])), 0, q)
    return t.reshape(2**n, j)


class HeisenbergEngine:
    """The noisy expectations of a VQC (its encoder, ansatz and readout) under ``noise``."""

    def __init__(self, vqc, noise: NoiseModel):
        self.n = vqc.n_qubits
        self.encoder, self.ansatz, self.n_inputs = vqc.encoder, vqc.ansatz, vqc.n_inputs
        self.noise = noise
        self._cache: dict = {}
        self._constants: dict = {}
        self.built = 0  # observable tensors computed (cache misses), for tests and benchmarks
        self.support = [self._reachable(q) for q in range(self.n)]

    def _reachable(self, q: int) -> list[int]:
        """The Pauli letters in which the encoded state of qubit ``q`` can have weight (the
        channels keep zeros: a Y-free Bloch vector stays Y-free): ``I, X, Z`` after RY."""
        enc = self.encoder
        if q * enc.slots >= self.n_inputs:
            return [0, 3]  # no encoding gate: |0>
        if enc.kind == "angle":
            return {"ry": [0, 1, 3], "rx": [0, 2, 3], "rz": [0, 3]}[enc.axis]
        return [0, 1, 2, 3]

    # -- the input-independent part: observables moved back through the ansatz ---------------
    def _schedule(self, theta: torch.Tensor, dtype, device):
        """The ansatz and readout as two-qubit PTMs ``[(wires, (S, 16, 16))]`` in circuit
        order, with every one-qubit gate and channel absorbed, and the one-qubit PTMs
        ``{qubit: (S, 4, 4)}`` of wires that no two-qubit gate touches."""
        n, s = self.n, theta.shape[0]
        angles = self.ansatz.block_angles(theta)  # (S, L, 3, n), zeros past n_rotations
        n_blocks = angles.shape[1]
        axes = torch.arange(3, device=device)[None, :, None].expand(n_blocks, 3, n)
        exists = torch.arange(n_blocks * 3 * n, device=device).view(n_blocks, 3, n)
        exists = (exists < self.ansatz.n_rotations)[..., None, None]
        noise1 = _one_qubit_noise(self.noise, False, dtype, device)
        eye = torch.eye(4, dtype=dtype, device=device)
        gates = torch.where(exists, noise1 @ rotation_ptms(angles, axes), eye)  # (S, L, 3, n)
        blocks = gates[:, :, 2] @ gates[:, :, 1] @ gates[:, :, 0]  # RZ RY RX: (S, L, n, 4, 4)
        two = _two_qubit_noise(self.noise, dtype, device) @ _CZ.to(device, dtype)
        pending: list[torch.Tensor | None] = [None] * n
        ops: list[list] = []
        for b, complete in enumerate(self.ansatz.complete):
            for q in range(n):
                m = blocks[:, b, q]
                pending[q] = m if pending[q] is None else m @ pending[q]
            if not complete:
                continue
            for a, w in self.ansatz.ring():
                before = _kron_batched(pending[a], pending[w], eye)
                pending[a] = pending[w] = None
                ops.append([(a, w), (two @ before).expand(s, 16, 16)])
        flip = _readout_ptm(self.noise.readout, dtype, device)
        alone = {}
        for q in range(n):
            after = flip if pending[q] is None else flip @ pending[q]
            last = next((op for op in reversed(ops) if q in op[0]), None)
            if last is None:
                alone[q] = after.expand(s, 4, 4)
            elif last[0][0] == q:
                last[1] = _kron_batched(after.expand(s, 4, 4), None, eye) @ last[1]
            else:
                last[1] = _kron_batched(None, after.expand(s, 4, 4), eye) @ last[1]
        return ops, alone

    def observables(self, theta: torch.Tensor, diag: torch.Tensor, key: str = "readout"):
        """``(h, layout, letters, alone)`` for one parameter row ``theta`` ``(1, P)``: the
        observables ``diag`` ``(2^n, J)`` moved back to just after the encoder. ``h`` is
        ``(N, J)`` with its qubit axes in the order ``layout``, axis ``q`` holding the Pauli
        letters ``letters[q]`` only (a diagonal observable starts on ``I, Z``; a wire's last
        pull-back keeps only what its encoded state can reach); ``alone`` the one-qubit PTMs of
        wires that no two-qubit gate touches."""
        ops, alone = self._schedule(theta, theta.dtype, theta.device)
        n = self.n
        letters = {q: [0, 3] for q in range(n)}
        layout = list(range(n))
        if ops:
            layout = _layout_for(layout, ops[-1][0], n, diag.shape[1])
        h = self._initial(diag, key, theta.dtype, layout)
        first = {}  # each wire's first two-qubit op in circuit order: its last pull-back
        for i, (wires, _) in enumerate(ops):
            for q in wires:
                first.setdefault(q, i)
        for i in range(len(ops) - 1, -1, -1):
            wires, r = ops[i]
            keep = {q: self.support[q] if first[q] == i else [0, 1, 2, 3] for q in wires}
            h, layout = _pull_back(h, layout, letters, r[0], wires, keep, n)
        return h, layout, letters, {q: m[0] for q, m in alone.items()}

    def _initial(self, diag: torch.Tensor, name: str, dtype, layout) -> torch.Tensor:
        """The ``I, Z`` coefficients ``(2^n, J)`` of the diagonal observables ``diag`` (named
        ``name``: one name, one matrix), qubit axes in ``layout``; parameter-free, made once."""
        key = (name, tuple(diag.shape), dtype, str(diag.device), tuple(layout))
        o = self._constants.get(key)
        if o is None:
            with torch.inference_mode(False), torch.no_grad():
                o = walsh_hadamard(diag.to(dtype), self.n)  # (2^n, J)
                o = o.reshape(*([2] * self.n), -1).permute(*layout, self.n)
                o = o.reshape(2**self.n, -1).contiguous()
            self._constants[key] = o
        return o

    def _cached(self, theta: torch.Tensor, diag: torch.Tensor, key: str):
        """:meth:`observables` of every parameter row, from the cache when nothing needs its
        gradient and the parameters are unchanged."""
        grad = torch.is_grad_enabled() and theta.requires_grad
        key = (key, theta.shape[0])  # the parameters' own and their shifted rows apart
        entry = None if grad else self._cache.get(key)
        if (
            entry is not None
            and entry[0].shape == theta.shape
            and entry[0].dtype == theta.dtype
            and entry[0].device == theta.device
            and torch.equal(entry[0], theta)
        ):
            return entry[1]
        parts = [self.observables(theta[i : i + 1], diag, key[0]) for i in range(theta.shape[0])]
        self.built += 1
        if grad:
            return parts
        with torch.inference_mode(False):
            self._cache[key] = (theta.detach().clone(), parts)
        return parts

    # -- the per-sample part: the encoded product state -------------------------------------
    def bloch(self, x: torch.Tensor) -> torch.Tensor:
        """Per-qubit Pauli vectors ``(B, n, 4)`` of the noisy encoded product state."""
        b, k = x.shape
        enc = self.encoder
        slots = enc.slots
        pad = enc.capacity - k
        xs = torch.cat([x, x.new_zeros(b, pad)], dim=1) if pad else x
        angles = enc.scale * xs.reshape(b, self.n, slots)
        noise1 = _one_qubit_noise(self.noise, False, x.dtype, x.device)
        r = x.new_zeros(b, self.n, 4)
        r[..., 0] = 1
        r[..., 3] = 1  # |0>
        exists = torch.arange(enc.capacity, device=x.device).view(self.n, slots) < k
        for s, name in enumerate(enc.gates):
            axes = torch.full((self.n,), _AXES[name], device=x.device)
            g = noise1 @ rotation_ptms(angles[:, :, s], axes)  # (B, n, 4, 4)
            new = (g @ r[..., None])[..., 0]
            r = torch.where(exists[:, s, None], new, r)
        return r

    def expectations(
        self, x: torch.Tensor, theta: torch.Tensor, diag: torch.Tensor, key: str = "readout"
    ) -> torch.Tensor:
        """``<O_j>`` ``(S, B, J)`` on the noisy device for inputs ``x`` ``(B, n_inputs)``,
        parameters ``theta`` ``(S, P)`` and diagonal observables ``diag`` ``(2^n, J)``."""
        r = self.bloch(x.to(theta.dtype))
        parts = self._cached(theta, diag, key)
        return torch.stack([_overlap(*part, r, self.n) for part in parts])


def _kron_batched(a, b, eye):
    """``kron(a, b)`` ``(S, 16, 16)`` of ``(S, 4, 4)`` factors (None: identity)."""
    a = eye if a is None else a
    b = eye if b is None else b
    out = a[..., :, None, :, None] * b[..., None, :, None, :]
    return out.reshape(*out.shape[:-4], 16, 16)


def _layout_for(layout: list[int], wires, n: int, j: int) -> list[int]:
    """A qubit-axis order in which ``wires`` are neighbours, ``layout`` itself when they are.

    Ring neighbours ``(a, a + 1)`` go to the end of the ring's order rotated, so that the ring's
    pairs before them in the circuit, which the Heisenberg picture meets next, are neighbours
    at the positions below: the last two positions (``[a + 2, ..., a, a + 1]``) for at most 4
    observables ``j``, else one before (the last two axes with ``j`` columns are a slow GEMM)."""
    a, w = wires
    pa, pw = layout.index(a), layout.index(w)
    if abs(pa - pw) == 1:
        return layout
    tail = 1 if j > 4 and n >= 4 else 0
    ring = [(w + 1 + tail + i) % n for i in range(n)]
    if ring[n - 2 - tail : n - tail] == [a, w]:
        return ring
    return [q for q in range(n) if q not in (a, w)] + [a, w]


class _PairPullBack(torch.autograd.Function):
    """``out = R^T h`` on the pair axis of ``h`` viewed ``(A, 16, C)``: one batched GEMM
    forward, two backward (torch's own ``matmul`` backward copies on these shapes); ``R`` may be
    a ``(d_in, d_out)`` block of the 16 x 16. With few columns (``C <= 4``: the last pair of axes
    and few observables) it is one plain GEMM with ``R (x) I_C`` instead, since a batch of
    thousands of 16 x d by d x C products is slow."""

    @staticmethod
    def forward(ctx, h3, r):
        ctx.save_for_backward(h3, r)
        h3, r = h3.detach(), r.detach()  # torch.matmul copies for inputs that require grad
        a, din, c = h3.shape
        if c <= 4:
            return (h3.reshape(a, -1) @ _kron_eye(r, c)).view(a, -1, c)
        return torch.matmul(r.transpose(0, 1), h3)

    @staticmethod
    def backward(ctx, grad):
        h3, r = (t.detach() for t in ctx.saved_tensors)
        grad = grad.detach().contiguous()
        a, din, c = h3.shape
        if c <= 4:
            flat_g = grad.reshape(a, -1)
            grad_h = grad_r = None
            if ctx.needs_input_grad[0]:
                grad_h = (flat_g @ _kron_eye(r, c).T).view(a, din, c)
            if ctx.needs_input_grad[1]:
                full = (h3.reshape(a, -1).T @ flat_g).view(din, c, -1, c)
                grad_r = torch.diagonal(full, dim1=1, dim2=3).sum(-1)
            return grad_h, grad_r
        grad_h = torch.matmul(r, grad) if ctx.needs_input_grad[0] else None
        grad_r = None
        if ctx.needs_input_grad[1]:
            grad_r = torch.bmm(h3, grad.transpose(1, 2)).sum(0)
        return grad_h, grad_r


_PAIR_INDEX: dict = {}


def _pair_index(lu: tuple, lv: tuple, ordered: bool, device):
    """The rows of a 16 x 16 PTM (Pauli index ``4 P_a + P_w``) for letters ``lu`` on the axis
    before and ``lv`` on the one after (``ordered``: the axis before is wire ``a``), as a long
    tensor; None for all 16 in order."""
    key = (lu, lv, ordered, str(device))
    if key not in _PAIR_INDEX:
        idx = [4 * (x if ordered else y) + (y if ordered else x) for x in lu for y in lv]
        _PAIR_INDEX[key] = None if idx == list(range(16)) else torch.tensor(idx, device=device)
    return _PAIR_INDEX[key]


def _kron_eye(r: torch.Tensor, c: int) -> torch.Tensor:
    """``R (x) I_c``: ``R`` acting on the pair index of a ``(d, c)`` block, flattened."""
    eye = torch.eye(c, dtype=r.dtype, device=r.device)
    return (r[:, None, :, None] * eye[None, :, None, :]).reshape(r.shape[0] * c, -1)


def _pull_back(h, layout: list[int], letters: dict, r: torch.Tensor, wires, keep: dict, n: int):
    """``h <- R^T h`` on ``wires`` (``r`` ``(16, 16)``, Pauli index ``4 P_a + P_w``) for ``h``
    ``(N, J)`` holding ``letters`` per axis, keeping the output letters ``keep`` per wire
    (``letters`` is updated). One batched GEMM when the wires are neighbours in ``layout``,
    else after one re-layout (a copy)."""
    dims = [len(letters[q]) for q in layout]
    new = _layout_for(layout, wires, n, h.shape[-1])
    if new != layout:
        c = layout.index(new[0])
        if new == layout[c:] + layout[:c]:  # a rotation: one 2-D transpose
            h = h.reshape(math.prod(dims[:c]), math.prod(dims[c:]), -1).transpose(0, 1)
        else:
            h = h.reshape(*dims, -1).permute(*[layout.index(q) for q in new], n)
        layout = new
        dims = [len(letters[q]) for q in layout]
        h = h.reshape(math.prod(dims), -1)
    p = min(layout.index(wires[0]), layout.index(wires[1]))
    u, v = layout[p], layout[p + 1]
    a = wires[0]

    rows = _pair_index(tuple(letters[u]), tuple(letters[v]), u == a, r.device)
    cols = _pair_index(tuple(keep[u]), tuple(keep[v]), u == a, r.device)
    sub = r if rows is None else r.index_select(0, rows)
    sub = sub if cols is None else sub.index_select(1, cols)
    j = h.shape[-1]
    h3 = h.reshape(math.prod(dims[:p]), sub.shape[0], math.prod(dims[p + 2 :]) * j)
    out = _PairPullBack.apply(h3, sub)
    letters[u], letters[v] = keep[u], keep[v]
    return out.reshape(-1, j), layout


def _overlap(h, layout, letters, alone, r, n):
    """``sum_P h[P, j] prod_q r[b, q, P_q]`` ``(B, J)`` over the letters ``h`` holds."""
    j = h.shape[-1]
    if alone:  # wires without a two-qubit gate: their whole circuit on the product state
        r = r.clone()
        for q, m in alone.items():
            r[:, q] = r[:, q] @ m.T
    vecs = [r[:, q, letters[q]] for q in layout]  # (B, d_q) in layout order
    half = n // 2
    right = _product(vecs[half:])  # (B, prod d)
    if not half:
        return right @ h
    left = _product(vecs[:half])
    t = (left @ h.reshape(left.shape[1], -1)).reshape(-1, right.shape[1], j)
    return (t * right[:, :, None]).sum(1)


def _product(vecs: list[torch.Tensor]) -> torch.Tensor:
    """Kronecker product of per-qubit vectors ``(B, d_q)`` -> ``(B, prod d_q)``."""
    out = vecs[0]
    for v in vecs[1:]:
        out = (out[:, :, None] * v[:, None, :]).flatten(-2)
    return out

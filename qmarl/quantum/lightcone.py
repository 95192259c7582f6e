"""The circuit in the Heisenberg picture, on its light cone: every output a few hundred Pauli terms.

The paper's output is ``<O> = <0| U_enc^dagger U_VQC^dagger M U_VQC U_enc |0>`` (§IV-C, eqs.
for ``<O_a>`` and ``<O_c>``). Read from the middle, ``U_VQC^dagger M U_VQC`` does not depend on
the input: it is computed once per parameter value and then met by every sample's encoded
product state. On the Pauli basis that is cheap for shallow circuits, because a measured ``Z_q``
only spreads over its light cone:

* a block's rotations ``R = RZ(c) RY(b) RX(a)`` on qubit ``q`` map a Pauli letter
  ``sigma_u -> R^dagger sigma_u R = sum_v R_q[u, v] sigma_v``, with ``R_q = Rz(c) Ry(b) Rx(a)``
  the 3 x 3 rotation of the Bloch sphere (``Tr(sigma_v R^dagger sigma_u R) / 2`` is its entry);
  the identity letter stays;
* a CZ is a signed permutation of Pauli strings (``X_a -> X_a Z_b``, ``X_a X_b -> Y_a Y_b``, ...),
  so the ring between two blocks only renames terms; the last block's ring commutes with the
  diagonal readout and is dropped;
* the encoded state is a product of one-qubit states with Bloch vectors ``r_q``, so a string's
  expectation is ``prod_q r_q[P(q)]`` (``r[I] = 1``); letters an encoder cannot reach (``Y``
  after RY angle encoding, ``X`` and ``Y`` on a qubit without input) have expectation 0 and
  their terms are dropped.

Hence ``<O_o>(x) = sum_t T_ot(theta) m_t(x)`` with ``m_t = prod_q r_q[P_t(q)]``: for the paper's
actor 74 terms per output (10 for qubits 6 and 7), each on at most 5 qubits, 464 in all; for
the critic 381; against 2^8 = 256 complex amplitudes per sample pushed through every gate in
the Schrödinger picture. The
coefficients ``T`` depend on the parameters only and the monomials ``m`` on the inputs only, so
a forward is one matrix product of the two over the whole batch, and the parameters' gradient
is ``dL/dT = m g`` (one more) followed by a batch-independent sweep: no per-sample backward
unless the input itself needs a gradient.

**Structure and values.** Which terms arise, along which Pauli paths, is a property of the
circuit (qubits, rotation count, encoder, readout), found once by propagating strings
symbolically (:class:`Structure`, in :mod:`qmarl.quantum.lightcone_paths`); the coefficients
are products of rotation entries along the paths, one gather and one product per layer
(:class:`Plan`). Consecutive block layers are composed into one when that adds no entries,
so for the paper's circuits the whole ansatz is one layer (3,096 paths for the actor, 3,330
for the critic, at most 9 rotation entries each). A circuit whose light cone holds more than
:data:`MAX_TERMS` terms or :data:`MAX_ENTRIES` path entries per layer (deep circuits, a
probability readout) has no structure here and is left to the Schrödinger-picture paths.

**The batch.** Each sample's monomials are products of the Kronecker products of the reachable
letters ``(1, r_q[...])`` of four-qubit chunks (3^4 = 81 entries per chunk for RY encoding,
4^4 = 256 for dense), gathered at the terms' letters: on the CPU one compiled loop over the terms
(:mod:`qmarl.quantum.kernels`, the same bits as the gathers and products it replaces). Tensors
over the batch keep the batch as the last (contiguous) axis, so every gather copies whole rows
and the outputs are one GEMM ``T^T (S * n_out, N) @ m (N, B)``.

**Backward.** The contraction is one autograd node (:class:`LightconeExpectation`) with a
hand-written backward: ``dL/dT = g m^T`` (one GEMM), then through the paths' products (each
factor's gradient is the product of the path's other factors) to the rotation entries, and to
the angles by the entries' own derivatives, which the forward's single GEMM of trig products
already tabled (``dR/da = Rz Ry dRx/da`` and so on, linear in the same 27 products). Only when
the input needs a gradient (trainable input weights) does ``dL/dm = T^T g`` continue: into the
chunks' Kronecker products by :class:`ChunkProduct`'s own backward (the compiled loop's twin;
on the CPU with one parameter set, :class:`LightconeOfKron` takes ``T^T g`` term by term inside
that loop, each term having one output), then by autograd through the Kronecker products and
the encoder. All of it is real arithmetic; nothing is complex.

Everything that depends on ``theta`` alone is a :class:`Plan`, cached while ``theta``'s values
are unchanged (compared by value, as the adjoint path's plan).
"""

from __future__ import annotations

import math

import torch

from qmarl.quantum import kernels
from qmarl.quantum.ansatz import Ansatz, PlanCache
from qmarl.quantum.encoding import Encoding
from qmarl.quantum.lightcone_paths import (
    ENTRIES,
    MAX_ENTRIES,
    MAX_TERMS,
    MINUS_ONE,
    ONE,
    Structure,
    rotation_map,
    trig_index,
)
from qmarl.quantum.measure import Readout

__all__ = [
    "MAX_ENTRIES",
    "MAX_TERMS",
    "LightconeEngine",
    "LightconeExpectation",
    "Plan",
    "Structure",
]

CHUNK = 4
"""qubits per Kronecker chunk of the per-sample monomials"""


class Plan:
    """The ``theta``-dependent part, for ``theta`` (S, P): the rotation table and ``dense``
    (S * n_out, N), each term's coefficient in its output's row, so that the outputs of
    monomials ``m`` (N, B) are ``dense @ m``."""

    def __init__(self, engine: LightconeEngine, theta: torch.Tensor):
        self.theta = theta.detach().clone()
        c = engine.constants(theta.device, theta.dtype)
        s, self.n = theta.shape[0], engine.n
        ang = engine.ansatz.block_angles(self.theta).view(s, -1)  # (S, L * 3 * n)
        trig = torch.cat([torch.ones_like(ang[:, :1]), torch.cos(ang), torch.sin(ang)], 1)
        products = trig.index_select(1, c["trig_index"]).view(s, -1, 27, 3).prod(-1)
        self.entries = (products @ c["rotation_map"]).view(s, -1, self.n, ENTRIES)
        table = self.entries.view(s, -1)
        coeff = None
        self.saved = []  # per layer: the gathered factors (S, E, k) and their products (S, E)
        for layer in c["layers"]:
            full = table if coeff is None else torch.cat([table, coeff], 1)
            g = full.index_select(1, layer["flat_index"]).view(s, -1, layer["k"])
            v = g.prod(-1)  # the sign is the first factor
            self.saved.append((full.shape[1], g, v))
            if layer["dst"] is not None:
                v = v.new_zeros(s, layer["n_out"]).index_add_(1, layer["dst"], v)
            coeff = v
        self.width = table.shape[1]
        self.dense = coeff.view(-1, engine.structure.n_terms)  # the last layer's layout
        self._own: torch.Tensor | None = None

    def own_coefficients(self, engine: LightconeEngine) -> torch.Tensor:
        """(N,) each term's coefficient in its own output's row of ``dense`` (one parameter
        set): the only entry of its column that can be nonzero."""
        if self._own is None:
            rows = engine.constants(self.dense.device, self.dense.dtype)["term_output"]
            self._own = self.dense.gather(0, rows[None])[0].contiguous()
        return self._own

    def backward(self, engine: LightconeEngine, grad_dense: torch.Tensor) -> torch.Tensor:
        """``dL/dtheta`` (S, P) from ``dL/d dense`` (S, n_out * N)."""
        c = engine.constants(self.theta.device, self.theta.dtype)
        s = self.theta.shape[0]
        grad_table, grad = None, grad_dense
        for layer, (width, g, v) in zip(reversed(c["layers"]), reversed(self.saved), strict=True):
            gv = grad if layer["dst"] is None else grad.index_select(1, layer["dst"])
            contrib = _weighted_others(g, v, gv).view(s, -1)
            full = contrib.new_zeros(s, width).index_add_(1, layer["flat_index"], contrib)
            head = full[:, : self.width]
            grad_table = head if grad_table is None else grad_table + head
            grad = full[:, self.width :]
        grad_rot = grad_table.view(s, -1, ENTRIES)[:, :, None, :9]  # (S, L * n, 1, 9)
        jac = self.entries.view(s, -1, ENTRIES)[..., 9:36].unflatten(-1, (3, 9))
        grad_angles = (jac * grad_rot).sum(-1).view(s, -1)  # (S, L * n * 3 angles)
        return grad_angles.index_select(1, c["angle_order"])


class LightconeExpectation(torch.autograd.Function):
    """``<O>`` (S, B, n_out) = the plan's coefficients against monomials (N, B)."""

    @staticmethod
    def forward(ctx, mono, theta, engine: LightconeEngine, plan: Plan):
        ctx.engine, ctx.plan = engine, plan
        ctx.save_for_backward(mono)
        return (plan.dense @ mono).view(theta.shape[0], -1, mono.shape[1]).transpose(1, 2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        (mono,) = ctx.saved_tensors
        plan = ctx.plan
        g = grad_out.transpose(1, 2).reshape(-1, mono.shape[1])  # (S * O, B)
        grad_mono = plan.dense.T @ g if ctx.needs_input_grad[0] else None
        grad_theta = None
        if ctx.needs_input_grad[1]:
            grad_dense = (g @ mono.T).view(plan.theta.shape[0], -1)  # (S, O * N)
            grad_theta = plan.backward(ctx.engine, grad_dense)
        return grad_mono, grad_theta, None, None


class LightconeOfKron(torch.autograd.Function):
    """:class:`ChunkProduct` then :class:`LightconeExpectation` as one node, for one parameter
    set on the CPU, when the input needs a gradient: the backward's ``dL/dm = dense^T g`` is
    each term's coefficient times its output's row of ``g`` (the GEMM's value: a column of
    ``dense`` holds one entry that can be nonzero), taken term by term inside the compiled loop
    that sends it on into the Kronecker products (:func:`kernels.chunk_product_grad_of_outputs`),
    so no (N, B) gradient is made. The same bits as the two nodes."""

    @staticmethod
    def forward(ctx, kron, theta, engine: LightconeEngine, plan: Plan):
        c = engine.constants(kron.device, kron.dtype)
        mono = _chunk_product(kron, c["gather"], c["chunks"])
        ctx.engine, ctx.plan = engine, plan
        ctx.save_for_backward(kron, mono)
        return (plan.dense @ mono).view(1, -1, mono.shape[1]).transpose(1, 2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        kron, mono = ctx.saved_tensors
        engine, plan = ctx.engine, ctx.plan
        g = grad_out.transpose(1, 2).reshape(-1, mono.shape[1])  # (O, B), a view or a copy
        grad_kron = grad_theta = None
        if ctx.needs_input_grad[0]:
            c = engine.constants(kron.device, kron.dtype)
            grad_kron = kron.new_zeros(kron.shape)
            kernels.chunk_product_grad_of_outputs(
                kron.detach().contiguous().numpy(),
                c["gather"].numpy(),
                c["chunks"],
                g.contiguous().numpy(),  # (the GEMM below takes g as it is: its sums' order)
                c["term_output"].numpy(),
                plan.own_coefficients(engine).numpy(),
                grad_kron.numpy(),
            )
        if ctx.needs_input_grad[1]:
            grad_theta = plan.backward(engine, (g @ mono.T).view(1, -1))
        return grad_kron, grad_theta, None, None


class ChunkProduct(torch.autograd.Function):
    """The monomials ``m_t = prod_c kron_c[t]`` (N, B) of the chunks' Kronecker products ``kron``
    (C * d^w, B), gathered at ``gather`` (C * N): when the input needs a gradient, one node
    whose backward adds each chunk's share straight into ``kron``'s gradient (autograd's would
    stack the C shares first). The products are taken in the forward's order, chunk 0 first,
    and their gradients in autograd's, so the bits are those of the plain products."""

    @staticmethod
    def forward(ctx, kron, gather, chunks: int):
        ctx.save_for_backward(kron, gather)
        ctx.chunks = chunks
        return _chunk_product(kron, gather, chunks)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        kron, gather = ctx.saved_tensors
        chunks, n = ctx.chunks, grad.shape[0]
        out = grad.new_zeros(kron.shape)
        if _compiled(kron):
            kernels.chunk_product_grad(
                kron.detach().numpy(),
                gather.numpy(),
                chunks,
                grad.contiguous().numpy(),
                out.numpy(),
            )
            return out, None, None
        parts = kron.index_select(0, gather).view(chunks, n, -1)
        prefix = [parts[0]]  # prefix[c] = parts[0] * ... * parts[c]
        for ch in range(1, chunks - 1):
            prefix.append(prefix[-1] * parts[ch])
        for ch in range(chunks - 1, 0, -1):  # d(prefix[c-1] * parts[c]) = (grad * prefix, ...)
            out.index_add_(0, gather[ch * n : (ch + 1) * n], grad * prefix[ch - 1])
            grad = grad * parts[ch]
        out.index_add_(0, gather[:n], grad)
        return out, None, None


def _compiled(x: torch.Tensor) -> bool:
    """Whether :mod:`qmarl.quantum.kernels` takes ``x``: a real floating-point CPU tensor."""
    return x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)


def _chunk_product(kron: torch.Tensor, gather: torch.Tensor, chunks: int) -> torch.Tensor:
    """The monomials (N, B) ``prod_c kron[gather_c]``, chunk 0 first."""
    n, b = gather.shape[0] // chunks, kron.shape[1]
    if _compiled(kron):
        out = kron.new_empty(n, b)
        kernels.chunk_product(
            kron.detach().contiguous().numpy(), gather.numpy(), chunks, out.numpy()
        )
        return out
    parts = kron.index_select(0, gather).view(chunks, n, b)
    out = parts[0]
    for ch in range(1, chunks):
        out = out * parts[ch]
    return out


class LightconeEngine(PlanCache):
    """Exact expectations of an encoder + :class:`Ansatz` + diagonal readout, light cone only."""

    plan_class = Plan

    def __init__(self, ansatz: Ansatz, encoder: Encoding, n_inputs: int, readout: Readout):
        self.ansatz, self.encoder, self.n_inputs, self.readout = ansatz, encoder, n_inputs, readout
        self.n = ansatz.n_qubits
        self._structure: Structure | None = None
        self._constants: dict = {}
        self._plan: Plan | None = None
        self.plans_built = 0  # cache misses, for tests and benchmarks

    @property
    def structure(self) -> Structure:
        """The circuit's terms and paths, found on first use."""
        if self._structure is None:
            self._structure = Structure(self.ansatz, self.encoder, self.n_inputs, self.readout)
        return self._structure

    @property
    def available(self) -> bool:
        return self.structure.available

    def cost_per_sample(self) -> int:
        """Multiply-adds per sample of a forward+backward, roughly: each term's chunk products,
        and its column of the two GEMMs over the outputs (zeros included)."""
        st = self.structure
        chunks = math.ceil(self.n / CHUNK)
        return st.n_terms * (chunks + 1 + 2 * st.n_outputs)

    def constants(self, device, dtype: torch.dtype) -> dict:
        """Index and weight tensors on ``device`` for real dtype ``dtype``, made once."""
        key = (device, dtype)
        c = self._constants.get(key)
        if c is None:
            with torch.inference_mode(False):
                c = self._make_constants(torch.device(device), dtype)
            self._constants[key] = c
        return c

    def _make_constants(self, device, dtype) -> dict:
        st, n = self.structure, self.n
        width_table = self.ansatz.n_blocks * n * ENTRIES
        outputs = [o for o, _ in st.terms]
        layers = []
        for i, layer in enumerate(st.layers):
            last = i == len(st.layers) - 1
            rows = []
            for f, src, w in zip(layer.factors, layer.src, layer.weight, strict=True):
                # the sign (the readout's coefficients, 1 for a Z string, times the CZs' signs)
                # first, then the rotation entries, padded with 1
                sign = {1.0: ONE, -1.0: MINUS_ONE}[w]
                rows.append([sign, *f] if i == 0 else [sign, *f, width_table + src])
            k = max(len(r) for r in rows)
            index = torch.tensor([r + [ONE] * (k - len(r)) for r in rows])  # (E, k)
            if last:  # scattered straight into each term's row of its output: ``dense``
                dst = [outputs[t] * st.n_terms + t for t in layer.dst]
            else:
                dst = None if layer.dst == list(range(len(layer.dst))) else layer.dst
            layers.append(
                {
                    "flat_index": index.reshape(-1).to(device),
                    "k": k,
                    "dst": None if dst is None else torch.tensor(dst, device=device),
                    "n_out": st.n_outputs * st.n_terms if last else layer.n_out,
                }
            )
        # the per-sample monomials: chunks of ``width`` qubits, ``d`` letters per qubit
        chunks = math.ceil(n / CHUNK)
        width = math.ceil(n / chunks)
        d = max(len(ls) for ls in st.letters)
        letters = torch.zeros(chunks * width, d, dtype=torch.long)  # unused rows: qubit 0's 1
        position: list[dict[int, int]] = [{0: 0} for _ in range(chunks * width)]
        for q, ls in enumerate(st.letters):
            for j, u in enumerate(ls):
                letters[q, j] = 4 * q + u
                position[q][u] = j
        gather = torch.zeros(chunks, st.n_terms, dtype=torch.long)
        for t, (_, s) in enumerate(st.terms):
            padded = list(s) + [0] * (chunks * width - n)
            for ch in range(chunks):
                idx = 0
                for q in range(ch * width, (ch + 1) * width):
                    idx = d * idx + position[q][padded[q]]
                gather[ch, t] = ch * d**width + idx
        same = all(ls == st.letters[0] for ls in st.letters)
        return {
            "layers": layers,
            "rotation_map": rotation_map(device, dtype),
            "trig_index": trig_index(self.ansatz.n_blocks, n).to(device),
            # theta[i] (block i // 3n, axis (i // n) % 3, qubit i % n) in (block, qubit, axis)
            "angle_order": torch.tensor(
                [
                    (i // (3 * n) * n + i % n) * 3 + (i // n) % 3
                    for i in range(self.ansatz.n_rotations)
                ],
                device=device,
            ),
            "chunks": chunks,
            "width": width,
            "d": d,
            "shared_letters": st.letters[0] if same and chunks * width == n else None,
            "letters": letters.reshape(-1).to(device),
            "term_output": torch.tensor(outputs, device=device),  # (N,) each term's output
            "gather": gather.reshape(-1).to(device),
        }

    def letter_rows(self, x: torch.Tensor) -> torch.Tensor:
        """``(1, <X>, <Y>, <Z>)`` of every encoded qubit restricted to the letters its state can
        have, (n', d, B) with the batch last (n' = the register padded to whole chunks)."""
        c = self.constants(x.device, x.dtype)
        shared = c["shared_letters"]
        if shared is not None:  # every qubit has the same letters: the encoder gives just those
            return self.encoder.pauli_rows(x, shared)
        rows = self.encoder.pauli_rows(x, [0, 1, 2, 3]).view(4 * self.n, -1)
        return rows.index_select(0, c["letters"]).view(-1, c["d"], x.shape[0])

    def monomials(self, x: torch.Tensor) -> torch.Tensor:
        """Every term's ``prod_q r_q[P_t(q)]`` (N, B) of the encoded inputs ``x`` (B, n_inputs)."""
        return self._products(self.chunk_krons(x))

    def _products(self, kron: torch.Tensor) -> torch.Tensor:
        c = self.constants(kron.device, kron.dtype)
        if kron.requires_grad:
            return ChunkProduct.apply(kron, c["gather"], c["chunks"])
        return _chunk_product(kron, c["gather"], c["chunks"])

    def chunk_krons(self, x: torch.Tensor) -> torch.Tensor:
        """The chunks' Kronecker products of the letter rows (C * d^w, B): the monomials are
        products of their rows."""
        c = self.constants(x.device, x.dtype)
        chunks, width, b = c["chunks"], c["width"], x.shape[0]
        rows = self.letter_rows(x)
        picked = rows.view(chunks, width, -1, b)  # (C, w, d, B)
        # Slices are taken with ``unbind``, never by indexing: an indexed slice's backward
        # fills a zero tensor the size of the whole for each slice (most of an input gradient's
        # time, measured), ``unbind``'s is one stack, and the sums are the same bits.
        if width == 4:  # both pairs in one broadcast, then the pair of pairs
            first, second = picked.view(chunks, 2, 2, -1, b).unbind(2)
            pairs = (first[:, :, :, None] * second[:, :, None]).flatten(2, 3)
            left, right = pairs.unbind(1)
            kron = (left[:, :, None] * right[:, None]).reshape(-1, b)
        else:
            kron = _kron(picked.unbind(1), 0, width).reshape(-1, b)  # (C * d^w, B)
        return kron

    def expectations(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """``<O>`` (S, B, n_out) for inputs ``x`` (B, n_inputs) and parameters ``theta`` (S, P)."""
        kron = self.chunk_krons(x)
        plan = self.plan(theta)
        if torch.is_grad_enabled() and (theta.requires_grad or kron.requires_grad):
            if (
                kron.requires_grad
                and _compiled(kron)
                and plan.dense.shape[0] == self.structure.n_outputs
            ):  # the input gradient in one compiled pass (one parameter set)
                return LightconeOfKron.apply(kron, theta, self, plan)
            return LightconeExpectation.apply(self._products(kron), theta, self, plan)
        mono = self._products(kron)
        return (plan.dense @ mono).view(theta.shape[0], -1, x.shape[0]).transpose(1, 2)


def _weighted_others(g: torch.Tensor, total: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``weight_e * prod_{j' != j} g[e, j']`` (S, E, k) for every path ``e`` and factor ``j`` of
    ``g`` (S, E, k), given the paths' products ``total`` (S, E): one division where no path's
    product is 0 (a few ulp of rounding); prefix times suffix products where one is (a factor
    exactly 0: theta at 0 or a multiple of pi/2, say; or an underflow)."""
    if bool(total.all()):
        return (total * weight)[..., None] / g
    one = g.new_ones(*g.shape[:-1], 1)
    before = torch.cat([one, g[..., :-1].cumprod(-1)], -1)
    after = torch.cat([g[..., 1:].flip(-1).cumprod(-1).flip(-1), one], -1)
    return weight[..., None] * before * after


def _kron(picked: tuple[torch.Tensor, ...], lo: int, hi: int) -> torch.Tensor:
    """Kronecker products (C, d^(hi-lo), B) of the letter rows ``picked[lo:hi]`` (each (C, d, B)),
    the first qubit most significant, as a balanced tree of broadcasts."""
    if hi - lo == 1:
        return picked[lo]
    mid = (lo + hi) // 2
    left, right = _kron(picked, lo, mid), _kron(picked, mid, hi)
    return (left[:, :, None] * right[:, None, :]).flatten(1, 2)

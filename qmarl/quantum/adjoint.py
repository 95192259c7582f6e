"""The circuit as one autograd node: layered forward, hand-written adjoint backward, cached plan.

Forward. The register is split into a left half (h = n // 2 qubits, d1 = 2**h) and a right half
(d2 = 2**(n-h)); a batch of B states is one matrix of shape (d1, B * d2) (row: the left basis
index; column: sample b and the right basis index). Block ``l`` of the ansatz is
``psi <- CZ * (K1_l @ psi @ K2_l^T)`` with ``K1_l``/``K2_l`` the Kronecker products of the
block's per-qubit gates ``R = RZ(c) RY(b) RX(a)`` on each half: ``K1`` is one GEMM from the
left on (d1, B * d2), ``K2^T`` one batched GEMM from the right on the view (d1, B, d2), no
transposes; the CZ ring before a block is a +-1 sign per (row, column), folded into one right
factor per row, ``diag(cz[i]) K2^T``, so no pass over the state applies it.
The first block acts on the encoded product state, so it is no GEMM at all: each qubit's
2-vector is rotated and the product state built once. The last block's CZ ring is diagonal, as
is the readout, so it changes no probability and is skipped.

Backward (the adjoint method). For ``L = sum_{b,o} g_{bo} <O_o>_b`` the cotangent of the last
block's output ``phi_L`` is ``lambda = (g O^T) * phi_L`` (``dL = 2 Re <lambda|dphi>``). The
sweep runs the blocks backwards, ``lambda <- CZ K_l^dagger lambda``, and pairs the cotangent of
each block's output with that output ``phi_l`` (stored by the forward). A gate's derivative is
``dR/dtheta = H R`` with ``H = -i/2 (m . sigma)`` a rotated Pauli on the gate's qubit:
``m = (0, 0, 1)`` for RZ, ``RZ(c) Y RZ(c)^dagger -> (-sin c, cos c, 0)`` for RY and
``RZ(c) RY(b) X (RZ(c) RY(b))^dagger -> (cos b cos c, cos b sin c, -sin b)`` for RX. Hence

    dL/dtheta = 2 Re <lambda| H_q |phi> = m . tau_q,

with ``tau_q = (Im(T01 + T10), Re(T10 - T01), Im(T00 - T11))`` the Bloch vector of the 2x2
transition matrix ``T_q[a, b] = sum conj(lambda_(a, rest)) phi_(b, rest)``. The ``T_q`` of one
half of the register are fixed linear functions of that half's Gram matrix
``G = sum conj(lambda) phi^T`` over the other indices (one small GEMM per half and block), so
each block costs two GEMMs forward and at most four backward whatever its gate count, and the
whole backward is a few dozen torch operators. The gradient of the encoded qubit states (only
when the input needs one) continues the sweep to the input and differentiates the product
state by autograd.

Everything that depends on ``theta`` alone is a :class:`Plan`, cached by
:class:`LayeredAdjoint` and reused while ``theta`` is unchanged: the cache compares values
(``torch.equal`` against its own copy), so it is correct whatever changed the parameters (an
optimiser's in-place step, ``load_state_dict``, a write through ``.data``).
"""

from __future__ import annotations

import torch

from qmarl.quantum.ansatz import Ansatz, PlanCache
from qmarl.quantum.gates import complex_dtype_for
from qmarl.quantum.statevector import basis_bits, product_state

__all__ = ["AdjointExpectation", "LayeredAdjoint", "Plan"]


def _kron_index(k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices so that ``R[..., q, e].prod(q)`` is the Kronecker product of k 2x2 gates.

    Entry (i, j) of ``R_0 (x) ... (x) R_{k-1}`` is ``prod_q R_q[bit_q(i), bit_q(j)]``; with
    ``R`` flattened to (..., k, 4) that is element ``2 bit_q(i) + bit_q(j)`` of row ``q``.
    """
    bits = basis_bits(k)  # (d, k)
    e = (2 * bits[:, None, :] + bits[None, :, :]).reshape(-1, k).T.contiguous()  # (k, d*d)
    return torch.arange(k)[:, None].expand_as(e).contiguous(), e


def _tau_map(k: int) -> torch.Tensor:
    """(d, d, k, 3) complex A with ``tau[q, c] = Re(sum_ij G[i, j] A[i, j, q, c])``, d = 2**k."""
    d = 2**k
    a = torch.zeros(d, d, k, 3, dtype=torch.complex128)
    bits = basis_bits(k)
    for q in range(k):
        flip = 1 << (k - 1 - q)
        for i in range(d):
            bit = int(bits[i, q])
            a[i, i, q, 2] = 1j if bit else -1j  # Im(T00 - T11)
            a[i, i ^ flip, q, 0] = -1j  # Im(T01 + T10)
            a[i, i ^ flip, q, 1] = 1.0 if bit else -1.0  # Re(T10 - T01)
    return a


def _tau_map_real(k: int) -> torch.Tensor:
    """The same map on ``M = Re-view(lambda)^T @ Re-view(phi)``, (2d * 2d, 3k) real.

    With re/im interleaved, ``M[(i, u), (j, v)] = sum lambda_u[i] phi_v[j]`` and
    ``G = M_rr + M_ii + i (M_ri - M_ir)``; ``Re(G A) = Re(G) Re(A) - Im(G) Im(A)``.
    """
    a = _tau_map(k)
    d = a.shape[0]
    m = torch.zeros(d, 2, d, 2, k, 3, dtype=torch.float64)
    m[:, 0, :, 0] = a.real
    m[:, 1, :, 1] = a.real
    m[:, 0, :, 1] = -a.imag
    m[:, 1, :, 0] = a.imag
    return m.reshape(4 * d * d, 3 * k)


class Plan:
    """The ``theta``-dependent part of the circuit, for a parameter batch ``theta`` (S, P)."""

    def __init__(self, engine: LayeredAdjoint, theta: torch.Tensor):
        self.theta = theta.detach().clone()
        s, h, d1, d2 = theta.shape[0], engine.h, engine.d1, engine.d2
        c = engine.constants(theta.device, theta.dtype)
        gates = engine.ansatz.gates(self.theta)  # (S, L, n, 2, 2)
        self.first = gates[:, 0, None]  # (S, 1, n, 2, 2): block 1 on the product state
        flat = gates.flatten(-2)
        q2, e2 = c["kron2"]
        k2 = flat[:, :, h:][:, :, q2, e2].prod(2).view(s, -1, 1, d2, d2)
        # The CZ ring before block l (after block l-1) is a +-1 sign per (left i, right j): it
        # is folded into one right factor per left row i, diag(ring[i]) K2^T (forward) and
        # conj(K2) diag(ring[i]) (backward), so no separate pass over the state applies it.
        ring = c["ring"]  # (L, d1, d2): signs on block l's input
        fwd = k2.mT * ring[None, :, :, :, None]  # (S, L, d1, d2, d2)
        bwd = k2.conj() * ring[None, :, :, None, :]
        self.right = [t.reshape(-1, d2, d2) for t in fwd.unbind(1)]  # (S * d1, d2, d2)
        self.right_adj = [t.reshape(-1, d2, d2) for t in bwd.unbind(1)]
        if h:
            q1, e1 = c["kron1"]
            k1 = flat[:, :, :h][:, :, q1, e1].prod(2).view(s, -1, d1, d1)
            self.k1 = k1.unbind(1)  # K1 @ phi
            self.k1h = k1.mH.resolve_conj().contiguous().unbind(1)  # K1^dagger @ lambda
        angles = engine.ansatz.block_angles(self.theta)  # (S, L, 3, n)
        cos, sin = torch.cos(angles), torch.sin(angles)
        cb, cc, sb, sc = cos[:, :, 1], cos[:, :, 2], sin[:, :, 1], sin[:, :, 2]
        zero = torch.zeros_like(cb)
        self.m = torch.stack(  # (S, L, 3 axes, 3 Bloch components, n)
            [
                torch.stack([cb * cc, cb * sc, -sb], 2),
                torch.stack([-sc, cc, zero], 2),
                torch.stack([zero, zero, zero + 1], 2),
            ],
            2,
        )


class LayeredAdjoint(PlanCache):
    """Forward and adjoint backward of an :class:`Ansatz` on a product state, with a plan cache."""

    plan_class = Plan

    def __init__(self, ansatz: Ansatz):
        self.ansatz = ansatz
        self.n = ansatz.n_qubits
        self.h = self.n // 2
        self.d1, self.d2 = 2**self.h, 2 ** (self.n - self.h)
        self.complete = list(ansatz.complete)
        self._constants: dict = {}
        self._plan: Plan | None = None
        self.plans_built = 0  # cache misses, for tests and benchmarks

    def constants(self, device, dtype: torch.dtype) -> dict:
        """Parameter-free tensors on ``device`` for real dtype ``dtype``, made once."""
        key = (str(device), dtype)
        c = self._constants.get(key)
        if c is None:
            with torch.inference_mode(False):  # usable later with autograd
                c = self._make_constants(device, dtype)
            self._constants[key] = c
        return c

    def _make_constants(self, device, dtype: torch.dtype) -> dict:
        cdt = complex_dtype_for(dtype)
        k1, k2 = self.h, self.n - self.h
        tau1 = _tau_map(k1).transpose(0, 1) if k1 else None  # applied to G1^T
        cz = self.ansatz.cz_sign(device, dtype).view(self.d1, self.d2)
        ring = torch.stack(
            [
                cz if layer and self.complete[layer - 1] else torch.ones_like(cz)
                for layer in range(len(self.complete))
            ]
        ).to(cdt)
        return {
            "ring": ring,
            "kron1": tuple(t.to(device) for t in _kron_index(k1)) if k1 else None,
            "kron2": tuple(t.to(device) for t in _kron_index(k2)),
            "tau1": tau1.reshape(-1, 3 * k1).to(device, cdt) if k1 else None,
            "tau2": _tau_map_real(k2).to(device, dtype),
            "bits1": basis_bits(k1, device).T.contiguous() if k1 else None,
            "bits2": basis_bits(k2, device).T.contiguous(),
        }

    def product(self, qubits: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Product state of per-qubit states (..., B, n, 2) in the layout (..., d1, B * d2)."""
        c = self.constants(qubits.device, dtype)
        right = product_state(qubits[..., self.h :, :].flatten(0, -3), c["bits2"])
        right = right.view(*qubits.shape[:-2], self.d2)  # (..., B, d2)
        if not self.h:
            return right.flatten(-2).unsqueeze(-2)
        left = product_state(qubits[..., : self.h, :].flatten(0, -3), c["bits1"])
        left = left.view(*qubits.shape[:-2], self.d1)
        return (left.mT.unsqueeze(-1) * right.unsqueeze(-3)).flatten(-2)

    def outputs(self, qubits: torch.Tensor, plan: Plan) -> list[torch.Tensor]:
        """Every block's output before its CZ ring, each (S, d1, B * d2).

        ``qubits`` (B, n, 2) are the encoded per-qubit states, shared by every parameter set.
        """
        s, d1, d2 = plan.theta.shape[0], self.d1, self.d2
        rotated = plan.first[..., 0] * qubits[..., :1] + plan.first[..., 1] * qubits[..., 1:]
        phi = self.product(rotated, plan.theta.dtype)  # (S, d1, B * d2)
        out = [phi]
        for layer in range(1, len(self.complete)):
            bd = phi.shape[-1]
            phi = torch.bmm(phi.view(s * d1, -1, d2), plan.right[layer]).view(s, d1, bd)
            if self.h:
                phi = torch.bmm(plan.k1[layer], phi)
            out.append(phi)
        return out

    def expectations(self, final: torch.Tensor, observable: torch.Tensor) -> torch.Tensor:
        """``|phi|^2 @ O`` (S, B, n_out) from the last block's output (S, d1, B * d2)."""
        s = final.shape[0]
        probs = (final * final.conj()).real.view(s, self.d1, -1, self.d2)
        return probs.transpose(1, 2).reshape(s, -1, self.d1 * self.d2) @ observable

    def backward(self, outputs, plan: Plan, grad_out, observable, input_adjoint: bool):
        """Gradient (S, P) of theta and, if asked, the adjoint state at the input (S, d1, B d2)."""
        s, b = grad_out.shape[:2]
        d1, d2 = self.d1, self.d2
        c = self.constants(grad_out.device, plan.theta.dtype)
        w = (grad_out @ observable.T).view(s, b, d1, d2).transpose(1, 2)
        final = outputs[-1]
        lam = (final.view(s, d1, b, d2) * w).view(final.shape)
        g1, g2 = [], []
        for layer in reversed(range(len(self.complete))):
            phi = outputs[layer]
            real_lam = torch.view_as_real(lam).view(s, -1, 2 * d2)
            g2.append(torch.bmm(real_lam.mT, torch.view_as_real(phi).view(s, -1, 2 * d2)))
            if self.h:
                g1.append(torch.bmm(phi, lam.mH))  # G1^T
            if layer == 0 and not input_adjoint:
                break
            if self.h:
                lam = torch.bmm(plan.k1h[layer], lam)
            lam = torch.bmm(lam.view(s * d1, -1, d2), plan.right_adj[layer]).view(final.shape)
        n_blocks = len(g2)
        tau = torch.stack(g2[::-1], 1).view(s * n_blocks, 1, -1) @ c["tau2"]
        tau = tau.view(s, n_blocks, self.n - self.h, 3)
        if self.h:
            tau1 = torch.stack(g1[::-1], 1).view(s * n_blocks, 1, -1) @ c["tau1"]
            tau = torch.cat([tau1.real.view(s, n_blocks, self.h, 3), tau], 2)
        grad = (plan.m * tau.transpose(-1, -2)[:, :, None]).sum(-2)  # (S, L, 3, n)
        return grad.reshape(s, -1)[:, : plan.theta.shape[1]], lam


class AdjointExpectation(torch.autograd.Function):
    """``<O>`` (S, B, n_out) of encoded qubit states (B, n, 2) under the plan's ansatz."""

    @staticmethod
    def forward(ctx, qubits, theta, engine: LayeredAdjoint, plan: Plan, observable):
        outputs = engine.outputs(qubits, plan)
        ctx.engine, ctx.plan, ctx.outputs = engine, plan, outputs
        ctx.save_for_backward(qubits, observable)
        return engine.expectations(outputs[-1], observable)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        qubits, observable = ctx.saved_tensors
        engine, plan, need_input = ctx.engine, ctx.plan, ctx.needs_input_grad[0]
        grad_theta, lam = engine.backward(ctx.outputs, plan, grad_out, observable, need_input)
        ctx.outputs = None
        grad_qubits = None
        if need_input:  # d<O>/d(encoded state) = 2 lambda_0; the product state by autograd
            with torch.enable_grad():
                q = qubits.detach().requires_grad_(True)
                psi0 = engine.product(q, plan.theta.dtype)
                (grad_qubits,) = torch.autograd.grad(psi0, q, 2 * lam.sum(0))
        if not ctx.needs_input_grad[1]:
            grad_theta = None
        return grad_qubits, grad_theta, None, None, None

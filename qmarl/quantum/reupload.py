"""Data re-uploading: the angle encoding repeated between the ansatz's trainable blocks.

A circuit that encodes its input once can only express a truncated Fourier series in the
input whose frequencies are set by the encoding (one RY per input: frequencies 0 and 1 per
entry). Encoding the input again before later blocks widens that spectrum with every
repetition (Pérez-Salinas et al. 2020, "Data re-uploading for a universal quantum classifier";
Schuld, Sweke and Meyer 2021, "Effect of data encoding on the expressive power of variational
quantum machine learning models"); with a trainable weight per encoded angle and layer (Jerbi
et al. 2021; Skolik et al. 2022) the frequencies themselves are learned.

The circuit here is the paper's block stack (:class:`~qmarl.quantum.ansatz.Ansatz`: RX, RY, RZ
on every qubit, then a CZ ring, truncated after ``n_rotations`` rotations), unchanged, with the
RY angle encoding placed before ``layers`` of its blocks, spread evenly: before block ``l *
n_blocks // layers`` for ``l = 0 .. layers - 1``. So the trainable rotations are the same in
number and place as without re-uploading (the paper's 54 on 8 qubits: encoding, block 1,
encoding, block 2 and the six RX of block 3 for ``layers = 2``), and ``layers = 1`` is the
paper's circuit itself. Layer ``l`` encodes its own input row ``x[:, l]`` (the caller scales
it: :class:`qmarl.models.nets.QuantumActor`'s ``input_weights``), angle ``scale * x``.

After the first block the state is no longer a product state, so neither the light-cone path
nor the adjoint sweep of :class:`~qmarl.quantum.vqc.VQC` applies: this is the general batched
state vector: the first block meets |0>, so the state after its rotations is a product state
built without gate simulation; a later encoding is a per-sample RY on each qubit (element-wise
on the amplitude pairs), and a later block's rotations, the same for every sample, are ``S ->
K1 S K2^T`` on the state as a (B 2^h, 2^(n-h)) matrix (two GEMMs over the whole batch, ``K1``,
``K2`` the Kronecker products of each half's 2x2 gates), then the CZ ring as a +-1 mask.
Autograd differentiates it; ``method = "reference"`` simulates gate by gate
(:class:`~qmarl.quantum.circuit.Circuit`) for the tests.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from qmarl.quantum.ansatz import Ansatz
from qmarl.quantum.circuit import Circuit, Op
from qmarl.quantum.measure import Readout, expectations
from qmarl.quantum.statevector import basis_bits, product_state
from qmarl.quantum.vqc import _kron_rows

__all__ = ["ReuploadingVQC", "upload_blocks"]

METHODS = ("statevector", "reference")


def upload_blocks(n_blocks: int, layers: int) -> list[int]:
    """The blocks the encoding is placed before: ``l * n_blocks // layers``, evenly spread."""
    if not 1 <= layers <= n_blocks:
        raise ValueError(f"reupload must be 1 to {n_blocks} (the ansatz's blocks), got {layers}")
    return [layer * n_blocks // layers for layer in range(layers)]


class ReuploadingVQC(nn.Module):
    """RY angle encoding before ``layers`` of the ansatz's blocks, a diagonal readout.

    Maps inputs (B, layers, n_inputs) (or (B, n_inputs), the same row for every layer) to
    outputs (B, n_outputs). The parameters are drawn as :class:`~qmarl.quantum.vqc.VQC`'s from
    ``seed``, so ``layers = 1`` gives the same circuit and outputs.
    """

    def __init__(
        self,
        n_qubits: int,
        n_inputs: int,
        layers: int,
        n_rotations: int | None = None,
        depth: int | None = None,
        readout: Readout | None = None,
        input_scale: float = math.pi,
        seed: int = 0,
        method: str = "statevector",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        if n_inputs > n_qubits:
            raise ValueError(f"{n_inputs} inputs do not fit an angle encoding of {n_qubits} qubits")
        if n_rotations is None and depth is None:
            depth = 2
        self.n_qubits, self.n_inputs, self.layers = n_qubits, n_inputs, layers
        self.ansatz = Ansatz(n_qubits, n_rotations=n_rotations, depth=depth)
        self.starts = upload_blocks(self.ansatz.n_blocks, layers)
        self.readout = readout or Readout("z", qubits=list(range(n_qubits)))
        self.scale, self.method = float(input_scale), method
        g = torch.Generator().manual_seed(seed)
        init = (
            torch.rand(self.ansatz.n_rotations, generator=g, dtype=torch.float64) * 2 - 1
        ) * math.pi
        self.theta = nn.Parameter(init.to(dtype))
        self.register_buffer("observable", self.readout.matrix(n_qubits, dtype), persistent=False)
        self.register_buffer("cz", self.ansatz.cz_sign(dtype=dtype), persistent=False)
        h = n_qubits // 2
        for name, k in (("_bits_left", h), ("_bits_right", n_qubits - h)):
            self.register_buffer(
                name, basis_bits(k).T.contiguous() if k else None, persistent=False
            )

    @property
    def n_outputs(self) -> int:
        return self.readout.n_outputs

    @property
    def measured_qubits(self) -> list:
        return self.readout.measured_qubits

    @property
    def n_params(self) -> int:
        return self.theta.numel()

    def circuit(self) -> Circuit:
        """The whole circuit gate by gate; layer ``l``'s encoding reads input ``l * n_inputs + j``
        of the flattened (B, layers * n_inputs) input."""
        per_block = 3 * self.n_qubits
        ops: list[Op] = []
        for op in self.ansatz.ops():
            i = op.param[1] if op.param else -1
            if i >= 0 and i % per_block == 0 and i // per_block in self.starts:
                layer = self.starts.index(i // per_block)
                ops += [
                    Op("ry", (j,), ("x", layer * self.n_inputs + j, self.scale))
                    for j in range(self.n_inputs)
                ]
            ops.append(op)
        c = Circuit(self.n_qubits)
        c.ops = ops
        return c

    def summary(self) -> dict:
        c = self.circuit()
        return {
            "qubits": self.n_qubits,
            "inputs": self.n_inputs,
            "encoding": "angle",
            "reupload": self.layers,
            "upload_blocks": list(self.starts),
            "gates": len(c.ops),
            "gate_counts": c.gate_counts(),
            "depth": c.depth(),
            "trainable_parameters": self.n_params,
            "blocks": self.ansatz.n_blocks,
            "readout": self.readout.kind,
            "outputs": self.n_outputs,
            "measured_qubits": [
                list(m) if isinstance(m, tuple) else m for m in self.measured_qubits
            ],
        }

    def _layer_inputs(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x[:, None, :].expand(-1, self.layers, -1)
        if x.dim() != 3 or x.shape[1:] != (self.layers, self.n_inputs):
            raise ValueError(
                f"expected inputs of shape (B, {self.n_inputs}) or (B, {self.layers}, "
                f"{self.n_inputs}), got {tuple(x.shape)}"
            )
        return x.to(self.theta.dtype)

    def probs(self, x: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """Basis-state probabilities (B, 2**n) for inputs (B, layers, n_inputs)."""
        x = self._layer_inputs(x)
        theta = self.theta if theta is None else theta
        if self.method == "reference":
            psi = self.circuit().state(x.reshape(x.shape[0], -1), theta)
            return psi.real**2 + psi.imag**2
        b, n, h = x.shape[0], self.n_qubits, self.n_qubits // 2
        half = (self.scale / 2) * x
        if self.n_inputs < n:  # qubits without input stay unrotated by the encoding
            half = torch.cat([half, half.new_zeros(b, self.layers, n - self.n_inputs)], -1)
        cos, sin = torch.cos(half), torch.sin(half)  # RY(a) = [[c, -s], [s, c]], a/2 here
        gates = self.ansatz.gates(theta)  # (n_blocks, n, 2, 2)
        d1, d2 = 2**h, 2 ** (n - h)
        cz = self.cz.to(x.dtype).reshape(d1, d2)
        # block 0 meets |0>: its qubits' states R_q RY(a_q)|0> = R_q (c, s) form a product state,
        # built as the outer product of its two halves (B, 2^h, 2^(n-h))
        first = torch.stack([cos[:, 0], sin[:, 0]], -1).to(gates.dtype)  # (B, n, 2)
        qubits = (gates[0] @ first[..., None])[..., 0]
        right = product_state(qubits[:, h:], self._bits_right)
        state = (
            right[:, None, :]
            if not h
            else (product_state(qubits[:, :h], self._bits_left)[:, :, None] * right[:, None, :])
        )
        if self.ansatz.complete[0]:
            state = state * cz
        for block in range(1, self.ansatz.n_blocks):
            if block in self.starts:  # the layer's RY on every qubit, per sample: E1 S E2^T
                layer = self.starts.index(block)
                c, s = cos[:, layer], sin[:, layer]
                ry = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
                state = _real_right(state, _kron_rows(ry[:, h:]))
                if h:
                    state = _real_right(state.transpose(1, 2), _kron_rows(ry[:, :h]))
                    state = state.transpose(1, 2)
            # the block's rotations, the same for every sample: K1 S K2^T as two GEMMs
            k2t = _kron_rows(gates[block, h:]).T
            state = (state.reshape(b * d1, d2) @ k2t).reshape(b, d1, d2)
            if h:
                k1t = _kron_rows(gates[block, :h]).T
                state = state.transpose(1, 2).reshape(b * d2, d1) @ k1t
                state = state.reshape(b, d2, d1).transpose(1, 2)
            if self.ansatz.complete[block]:
                state = state * cz
        return (state.real**2 + state.imag**2).reshape(b, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return expectations(self.probs(x), self.observable)


def _real_right(state: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``state @ m^T`` for a complex state (B, r, c) and real per-sample matrices (B, c, c):
    one real batched GEMM on the real and imaginary parts side by side."""
    b, r, c = state.shape
    parts = torch.view_as_real(state.transpose(1, 2).contiguous()).reshape(b, c, 2 * r)
    out = (m @ parts).reshape(b, c, r, 2)  # (M S^T) = (S M^T)^T, real and imaginary
    return torch.view_as_complex(out.contiguous()).transpose(1, 2)

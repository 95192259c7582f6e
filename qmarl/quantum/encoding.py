"""State encoders (paper §IV-C, eqs. for U^a_enc and U^c_enc, and §V "Impact on State Encoding").

Input scaling is explicit: an input ``x`` becomes the rotation angle ``scale * x``. The default
``scale = pi`` maps an input normalised to [0, 1] onto [0, pi], so that with RY encoding
0 -> |0>, 1 -> |1> and <Z> = cos(pi x) is monotone over the whole input range.

* ``angle`` (1 variable per qubit): ``R_axis(scale x_k)|0>`` on qubit k (RY by default).
* ``dense2`` (2 per qubit, the critic's): ``R_Y(scale x_{2k+1}) R_X(scale x_{2k})|0>``.
* ``dense4`` (4 per qubit): ``R_Y(x_{4k+3}) R_Y(x_{4k+2}) R_Z(x_{4k+1}) R_Z(x_{4k})|0>``
  (RZ, RZ, RY, RY applied in that order, as the paper describes; the RZ pair acts on |0>
  only as a global phase, which is the information loss the paper's Fig. 6 shows).

Inputs fill the slots qubit by qubit; fewer inputs than slots leave the rest at angle 0 (those
qubits stay |0> in ``angle`` encoding); more inputs than slots is an error naming both numbers.
"""

from __future__ import annotations

import math

import torch

from qmarl.quantum.circuit import Op
from qmarl.quantum.gates import complex_dtype_for

__all__ = ["ENCODINGS", "Encoding"]

ENCODINGS = {"angle": 1, "dense2": 2, "dense4": 4}


class Encoding:
    """A product-state encoder of up to ``n_qubits * slots`` inputs."""

    def __init__(self, kind: str, n_qubits: int, axis: str = "ry", scale: float = math.pi):
        if kind not in ENCODINGS:
            raise ValueError(f"unknown encoding {kind!r}; choose one of {sorted(ENCODINGS)}")
        if axis not in ("rx", "ry", "rz"):
            raise ValueError(f"unknown encoding axis {axis!r}; choose rx, ry or rz")
        self.kind, self.n_qubits, self.axis, self.scale = kind, n_qubits, axis, float(scale)
        self.slots = ENCODINGS[kind]
        self.gates = {"angle": [axis], "dense2": ["rx", "ry"], "dense4": ["rz", "rz", "ry", "ry"]}[
            kind
        ]

    @property
    def capacity(self) -> int:
        """The largest number of inputs this encoder takes."""
        return self.n_qubits * self.slots

    def check(self, n_inputs: int) -> None:
        """Raise ``ValueError`` when ``n_inputs`` exceeds the encoder's slots."""
        if n_inputs > self.capacity:
            raise ValueError(
                f"{n_inputs} inputs do not fit a {self.kind} encoding of {self.n_qubits} qubits "
                f"({self.capacity} slots)"
            )

    def ops(self, n_inputs: int) -> list[Op]:
        """The encoder as gates, for the gate-by-gate reference and QASM export."""
        self.check(n_inputs)
        return [
            Op(self.gates[j % self.slots], (j // self.slots,), ("x", j, self.scale))
            for j in range(n_inputs)
        ]

    def bloch(self, x: torch.Tensor) -> torch.Tensor:
        """Bloch vectors ``(<X>, <Y>, <Z>)`` (B, n_qubits, 3) of the encoded qubits, real and in
        closed form: ``RY(a)|0> -> (sin a, 0, cos a)``, ``RX(a)|0> -> (0, -sin a, cos a)``,
        ``RZ(a)|0> -> (0, 0, 1)``; dense2 ``RY(b) RX(a)|0> -> (cos a sin b, -sin a, cos a cos b)``;
        other encoders from their qubit states."""
        b, k = x.shape
        self.check(k)
        if self.kind == "dense4":
            qs = self.qubit_states(x)
            a0, a1 = qs[..., 0], qs[..., 1]
            cross = a0.conj() * a1
            z = a0.real**2 + a0.imag**2 - a1.real**2 - a1.imag**2
            return torch.stack([2 * cross.real, 2 * cross.imag, z], -1)
        pad = self.capacity - k
        if pad:
            x = torch.cat([x, x.new_zeros(b, pad)], dim=1)
        angles = self.scale * x.reshape(b, self.n_qubits, self.slots)
        if self.kind == "dense2":
            c, s = torch.cos(angles), torch.sin(angles)
            ca, cb, sa, sb = c[..., 0], c[..., 1], s[..., 0], s[..., 1]
            return torch.stack([ca * sb, -sa, ca * cb], -1)
        a = angles[..., 0]
        zero = torch.zeros_like(a)
        if self.axis == "ry":
            return torch.stack([torch.sin(a), zero, torch.cos(a)], -1)
        if self.axis == "rx":
            return torch.stack([zero, -torch.sin(a), torch.cos(a)], -1)
        still = 0 * a  # RZ on |0> is a phase: no dependence, but the input stays in the graph
        return torch.stack([still, still, still + 1], -1)

    def pauli_rows(self, x: torch.Tensor, letters: list[int]) -> torch.Tensor:
        """``Tr(rho_q P)`` for the Pauli letters ``letters`` (0 I, 1 X, 2 Y, 3 Z) of every encoded
        qubit, (n_qubits, len(letters), B) with the batch last (:meth:`bloch`'s closed forms)."""
        b, k = x.shape
        n = self.n_qubits
        if (
            self.kind == "dense4"
            or k < self.capacity
            or (self.kind == "angle" and self.axis == "rz")
        ):
            bloch = self.bloch(x).permute(1, 2, 0)  # (n, 3, B)
            return torch.stack(
                [bloch.new_ones(n, b) if u == 0 else bloch[:, u - 1] for u in letters], 1
            )
        one = x.new_ones(n, b)
        if self.kind == "dense2":  # RY(b) RX(a)|0>: (cos a sin b, -sin a, cos a cos b)
            a = self.scale * x.T.reshape(n, 2, b)
            c, s = torch.cos(a), torch.sin(a)
            rows = {0: one, 1: c[:, 0] * s[:, 1], 2: -s[:, 0], 3: c[:, 0] * c[:, 1]}
            return torch.stack([rows[u] for u in letters], 1)
        a = self.scale * x.T  # (n, B); RY(a)|0> = (sin a, 0, cos a), RX(a)|0> = (0, -sin a, cos a)
        moved = 1 if self.axis == "ry" else 2  # the letter the rotation turns Z into
        rows = []
        for u in letters:
            if u == 0:
                rows.append(one)
            elif u == 3:
                rows.append(torch.cos(a))
            elif u == moved:
                rows.append(torch.sin(a) if u == 1 else -torch.sin(a))
            else:
                rows.append(0 * a)
        return torch.stack(rows, 1)

    def qubit_states(self, x: torch.Tensor) -> torch.Tensor:
        """Per-qubit states (B, n_qubits, 2) of the encoded product state, no gate simulation."""
        b, k = x.shape
        self.check(k)
        pad = self.capacity - k
        if pad:
            x = torch.cat([x, x.new_zeros(b, pad)], dim=1)
        angles = (self.scale / 2) * x.reshape(b, self.n_qubits, self.slots)
        cdt = complex_dtype_for(x.dtype)
        if self.kind == "angle" and self.axis == "ry":  # RY(a)|0> = (cos a/2, sin a/2)
            return torch.stack([torch.cos(angles[..., 0]), torch.sin(angles[..., 0])], -1).to(cdt)
        if self.kind == "dense2":  # RY(b) RX(a)|0> = (cb ca + i sb sa, sb ca - i cb sa)
            c, s = torch.cos(angles), torch.sin(angles)
            re = torch.stack([c[..., 1] * c[..., 0], s[..., 1] * c[..., 0]], -1)
            im = torch.stack([s[..., 1] * s[..., 0], -c[..., 1] * s[..., 0]], -1)
            return torch.complex(re, im)
        v0 = torch.ones(b, self.n_qubits, dtype=cdt, device=x.device)
        v1 = torch.zeros_like(v0)
        for s, gate in enumerate(self.gates):
            c = torch.cos(angles[:, :, s]).to(cdt)
            si = torch.sin(angles[:, :, s]).to(cdt)
            if gate == "ry":
                v0, v1 = c * v0 - si * v1, si * v0 + c * v1
            elif gate == "rx":
                v0, v1 = c * v0 - 1j * si * v1, -1j * si * v0 + c * v1
            else:  # rz
                e = c - 1j * si
                v0, v1 = e * v0, torch.conj(e) * v1
        return torch.stack([v0, v1], dim=-1)

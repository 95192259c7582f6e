"""A circuit as a list of operations, simulated gate by gate (the reference path).

Angles come from one of three sources: a trainable parameter ``theta[i]``, an input
``scale * x[:, j]`` (batched), or a constant. This is the slow, obviously-correct way that
every fast path in :mod:`qmarl.quantum.vqc` is tested against, and the source of QASM export,
the summary and the ASCII drawing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from qmarl.quantum import gates as G
from qmarl.quantum.statevector import (
    apply_controlled,
    apply_diagonal,
    apply_single,
    basis_bits,
    zero_state,
)

__all__ = ["Circuit", "Op"]

ROTATION_NAMES = ("rx", "ry", "rz")
CONTROLLED_ROTATIONS = ("crx", "cry", "crz")
FIXED_1Q = tuple(G.FIXED_GATES)


@dataclass(frozen=True)
class Op:
    """One gate. ``param`` is ('theta', i), ('x', j, scale), ('const', value) or None."""

    name: str
    wires: tuple[int, ...]
    param: tuple | None = None
    matrix: torch.Tensor | None = field(default=None, compare=False)


class Circuit:
    """An ordered list of gates on ``n_qubits`` qubits, with builder methods."""

    def __init__(self, n_qubits: int):
        if n_qubits < 1:
            raise ValueError(f"a circuit needs at least 1 qubit, got {n_qubits}")
        self.n_qubits = n_qubits
        self.ops: list[Op] = []

    # -- building ---------------------------------------------------------------------------
    def add(self, name: str, *wires: int, param: tuple | float | None = None, matrix=None):
        """Append a gate; a float ``param`` is a constant angle."""
        for w in wires:
            if not 0 <= w < self.n_qubits:
                raise ValueError(f"gate {name} on qubit {w}, circuit has {self.n_qubits} qubits")
        if isinstance(param, int | float):
            param = ("const", float(param))
        self.ops.append(Op(name, tuple(wires), param, matrix))
        return self

    def unitary(self, matrix: torch.Tensor, wire: int):
        """Append a general single-qubit unitary (2, 2)."""
        return self.add("unitary", wire, matrix=matrix)

    @property
    def n_params(self) -> int:
        """Number of distinct trainable angles referenced."""
        idx = {op.param[1] for op in self.ops if op.param and op.param[0] == "theta"}
        return len(idx)

    # -- simulation --------------------------------------------------------------------------
    def _angle(self, op: Op, x: torch.Tensor | None, theta: torch.Tensor | None) -> torch.Tensor:
        kind = op.param[0]
        if kind == "theta":
            return theta[op.param[1]]
        if kind == "x":
            return op.param[2] * x[:, op.param[1]]
        return torch.tensor(op.param[1], dtype=self._real)

    def state(
        self,
        x: torch.Tensor | None = None,
        theta: torch.Tensor | None = None,
        batch: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Simulate gate by gate from |0...0>; returns (B, 2**n)."""
        ref = x if x is not None else theta
        self._real = ref.dtype if ref is not None else dtype
        device = ref.device if ref is not None else None
        b = x.shape[0] if x is not None else (batch or 1)
        n = self.n_qubits
        psi = zero_state(n, b, self._real, device)
        for op in self.ops:
            if op.name in ROTATION_NAMES:
                psi = apply_single(
                    psi, G.rotation(op.name, self._angle(op, x, theta)), op.wires[0], n
                )
            elif op.name in CONTROLLED_ROTATIONS:
                u = G.rotation(op.name[1:], self._angle(op, x, theta))
                psi = apply_controlled(psi, u, op.wires[0], op.wires[1], n)
            elif op.name in FIXED_1Q:
                psi = apply_single(psi, G.fixed(op.name, self._real, device), op.wires[0], n)
            elif op.name == "unitary":
                u = op.matrix.to(dtype=psi.dtype, device=device)
                psi = apply_single(psi, u, op.wires[0], n)
            elif op.name == "cnot":
                x_gate = G.fixed("x", self._real, device)
                psi = apply_controlled(psi, x_gate, op.wires[0], op.wires[1], n)
            elif op.name == "cz":
                bits = basis_bits(n, device)
                sign = 1 - 2 * (bits[:, op.wires[0]] & bits[:, op.wires[1]])
                psi = apply_diagonal(psi, sign.to(psi.dtype))
            else:
                raise ValueError(f"unknown gate {op.name!r}")
        return psi

    # -- description -------------------------------------------------------------------------
    def depth(self) -> int:
        """Circuit depth: the longest chain of gates sharing a qubit."""
        level = [0] * self.n_qubits
        for op in self.ops:
            d = max(level[w] for w in op.wires) + 1
            for w in op.wires:
                level[w] = d
        return max(level, default=0)

    def gate_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for op in self.ops:
            counts[op.name] = counts.get(op.name, 0) + 1
        return counts

    def _label(self, op: Op) -> str:
        if op.param is None:
            return op.name.upper()
        if op.param[0] == "theta":
            return f"{op.name.upper()}(t{op.param[1]})"
        if op.param[0] == "x":
            return f"{op.name.upper()}(x{op.param[1]})"
        return f"{op.name.upper()}({op.param[1]:.2f})"

    def draw(self, max_columns: int = 12) -> str:
        """ASCII drawing, one row per qubit, one column per depth level (truncated)."""
        level = [0] * self.n_qubits
        cols: dict[int, dict[int, str]] = {}
        for op in self.ops:
            d = max(level[w] for w in op.wires)
            for w in op.wires:
                level[w] = d + 1
            cell = cols.setdefault(d, {})
            if op.name in ("cz", "cnot") or op.name in CONTROLLED_ROTATIONS:
                cell[op.wires[0]] = "*"
                cell[op.wires[1]] = "Z" if op.name == "cz" else self._label(op).lstrip("C")
            else:
                cell[op.wires[0]] = self._label(op)
        shown = sorted(cols)[:max_columns]
        widths = {c: max(len(v) for v in cols[c].values()) for c in shown}
        rows = []
        for q in range(self.n_qubits):
            parts = [cols[c].get(q, "").center(widths[c], "-") for c in shown]
            more = " ..." if len(cols) > max_columns else ""
            rows.append(f"q{q}: -" + "-".join(parts) + "-" + more)
        return "\n".join(rows)

    def to_qasm(self, x: torch.Tensor | None = None, theta: torch.Tensor | None = None) -> str:
        """OpenQASM 2.0 for one input row ``x`` (shape (n_inputs,)) with ``theta`` bound."""
        xb = None if x is None else x.reshape(1, -1).double()
        th = None if theta is None else theta.double()
        self._real = torch.float64
        lines = ["OPENQASM 2.0;", 'include "qelib1.inc";', f"qreg q[{self.n_qubits}];"]
        lines.append(f"creg c[{self.n_qubits}];")
        for op in self.ops:
            w = op.wires
            if op.name in ROTATION_NAMES:
                lines.append(
                    f"{op.name}({float(self._angle(op, xb, th).reshape(-1)[0])!r}) q[{w[0]}];"
                )
            elif op.name in CONTROLLED_ROTATIONS:
                a = float(self._angle(op, xb, th).reshape(-1)[0])
                if op.name == "crz":
                    lines.append(f"crz({a!r}) q[{w[0]}],q[{w[1]}];")
                else:
                    phi, lam = (-math.pi / 2, math.pi / 2) if op.name == "crx" else (0.0, 0.0)
                    lines.append(f"cu3({a!r},{phi!r},{lam!r}) q[{w[0]}],q[{w[1]}];")
            elif op.name in FIXED_1Q:
                lines.append(f"{op.name} q[{w[0]}];")
            elif op.name == "cnot":
                lines.append(f"cx q[{w[0]}],q[{w[1]}];")
            elif op.name == "cz":
                lines.append(f"cz q[{w[0]}],q[{w[1]}];")
            elif op.name == "unitary":
                t, p, lam = _zyz(op.matrix)
                lines.append(f"u3({t!r},{p!r},{lam!r}) q[{w[0]}];")
        lines.append("measure q -> c;")
        return "\n".join(lines) + "\n"


def _zyz(u: torch.Tensor) -> tuple[float, float, float]:
    """Angles (theta, phi, lambda) of U3 equal to ``u`` up to a global phase."""
    u = u.to(torch.complex128)
    det = torch.linalg.det(u)
    su = u / torch.sqrt(det)
    theta = 2 * math.atan2(abs(complex(su[1, 0])), abs(complex(su[0, 0])))
    a = math.atan2(complex(su[1, 1]).imag, complex(su[1, 1]).real)
    b = math.atan2(complex(su[1, 0]).imag, complex(su[1, 0]).real)
    return theta, a + b, a - b

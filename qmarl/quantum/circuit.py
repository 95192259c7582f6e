"""A circuit as a list of operations, simulated gate by gate (the reference path).

Angles come from one of three sources: a trainable parameter ``theta[i]``, an input
``scale * x[:, j]`` (batched), or a constant. This is the slow, obviously-correct way that
every fast path in :mod:`qmarl.quantum.vqc` is tested against, and the source of QASM export,
the summary and the ASCII drawing. One table, :data:`GATE_TABLE` (name, arity, matrix, QASM
name), drives the simulation, the drawing and the export: a new gate is one row.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from qmarl.quantum import gates as G
from qmarl.quantum.statevector import apply_single, apply_two, zero_state

__all__ = ["GATES", "Circuit", "Gate", "Op"]


@dataclass(frozen=True)
class Gate:
    """One row of the gate table: what the simulator, the drawing and the QASM export know."""

    name: str
    """the name ``Circuit.add`` takes"""
    arity: int
    """qubits it acts on; a two-qubit gate's first wire is the matrix's high bit (the control)"""
    matrix: Callable[[torch.Tensor], torch.Tensor] | list | None
    """its (2^arity, 2^arity) matrix: a function of the angle (batched over its leading
    dimensions), constant entries, or None for the op's own matrix (``Circuit.unitary``)"""
    qasm: str
    """its OpenQASM 2.0 name (``qelib1.inc``)"""
    qasm_params: tuple[float, ...] = ()
    """constant QASM parameters after the angle (``cu3``'s phi and lambda)"""

    @property
    def takes_angle(self) -> bool:
        return callable(self.matrix)

    def unitary(self, op: Op, angle, real: torch.dtype, device) -> torch.Tensor:
        """The matrix of ``op`` (this gate) at ``angle`` (None for a gate without one)."""
        if self.matrix is None:
            return op.matrix.to(dtype=G.complex_dtype_for(real), device=device)
        if callable(self.matrix):
            return self.matrix(angle)
        return torch.tensor(self.matrix, dtype=G.complex_dtype_for(real), device=device)

    def qasm_line(self, op: Op, angle: float | None) -> str:
        """``name(params) q[a],q[b];`` for ``op`` at ``angle``."""
        if self.matrix is None:
            params = _zyz(op.matrix)
        else:
            params = () if angle is None else (angle, *self.qasm_params)
        args = f"({','.join(repr(float(v)) for v in params)})" if params else ""
        return f"{self.qasm}{args} {','.join(f'q[{w}]' for w in op.wires)};"


_S2 = 1 / math.sqrt(2)
_HALF_PI = math.pi / 2
GATE_TABLE = (
    # name, arity, matrix, QASM name[, QASM parameters after the angle]
    Gate("rx", 1, G.rx, "rx"),
    Gate("ry", 1, G.ry, "ry"),
    Gate("rz", 1, G.rz, "rz"),
    Gate("crx", 2, lambda a: G.controlled(G.rx(a)), "cu3", (-_HALF_PI, _HALF_PI)),
    Gate("cry", 2, lambda a: G.controlled(G.ry(a)), "cu3", (0.0, 0.0)),
    Gate("crz", 2, lambda a: G.controlled(G.rz(a)), "crz"),
    Gate("h", 1, [[_S2, _S2], [_S2, -_S2]], "h"),
    Gate("x", 1, [[0, 1], [1, 0]], "x"),
    Gate("y", 1, [[0, -1j], [1j, 0]], "y"),
    Gate("z", 1, [[1, 0], [0, -1]], "z"),
    Gate("s", 1, [[1, 0], [0, 1j]], "s"),
    Gate("t", 1, [[1, 0], [0, complex(_S2, _S2)]], "t"),
    Gate("cnot", 2, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], "cx"),
    Gate("cz", 2, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, -1]], "cz"),
    Gate("unitary", 1, None, "u3"),  # a general one-qubit unitary, exported as U3 (ZYZ angles)
)
GATES: dict[str, Gate] = {g.name: g for g in GATE_TABLE}


def gate(name: str) -> Gate:
    """The table's row for ``name``; an unknown name is a ValueError naming the known ones."""
    try:
        return GATES[name]
    except KeyError:
        raise ValueError(f"unknown gate {name!r}; known: {', '.join(GATES)}") from None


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
        """Append a gate of the table (:data:`GATES`); a float ``param`` is a constant angle."""
        arity = gate(name).arity
        if len(wires) != arity:
            raise ValueError(f"gate {name} acts on {arity} qubit(s), got wires {wires}")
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
            g = gate(op.name)
            angle = self._angle(op, x, theta) if g.takes_angle else None
            u = g.unitary(op, angle, self._real, device)
            if g.arity == 1:
                psi = apply_single(psi, u, op.wires[0], n)
            else:
                psi = apply_two(psi, u, op.wires[0], op.wires[1], n)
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
            if gate(op.name).arity == 2:  # control * and the target's gate (CZ: Z)
                cell[op.wires[0]] = "*"
                cell[op.wires[1]] = self._label(op).lstrip("C")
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
            g = gate(op.name)
            angle = float(self._angle(op, xb, th).reshape(-1)[0]) if g.takes_angle else None
            lines.append(g.qasm_line(op, angle))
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

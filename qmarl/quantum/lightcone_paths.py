"""The light cone's structure: which Pauli terms a circuit's outputs reach, along which paths.

This is the parameter-free half of :mod:`qmarl.quantum.lightcone` (read its docstring first).
Measured ``Z`` strings are propagated symbolically back through the ansatz, block by block: a
block's rotations map each letter to the letters its rotation axes mix (one path per choice),
the CZ ring renames strings with a sign, and letters the encoded state cannot have are dropped
at block 0 (:class:`Structure`). A path's factors are positions in the rotation table (per block
and qubit the 9 entries of its Bloch rotation, their 27 derivatives, the constants 1 and -1),
whose layout and trig-product maps (:func:`rotation_map`, :func:`trig_index`) are here too, so
that the paths and the table they index are defined in one place.
"""

from __future__ import annotations

import itertools

import torch

from qmarl.quantum.ansatz import Ansatz
from qmarl.quantum.encoding import Encoding
from qmarl.quantum.measure import Readout
from qmarl.quantum.pauli import ptm_of_unitary

__all__ = [
    "ENTRIES",
    "MAX_ENTRIES",
    "MAX_TERMS",
    "MINUS_ONE",
    "ONE",
    "Structure",
    "rotation_map",
    "trig_index",
]

MAX_TERMS = 4096
"""the most Pauli terms (output, string) of a circuit the light-cone path takes"""
MAX_ENTRIES = 16384
"""the most path entries (products of rotation entries) of one block layer"""

_AXIS_LETTER = {"rx": 1, "ry": 2, "rz": 3}  # the Pauli letter (1 X, 2 Y, 3 Z) a rotation keeps


def _spread(letters: set[int], axes: list[str]) -> set[int]:
    """The letters reached from ``letters`` by rotations about ``axes`` (either picture: a
    rotation about P keeps I and P and mixes the two other letters)."""
    for axis in axes:
        keep = _AXIS_LETTER[axis]
        letters = {w for v in letters for w in ((v,) if v in (0, keep) else (v, 6 - keep - v))}
    return letters


def _cz_table() -> dict[tuple[int, int], tuple[int, int, int]]:
    """``(P_a, P_b) -> (P'_a, P'_b, sign)`` with ``CZ (P_a P_b) CZ = sign P'_a P'_b``."""
    cz = ptm_of_unitary(torch.diag(torch.tensor([1, 1, 1, -1], dtype=torch.complex128)))
    table = {}
    for j in range(16):
        i = int(cz[:, j].abs().argmax())
        table[(j // 4, j % 4)] = (i // 4, i % 4, int(round(float(cz[i, j]))))
    return table


_CZ = _cz_table()


class _TooLarge(Exception):
    pass


class _Layer:
    """One sparse step ``T_new[dst_e] += w_e prod_j table[factors_e, j] T_old[src_e]``."""

    def __init__(self, dst, src, weight, factors, n_out):
        self.dst, self.src, self.weight, self.factors = dst, src, weight, factors
        self.n_out = n_out

    def __len__(self) -> int:
        return len(self.dst)

    def _by_dst(self) -> list[list[int]]:
        out: list[list[int]] = [[] for _ in range(self.n_out)]
        for e, d in enumerate(self.dst):
            out[d].append(e)
        return out

    def composed_size(self, other: _Layer) -> int:
        fan = [len(es) for es in self._by_dst()]
        return sum(fan[s] for s in other.src)

    def then(self, other: _Layer) -> _Layer:
        """This layer followed by ``other`` (whose ``src`` indexes this one's outputs) as one."""
        by_dst = self._by_dst()
        dst, src, weight, factors = [], [], [], []
        for e, s in enumerate(other.src):
            for a in by_dst[s]:
                dst.append(other.dst[e])
                src.append(self.src[a])
                weight.append(self.weight[a] * other.weight[e])
                factors.append(self.factors[a] + other.factors[e])
        return _Layer(dst, src, weight, factors, other.n_out)


class Structure:
    """Which Pauli terms the circuit's outputs reach, and along which paths (parameter-free).

    ``terms[t] = (output, string)`` with ``string[q]`` the letter (0 I, 1 X, 2 Y, 3 Z) on qubit
    ``q``; ``letters[q]`` the letters qubit ``q``'s encoded state can have. ``available`` is
    False (with ``reason``) when the light cone is too large for this path."""

    def __init__(self, ansatz: Ansatz, encoder: Encoding, n_inputs: int, readout: Readout):
        self.n = ansatz.n_qubits
        self.n_outputs = readout.n_outputs
        self.letters = [sorted(self._reach(encoder, n_inputs, q)) for q in range(self.n)]
        self.available, self.reason = True, ""
        self.layers: list[_Layer] = []
        self.terms: list[tuple[int, tuple[int, ...]]] = []
        try:
            self._build(ansatz, readout)
        except _TooLarge as err:
            self.available, self.reason = False, str(err)
            self.layers, self.terms = [], []

    @staticmethod
    def _reach(encoder: Encoding, n_inputs: int, q: int) -> set[int]:
        """Letters with a possibly nonzero expectation on qubit ``q`` after the encoder (|0> has
        I and Z)."""
        gates = [g for s, g in enumerate(encoder.gates) if q * encoder.slots + s < n_inputs]
        return _spread({0, 3}, gates)

    def _initial(self, readout: Readout) -> list[tuple[int, tuple[int, ...]]]:
        if readout.kind == "probs":
            raise _TooLarge("a probability readout is a sum of 2^n Pauli strings")
        out = []
        for o, m in enumerate(readout.measured_qubits):
            s = [0] * self.n
            for q in m if isinstance(m, tuple) else (m,):
                s[q] = 3
            out.append((o, tuple(s)))
        return out

    def _build(self, ansatz: Ansatz, readout: Readout) -> None:
        n, per, ring = self.n, 3 * self.n, ansatz.ring()
        terms = self._initial(readout)
        layers = []
        for block in range(ansatz.n_blocks - 1, -1, -1):
            axes = [
                [
                    a
                    for k, a in enumerate(("rx", "ry", "rz"))
                    if block * per + k * n + q < ansatz.n_rotations
                ]
                for q in range(n)
            ]
            index: dict[tuple[int, tuple[int, ...]], int] = {}
            dst, src, weight, factors = [], [], [], []
            for i, (o, s) in enumerate(terms):
                choices = []
                for q, u in enumerate(s):
                    targets = sorted(_spread({u}, axes[q][::-1]))
                    if block == 0:  # the letters the encoded state has
                        targets = [v for v in targets if v in self.letters[q]]
                    if u == 0 or not axes[q]:
                        choices.append([(v, None) for v in targets])
                    else:
                        base = (block * n + q) * ENTRIES + (u - 1) * 3 - 1
                        choices.append([(v, base + v) for v in targets])
                for combo in itertools.product(*choices):
                    new = [v for v, _ in combo]
                    sign = 1
                    if block:  # the CZ ring after block - 1 (every block before the last is whole)
                        for a, b in ring:
                            new[a], new[b], sg = _CZ[(new[a], new[b])]
                            sign *= sg
                    j = index.setdefault((o, tuple(new)), len(index))
                    dst.append(j)
                    src.append(i)
                    weight.append(float(sign))
                    factors.append([f for _, f in combo if f is not None])
                    if len(dst) > MAX_ENTRIES:
                        raise _TooLarge(f"more than {MAX_ENTRIES} path entries in block {block}")
            if len(index) > MAX_TERMS:
                raise _TooLarge(f"more than {MAX_TERMS} Pauli terms after block {block}")
            layers.append(_Layer(dst, src, weight, factors, len(index)))
            terms = sorted(index, key=index.get)
        merged: list[_Layer] = []
        for layer in layers:  # compose where that adds no entries (the paper's: all into one)
            if merged and merged[-1].composed_size(layer) <= len(merged[-1]) + len(layer):
                merged[-1] = merged[-1].then(layer)
            else:
                merged.append(layer)
        self.layers, self.terms = merged, terms

    @property
    def n_terms(self) -> int:
        return len(self.terms)

    def summary(self) -> dict:
        """Term and path counts, for tests, benchmarks and docs."""
        return {
            "available": self.available,
            "reason": self.reason,
            "terms": self.n_terms,
            "terms_per_output": [
                sum(1 for o, _ in self.terms if o == j) for j in range(self.n_outputs)
            ],
            "paths_per_layer": [len(layer) for layer in self.layers],
            "max_support": max((sum(1 for u in s if u) for _, s in self.terms), default=0),
        }


# Per block and qubit, the entries of the Bloch rotation Rz(c) Ry(b) Rx(a), row by row, are
# linear in the 27 products (1|cos|sin)(c) (1|cos|sin)(b) (1|cos|sin)(a) (index 9 i_c + 3 i_b
# + i_a); so are their derivatives in a, b and c (d/da turns (1, cos a, sin a) into
# (0, -sin a, cos a)). One GEMM of the products gives the table a path's factors are read
# from: the 9 entries, their 27 derivatives (dR/da, dR/db, dR/dc) and the constants 1 (padding)
# and -1 (a path's sign, its first factor).
_ROTATION_TERMS = (
    ((12, 1),),  # R00 = cc cb
    ((17, 1), (19, -1)),  # R01 = cc sb sa - sc ca
    ((16, 1), (20, 1)),  # R02 = cc sb ca + sc sa
    ((21, 1),),  # R10 = sc cb
    ((26, 1), (10, 1)),  # R11 = sc sb sa + cc ca
    ((25, 1), (11, -1)),  # R12 = sc sb ca - cc sa
    ((6, -1),),  # R20 = -sb
    ((5, 1),),  # R21 = cb sa
    ((4, 1),),  # R22 = cb ca
)
ENTRIES = 9 + 27 + 2  # per block and qubit
ONE, MINUS_ONE = ENTRIES - 2, ENTRIES - 1  # table positions that hold exactly 1 and -1


def rotation_map(device, dtype) -> torch.Tensor:
    """(27, 38): trig products -> [R (9) | dR/da, dR/db, dR/dc (27) | 1 | -1]."""
    rot = torch.zeros(27, 9, dtype=torch.float64)
    for col, terms in enumerate(_ROTATION_TERMS):
        for row, w in terms:
            rot[row, col] = w
    eye = torch.eye(3, dtype=torch.float64)
    d = torch.tensor([[0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)  # d/dt of (1, c, s)
    derivs = [
        torch.kron(torch.kron(eye, eye), d),  # a: the last (fastest) factor
        torch.kron(torch.kron(eye, d), eye),
        torch.kron(torch.kron(d, eye), eye),
    ]
    signs = torch.zeros(27, 2, dtype=torch.float64)
    signs[0] = torch.tensor([1.0, -1.0])
    return torch.cat([rot, *(k.T @ rot for k in derivs), signs], 1).to(device, dtype)


def trig_index(blocks: int, n: int) -> torch.Tensor:
    """Where the 27 trig products of each block and qubit read their three factors, in the
    table ``[1, cos(angles), sin(angles)]`` of the angles (L, 3 axes, n) flattened."""
    count = blocks * 3 * n
    out = []
    for block in range(blocks):
        for q in range(n):
            at = [1 + (block * 3 + axis) * n + q for axis in range(3)]  # cos of rx, ry, rz
            for i_c, i_b, i_a in itertools.product(range(3), repeat=3):
                for axis, i in ((2, i_c), (1, i_b), (0, i_a)):
                    out.append(0 if i == 0 else at[axis] + (i - 1) * count)
    return torch.tensor(out)

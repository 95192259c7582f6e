"""The paper's two circuits (Table II): 8-qubit actor and critic, 54 trainable rotations each.

* actor: RY angle encoding of the 8 observation entries (one per qubit), <Z_q> on all 8 qubits
  -> 8 logits (the policy is ``softmax(beta_a <O_a>)`` with ``beta_a = 3``, applied outside).
* critic: 2-variable dense encoding (RX then RY per qubit) of the 16 state entries on 8 qubits,
  <Z_0> -> one value (``V = beta_c <O_c>`` with ``beta_c = 35``, applied outside).
"""

from __future__ import annotations

import torch

from qmarl.quantum.measure import Readout
from qmarl.quantum.vqc import VQC

__all__ = ["PAPER_QUBITS", "PAPER_ROTATIONS", "paper_circuit", "readout_for"]

PAPER_QUBITS = 8
PAPER_ROTATIONS = 54


def readout_for(n_qubits: int, n_outputs: int) -> Readout:
    """One logit per output: <Z_q> while outputs fit the qubits, then <Z_i Z_j> products."""
    if n_outputs <= n_qubits:
        return Readout("z", qubits=list(range(n_outputs)))
    pairs = [(i, j) for d in range(1, n_qubits) for i in range(n_qubits - d) for j in [i + d]]
    need = n_outputs - n_qubits
    if need > len(pairs):
        return Readout("probs", n_outputs=n_outputs)
    return Readout("z+zz", qubits=list(range(n_qubits)), pairs=pairs[:need])


def paper_circuit(kind: str, seed: int = 0, dtype: torch.dtype = torch.float32, **kw) -> VQC:
    """The paper's actor or critic circuit as an ``nn.Module`` (B, n_inputs) -> (B, n_outputs)."""
    if kind == "actor":
        return VQC(
            PAPER_QUBITS,
            n_inputs=PAPER_QUBITS,
            encoding="angle",
            n_rotations=PAPER_ROTATIONS,
            readout=readout_for(PAPER_QUBITS, 8),
            seed=seed,
            dtype=dtype,
            **kw,
        )
    if kind == "critic":
        return VQC(
            PAPER_QUBITS,
            n_inputs=2 * PAPER_QUBITS,
            encoding="dense2",
            n_rotations=PAPER_ROTATIONS,
            readout=Readout("z", qubits=[0]),
            seed=seed,
            dtype=dtype,
            **kw,
        )
    raise ValueError(f"unknown circuit kind {kind!r}; choose actor or critic")

"""A batched, differentiable state-vector simulator in plain torch and the paper's circuits."""

from qmarl.quantum.ansatz import Ansatz
from qmarl.quantum.circuit import Circuit, Op
from qmarl.quantum.encoding import ENCODINGS, Encoding
from qmarl.quantum.measure import Readout
from qmarl.quantum.paper import paper_circuit, readout_for
from qmarl.quantum.vqc import VQC

__all__ = [
    "ENCODINGS",
    "Ansatz",
    "Circuit",
    "Encoding",
    "Op",
    "Readout",
    "VQC",
    "paper_circuit",
    "readout_for",
]

"""The paper's Fig. 6 mini-experiment: regress ``y = sum_{i=1..4} x_i 2^{1-i}`` from 4 random
bits with 1-, 2- and 4-variable dense encodings, 50 trainable rotations each.

The encodings put 4 inputs on 4, 2 and 1 qubits respectively (angle ``pi/2 * x``); the output
``y_hat = (1 + <Z_0>) * 15/16`` spans the targets' range [0, 1.875]; MSE, Adam.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from qmarl.quantum import VQC, Readout

__all__ = ["ENCODING_QUBITS", "run_encoding_experiment", "target_function"]

ENCODING_QUBITS = {"angle": 4, "dense2": 2, "dense4": 1}
Y_MAX = 1.875
INPUT_SCALE = (
    math.pi / 2
)  # angle pi/2 per bit: with pi, RY(pi) RX(pi)|0> = i|0> and the bit pair (1, 1) aliases (0, 0)


def target_function(bits: torch.Tensor) -> torch.Tensor:
    """``y = sum_i x_i 2^{1-i}`` for bits (B, 4) -> (B,)."""
    weights = torch.tensor([1.0, 0.5, 0.25, 0.125], dtype=bits.dtype)
    return bits @ weights


def run_encoding_experiment(
    encoding: str, seed: int, steps: int = 300, batch: int = 16, lr: float = 0.05
) -> list[float]:
    """MSE (over all 16 bit patterns) after every training step."""
    g = torch.Generator().manual_seed(seed)
    model = VQC(
        ENCODING_QUBITS[encoding],
        4,
        encoding,
        n_rotations=50,
        readout=Readout("z", qubits=[0]),
        input_scale=INPUT_SCALE,
        seed=seed,
        dtype=torch.float64,
    )
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    all_bits = torch.tensor(
        [[(k >> (3 - i)) & 1 for i in range(4)] for k in range(16)], dtype=torch.float64
    )
    all_y = target_function(all_bits)
    curve = []
    for _ in range(steps):
        x = torch.randint(0, 2, (batch, 4), generator=g).double()
        pred = (1 + model(x)[:, 0]) * (Y_MAX / 2)
        loss = ((pred - target_function(x)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            full = (1 + model(all_bits)[:, 0]) * (Y_MAX / 2)
            curve.append(float(((full - all_y) ** 2).mean()))
    return curve


def summary(curves: dict[str, list[list[float]]]) -> dict:
    """Final MSE per encoding: mean and std across seeds."""
    return {
        e: {
            "final_mse_mean": float(np.mean([c[-1] for c in cs])),
            "final_mse_std": float(np.std([c[-1] for c in cs])),
        }
        for e, cs in curves.items()
    }

"""Actor and critic networks of the five schemes (paper §IV-C, Table III).

Quantum actor: RY angle encoding of the observation, one qubit per entry, the fixed VQC
ansatz, ``pi = softmax(beta_a <O_a>)`` with ``beta_a = 3`` (paper eqs. for pi_theta). Quantum
centralised critic: 2-variable dense encoding of the state, one qubit per two entries,
``V = beta_c <O_c>`` with ``beta_c = 35``. When there are more actions than qubits the actor
reads <Z_i> and then <Z_i Z_j> products so that every action has its own logit
(:func:`qmarl.quantum.readout_for`). Classical networks are linear layers with tanh; the
classical schemes' critics are VDN-style: one small value head per agent observation, summed.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from qmarl.quantum import VQC, Readout, readout_for

__all__ = [
    "ClassicalActor",
    "MLPCritic",
    "QuantumActor",
    "QuantumCritic",
    "RandomActor",
    "VDNCritic",
    "count_parameters",
]


def count_parameters(module: nn.Module | None) -> int:
    """Trainable parameters of a module (0 for None)."""
    return 0 if module is None else sum(p.numel() for p in module.parameters() if p.requires_grad)


def _mlp(sizes: list[int], seed: int) -> nn.Sequential:
    torch.manual_seed(seed)  # nn.Linear's init draws from the global generator
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class QuantumActor(nn.Module):
    """Parameter-shared quantum policy: logits = beta_a * <O_a>(z)."""

    def __init__(
        self,
        n_obs: int,
        n_actions: int,
        beta: float = 3.0,
        n_rotations: int = 54,
        seed: int = 0,
        **vqc,
    ):
        super().__init__()
        self.beta = beta
        self.vqc = VQC(
            n_obs,
            n_obs,
            "angle",
            n_rotations=n_rotations,
            readout=readout_for(n_obs, n_actions),
            seed=seed,
            **vqc,
        )
        self.n_actions = n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.beta * self.vqc(obs)[:, : self.n_actions]


class QuantumCritic(nn.Module):
    """Centralised quantum critic: V(s) = beta_c * <Z_0>(s), 2-variable dense encoding."""

    def __init__(
        self, n_state: int, beta: float = 35.0, n_rotations: int = 54, seed: int = 1, **vqc
    ):
        super().__init__()
        self.beta = beta
        n_qubits = max(1, math.ceil(n_state / 2))
        self.vqc = VQC(
            n_qubits,
            n_state,
            "dense2",
            n_rotations=n_rotations,
            readout=Readout("z", qubits=[0]),
            seed=seed,
            **vqc,
        )

    def forward(self, state: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.beta * self.vqc(state)[:, 0]


class ClassicalActor(nn.Module):
    """A linear-tanh policy network on one agent's observation."""

    def __init__(self, n_obs: int, n_actions: int, hidden: list[int], seed: int = 0):
        super().__init__()
        self.net = _mlp([n_obs, *hidden, n_actions], seed)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class MLPCritic(nn.Module):
    """A classical centralised critic on the state (Comp1, hybrid A2C after Schenk et al.)."""

    def __init__(self, n_state: int, hidden: list[int], seed: int = 1):
        super().__init__()
        self.net = _mlp([n_state, *hidden, 1], seed)

    def forward(self, state: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(state)[:, 0]


class VDNCritic(nn.Module):
    """VDN value decomposition: V(s) = sum_n v(z^n), one shared head on each agent's observation."""

    def __init__(self, n_obs: int, hidden: list[int], seed: int = 1):
        super().__init__()
        self.head = _mlp([n_obs, *hidden, 1], seed)

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``obs``: (B, N, n_obs) -> (B,)."""
        b, n, d = obs.shape
        return self.head(obs.reshape(b * n, d)).reshape(b, n).sum(dim=1)


class RandomActor(nn.Module):
    """Comp4, the random walk: uniform logits, no parameters."""

    def __init__(self, n_obs: int, n_actions: int):
        super().__init__()
        self.n_actions = n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.new_zeros(obs.shape[0], self.n_actions)

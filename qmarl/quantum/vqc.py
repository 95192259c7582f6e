"""A variational quantum circuit module: encoder -> ansatz -> readout, five ways to simulate.

``method``: ``"auto"`` (default) picks ``lightcone`` where the circuit's light cone is small
enough for it (:data:`~qmarl.quantum.lightcone.MAX_TERMS`) and its terms cost no more
arithmetic per sample than the adjoint sweep (the paper's circuits and shallow ansätze; not a
few qubits under a deep dense encoding, which have many more terms than amplitudes; measured:
the crossover sits near equal estimates), else ``adjoint`` up
to 12 qubits and ``layered`` above (where the adjoint plan's per-row right factors, 2**(3n/2)
entries per block, grow large). Measured for the paper's 8 qubits
(``scripts/bench/bench_quantum.py``, docs/benchmarks.md): ``lightcone`` is the fastest path in
forward+backward at every batch from 1 to 4096.

* ``"lightcone"`` (:mod:`qmarl.quantum.lightcone`): the Heisenberg picture. The measured
  observables moved back through the whole ansatz once per parameter value, as a few hundred
  Pauli terms on the qubits each output's light cone reaches; each sample's expectation is
  their overlap with its encoded product state (products of Bloch-vector components), so the
  batch costs one real GEMM forward and one backward, and the parameters' gradient needs no
  per-sample work at all. Exact; a hand-written backward; the plan cached while the
  parameters are unchanged. Outputs the readout only: probabilities (and shots) come from
  ``adjoint``.
* ``"adjoint"`` (:mod:`qmarl.quantum.adjoint`): the layered forward below as one autograd node
  with a hand-written adjoint backward; a block costs two GEMMs forward and at most four
  backward whatever its gate count, the first block none (it rotates the product state's
  qubits), and everything that depends only on the parameters (Kronecker factors, gradient
  maps) is cached between calls while the parameters' values are unchanged.
* ``"layered"``: the encoded state is a product state, built from
  two half-register Kronecker products without any gate simulation, and kept as a matrix
  ``S`` of shape (B, 2**h, 2**(n-h)). A block's rotation layer is ``K1 (x) K2`` (Kronecker of
  the per-qubit 2x2 gates of each half), applied as ``K1 @ S @ K2^T`` -- two small GEMMs over
  the whole batch -- and its CZ ring is a fixed +-1 mask. All blocks' 2x2 gates are built in
  one vectorised step; autograd differentiates it (the autograd reference for ``adjoint``).
* ``"fused"``: the input-independent ansatz fused into one 2**n x 2**n unitary per forward,
  applied as one GEMM. Batch-independent cost to build; kept for comparison (benchmarks).
* ``"reference"``: gate by gate through :class:`~qmarl.quantum.circuit.Circuit`.

On a noisy device (``noise``, :class:`~qmarl.quantum.noise.NoiseModel`) the outputs are the
exact noisy expectations by ``noise.method``: ``heisenberg`` (the default,
:mod:`qmarl.quantum.pauli`: the measured observables moved back through the noisy ansatz once
per parameter value, then one overlap with each sample's noisy product state), ``density`` or
``density-reference`` (:mod:`qmarl.quantum.density`, the references). Finite ``shots`` draw
from the exact distribution of the measured qubits' outcomes.

``grad``: ``"backprop"`` (autograd through the simulator) or ``"parameter_shift"`` (paper
eqs. for dL/dtheta_i: ``d<O>/dtheta_i = (<O>(theta + pi/2 e_i) - <O>(theta - pi/2 e_i)) / 2``,
all 2P shifted circuits evaluated as one parameter-batched forward, as hardware would run them).
The paper writes the rule without the 1/2; with gates ``exp(-i theta P / 2)`` the 1/2 is exact.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from qmarl.quantum.adjoint import AdjointExpectation, LayeredAdjoint
from qmarl.quantum.ansatz import Ansatz
from qmarl.quantum.circuit import Circuit
from qmarl.quantum.density import density_probs
from qmarl.quantum.encoding import Encoding
from qmarl.quantum.lightcone import LightconeEngine
from qmarl.quantum.measure import Readout, expectations, sample_expectations
from qmarl.quantum.noise import NoiseModel
from qmarl.quantum.pauli import HeisenbergEngine
from qmarl.quantum.statevector import basis_bits, product_state

__all__ = ["VQC"]

METHODS = ("auto", "lightcone", "adjoint", "layered", "fused", "reference")
FUSED_MAX_QUBITS = 10  # a fused unitary of 2**10 x 2**10 complex64 is 8 MiB
ADJOINT_MAX_QUBITS = 12  # its plan holds 2**(n/2) right factors of 2**(n/2) x 2**(n/2) per block
GRADS = ("backprop", "parameter_shift")


def _kron_rows(mats: torch.Tensor) -> torch.Tensor:
    """Kronecker product of (..., k, 2, 2) along k -> (..., 2**k, 2**k), factor 0 first."""
    out = mats[..., 0, :, :]
    for q in range(1, mats.shape[-3]):
        m = mats[..., q, :, :]
        d = out.shape[-1]
        out = (out[..., :, None, :, None] * m[..., None, :, None, :]).reshape(
            *out.shape[:-2], 2 * d, 2 * d
        )
    return out


class VQC(nn.Module):
    """Encoder + the paper's VQC ansatz + a diagonal readout, batched and differentiable.

    Maps inputs (B, n_inputs) to outputs (B, n_outputs) (expectations, before any scaling).
    """

    def __init__(
        self,
        n_qubits: int,
        n_inputs: int,
        encoding: str = "angle",
        n_rotations: int | None = None,
        depth: int | None = None,
        readout: Readout | None = None,
        input_scale: float = math.pi,
        encoding_axis: str = "ry",
        seed: int = 0,
        grad: str = "backprop",
        method: str = "auto",
        shots: int | None = None,
        dtype: torch.dtype = torch.float32,
        noise: NoiseModel | None = None,
    ):
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        if grad not in GRADS:
            raise ValueError(f"unknown grad {grad!r}; choose one of {GRADS}")
        self.n_qubits, self.n_inputs = n_qubits, n_inputs
        self.encoder = Encoding(encoding, n_qubits, encoding_axis, input_scale)
        self.encoder.check(n_inputs)
        if n_rotations is None and depth is None:
            depth = 2
        self.ansatz = Ansatz(n_qubits, n_rotations=n_rotations, depth=depth)
        self.readout = readout or Readout("z", qubits=list(range(n_qubits)))
        self.method, self.grad, self.shots = method, grad, shots
        if shots is not None and shots < 1:
            raise ValueError(f"shots must be >= 1 (None: exact), got {shots}")
        # a noisy device (qmarl.quantum.noise): exact expectations by noise.method
        self.noise = None if noise is None or noise.is_noiseless else noise
        self._heisenberg: HeisenbergEngine | None = None
        g = torch.Generator().manual_seed(seed)
        init = (
            torch.rand(self.ansatz.n_rotations, generator=g, dtype=torch.float64) * 2 - 1
        ) * math.pi
        self.theta = nn.Parameter(init.to(dtype))
        self.register_buffer("observable", self.readout.matrix(n_qubits, dtype), persistent=False)
        self.register_buffer("cz", self.ansatz.cz_sign(dtype=dtype), persistent=False)
        self.engine = LayeredAdjoint(self.ansatz)
        self.lightcone = LightconeEngine(self.ansatz, self.encoder, n_inputs, self.readout)
        self.seed = seed
        self.shot_generator: torch.Generator | None = None  # made on the data's device
        h = n_qubits // 2
        for name, k in (("_bits_left", h), ("_bits_right", n_qubits - h), ("_bits_all", n_qubits)):
            self.register_buffer(
                name, basis_bits(k).T.contiguous() if k else None, persistent=False
            )

    # -- description ------------------------------------------------------------------------
    @property
    def n_outputs(self) -> int:
        return self.readout.n_outputs

    @property
    def measured_qubits(self) -> list:
        """The qubit index (pair for ZZ, basis index for probs) of each output column."""
        return self.readout.measured_qubits

    @property
    def n_params(self) -> int:
        return self.theta.numel()

    def circuit(self) -> Circuit:
        """The whole circuit gate by gate (encoder then ansatz)."""
        c = Circuit(self.n_qubits)
        c.ops = self.encoder.ops(self.n_inputs) + self.ansatz.ops()
        return c

    def summary(self) -> dict:
        c = self.circuit()
        return {
            "qubits": self.n_qubits,
            "inputs": self.n_inputs,
            "encoding": self.encoder.kind,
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

    def to_qasm(self, x) -> str:
        """OpenQASM 2.0 for one input (qubit q is q[q]), current parameters bound."""
        x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
        return self.circuit().to_qasm(x, self.theta.detach())

    # -- simulation ------------------------------------------------------------------------
    def _halves(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoded product state as its two half-register factors (B, 2**h), (B, 2**(n-h))."""
        h = self.n_qubits // 2
        qs = self.encoder.qubit_states(x)
        if h == 0:  # one qubit: a 1 x 2 matrix
            return qs.new_ones(x.shape[0], 1), qs[:, 0]
        return product_state(qs[:, :h], self._bits_left), product_state(qs[:, h:], self._bits_right)

    def _probs_layered(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Basis probabilities (S, B, 2**n) for a parameter batch ``theta`` (S, P)."""
        h = self.n_qubits // 2
        b = x.shape[0]
        left, right = self._halves(x)
        state = left[:, :, None] * right[:, None, :]
        s_par = theta.shape[0]
        d1, d2 = state.shape[-2], state.shape[-1]
        state = state.unsqueeze(0).expand(s_par, b, d1, d2)
        gates = self.ansatz.gates(theta)  # (S, L, n, 2, 2)
        k2t = _kron_rows(gates[..., h:, :, :]).transpose(-1, -2)  # (S, L, D2, D2)
        k1t = _kron_rows(gates[..., :h, :, :]).transpose(-1, -2) if h else None
        cz = self.cz.reshape(d1, d2).to(state.real.dtype)
        # Every product is one GEMM over the whole batch: the factor acting on the last axis is
        # applied, the state transposed, the other factor applied; layouts alternate per block.
        flipped = False
        for layer, complete in enumerate(self.ansatz.complete):
            first, second = (k1t, k2t) if flipped else (k2t, k1t)
            rows, cols = state.shape[-2], state.shape[-1]
            state = (state.reshape(s_par, b * rows, cols) @ first[:, layer]).reshape(
                s_par, b, rows, cols
            )
            if second is not None:
                state = state.transpose(-1, -2).reshape(s_par, b * cols, rows) @ second[:, layer]
                state = state.reshape(s_par, b, cols, rows)
                flipped = not flipped
            if complete:
                state = state * (cz.T if flipped else cz)
        if flipped:
            state = state.transpose(-1, -2)
        probs = state.real**2 + state.imag**2
        return probs.reshape(theta.shape[0], b, -1)

    def _probs_fused(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        gates = self.ansatz.gates(theta)  # (S, L, n, 2, 2)
        full = _kron_rows(gates)  # (S, L, D, D)
        cz = self.cz.to(full.dtype)
        u = None
        for layer, complete in enumerate(self.ansatz.complete):
            m = full[:, layer] * cz[:, None] if complete else full[:, layer]
            u = m if u is None else m @ u
        psi0 = product_state(self.encoder.qubit_states(x), self._bits_all)  # (B, D)
        psi = psi0.unsqueeze(0) @ u.transpose(-1, -2)  # (S, B, D)
        return psi.real**2 + psi.imag**2

    def _probs_reference(self, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        c = self.circuit()
        out = []
        for s in range(theta.shape[0]):
            psi = c.state(x, theta[s])
            out.append(psi.real**2 + psi.imag**2)
        return torch.stack(out)

    def resolve(self, batch: int, method: str | None = None) -> str:
        """The simulation method used for a batch of ``batch`` inputs."""
        method = method or self.method
        if method == "auto":
            if self.lightcone.available and self.lightcone.cost_per_sample() <= self._cost():
                return "lightcone"
            return "adjoint" if self.n_qubits <= ADJOINT_MAX_QUBITS else "layered"
        if method == "lightcone" and not self.lightcone.available:
            raise ValueError(
                f"method 'lightcone' does not take this circuit: {self.lightcone.structure.reason}"
            )
        return method

    def _cost(self) -> int:
        """Real multiply-adds per sample of the adjoint path's forward+backward, roughly: two
        complex GEMMs of 2^n x 2^ceil(n/2) per block after the first, about thrice over."""
        n = self.n_qubits
        return 24 * max(1, self.ansatz.n_blocks - 1) * 2**n * 2 ** math.ceil(n / 2)

    @property
    def noise_method(self) -> str | None:
        """How the noisy device is simulated (:data:`qmarl.quantum.noise.METHODS`), None when
        noiseless."""
        return None if self.noise is None else self.noise.method or "heisenberg"

    def heisenberg(self) -> HeisenbergEngine:
        """The Heisenberg-picture engine of the present ``noise`` (made when it changes)."""
        if self._heisenberg is None or self._heisenberg.noise is not self.noise:
            self._heisenberg = HeisenbergEngine(self, self.noise)
        return self._heisenberg

    def _measured(self) -> list[int]:
        """The qubits the readout measures, in order."""
        if self.readout.kind == "probs":
            return list(range(self.n_qubits))
        return sorted(
            {q for m in self.measured_qubits for q in (m if isinstance(m, tuple) else (m,))}
        )

    def outcome_distribution(self, x: torch.Tensor, theta: torch.Tensor):
        """``(probs (B, K), values (K, n_out))``: the distribution of one shot's outcome and the
        readout's value at each, for parameters ``theta`` (P,). Noiseless or by density matrix:
        the ``2^n`` basis states; by the Heisenberg engine: the ``2^m`` outcomes of the ``m``
        measured qubits only (their projectors moved back through the circuit)."""
        if self.noise_method != "heisenberg":
            return self.probs(x, theta[None])[0], self.observable
        n, measured = self.n_qubits, self._measured()
        bits = basis_bits(n, x.device)[:, measured]  # (2^n, m)
        weights = 2 ** torch.arange(len(measured) - 1, -1, -1, device=x.device)
        outcome = (bits * weights).sum(-1)  # each basis state's outcome index
        k = 2 ** len(measured)
        proj = (outcome[:, None] == torch.arange(k, device=x.device)).to(self.observable.dtype)
        # the basis state with outcome k on the measured qubits and 0 elsewhere
        rows = (
            basis_bits(len(measured), x.device)
            * 2 ** (n - 1 - torch.tensor(measured, device=x.device))
        ).sum(-1)
        probs = self.heisenberg().expectations(x, theta[None], proj, key="outcomes")[0]
        return probs, self.observable[rows]

    def probs(self, x: torch.Tensor, theta: torch.Tensor, method: str | None = None):
        """Basis-state probabilities (S, B, 2**n) for a parameter batch ``theta`` (S, P); with
        ``noise``, those measured on the noisy device (readout error included)."""
        if self.noise is not None:
            if self.noise_method == "heisenberg":
                eye = torch.eye(2**self.n_qubits, dtype=self.observable.dtype, device=x.device)
                return self.heisenberg().expectations(x, theta, eye, key="probs")
            c = self.circuit()
            how = "fused" if self.noise_method == "density" else "reference"
            return torch.stack([density_probs(c, x, t, self.noise, how) for t in theta])
        method = self.resolve(x.shape[0], method)
        if method == "lightcone":  # it outputs the readout only: probabilities by the adjoint path
            method = "adjoint"
        if method == "adjoint":
            if torch.is_grad_enabled() and (theta.requires_grad or x.requires_grad):
                method = "layered"  # the adjoint node outputs expectations, not probabilities
            else:
                eye = torch.eye(2**self.n_qubits, dtype=self.observable.dtype, device=x.device)
                return self._adjoint(x, theta, eye)
        fn = {
            "layered": self._probs_layered,
            "fused": self._probs_fused,
            "reference": self._probs_reference,
        }[method]
        return fn(x, theta)

    def expectations(self, x: torch.Tensor, theta: torch.Tensor, method: str | None = None):
        """Exact outputs (S, B, n_out) for a parameter batch ``theta`` (S, P)."""
        if self.noise_method == "heisenberg":
            return self.heisenberg().expectations(x, theta, self.observable)
        how = None if self.noise is not None else self.resolve(x.shape[0], method)
        if how == "lightcone":
            return self._lightcone(x, theta)
        if how != "adjoint":
            return expectations(self.probs(x, theta, method), self.observable)
        return self._adjoint(x, theta, self.observable)

    def _lightcone(self, x: torch.Tensor, theta: torch.Tensor):
        return self.lightcone.expectations(x, theta)

    def _adjoint(self, x: torch.Tensor, theta: torch.Tensor, observable: torch.Tensor):
        plan = self.engine.plan(theta)
        qubits = self.encoder.qubit_states(x)
        if torch.is_grad_enabled() and (theta.requires_grad or qubits.requires_grad):
            return AdjointExpectation.apply(qubits, theta, self.engine, plan, observable)
        return self.engine.expectations(self.engine.outputs(qubits, plan)[-1], observable)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"expected inputs of shape (B, {self.n_inputs}), got {tuple(x.shape)}")
        x = x.to(self.theta.dtype)
        if self.grad == "parameter_shift":
            out = _ParameterShift.apply(x, self.theta, self)
        else:
            out = self.expectations(x, self.theta[None])[0]
        if self.shots:
            if self.shot_generator is None or self.shot_generator.device != x.device:
                self.shot_generator = torch.Generator(x.device).manual_seed(self.seed + 1)
            with torch.no_grad():
                probs, values = self.outcome_distribution(x, self.theta.detach())
                est = sample_expectations(probs, values, self.shots, self.shot_generator)
            out = out + (est - out).detach()  # the estimate's value, the exact gradient
        return out


class _ParameterShift(torch.autograd.Function):
    """Forward: exact outputs. Backward: the parameter-shift rule over all 2P shifted circuits."""

    @staticmethod
    def forward(ctx, x, theta, module):
        ctx.module = module
        ctx.save_for_backward(x, theta)
        with torch.no_grad():
            return module.expectations(x, theta[None])[0]

    @staticmethod
    def backward(ctx, grad_out):
        x, theta = ctx.saved_tensors
        p = theta.numel()
        eye = torch.eye(p, dtype=theta.dtype, device=theta.device) * (math.pi / 2)
        shifted = torch.cat([theta + eye, theta - eye])  # (2P, P)
        with torch.no_grad():
            vals = ctx.module.expectations(x, shifted)  # (2P, B, n_out)
        d_out = (vals[:p] - vals[p:]) / 2  # d<O>/dtheta_i, (P, B, n_out)
        grad_theta = torch.einsum("pbo,bo->p", d_out, grad_out)
        return None, grad_theta, None

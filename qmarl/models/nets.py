"""Actor and critic networks of the five schemes (paper §IV-C, Table III).

Quantum actor: RY angle encoding of the observation, one qubit per entry, the fixed VQC
ansatz, ``pi = softmax(beta_a <O_a>)`` with ``beta_a = 3`` (paper eqs. for pi_theta). Quantum
centralised critic: 2-variable dense encoding of the state, one qubit per two entries,
``V = beta_c <O_c>`` with ``beta_c = 35``. When there are more actions than qubits the actor
reads <Z_i> and then <Z_i Z_j> products so that every action has its own logit
(:func:`qmarl.quantum.readout_for`); the ``factored`` readout instead gives every value of the
three action factors (destination, quantity, QC) one qubit, ``logit(i, p, q) = beta_a (<Z_i> +
<Z_{M+p}> + <Z_{M+|P|+q}>)``, so the policy is a product of three small softmaxes (same
parameters, a better readout). Classical networks are linear layers with tanh; the
classical schemes' critics are VDN-style: one small value head per agent observation, summed.
Every critic can predict the value of each of eq. 6's weighted reward terms instead of the
reward alone (``n_terms``, for ``credit = "factors"``), and every learning actor has a
factored form (quantum: the factored readout; classical: a factored head).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from qmarl.errors import ConfigError
from qmarl.models.codec import FactoryLayout
from qmarl.quantum import VQC, Readout, readout_for

__all__ = [
    "ClassicalActor",
    "MLPCritic",
    "PriorActor",
    "QuantumActor",
    "QuantumCritic",
    "RandomActor",
    "RuleActor",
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


READOUTS = ("paper", "factored")
WIRINGS = ("natural", "lightcone")


def factor_matrix(layout: FactoryLayout) -> torch.Tensor:
    """(M + |P| + 2, n_actions) 0/1 matrix: row j is 1 on the actions whose factor value is j."""
    m, levels, _ = layout.factors
    a = np.arange(m * levels * 2)
    i, p, q = layout.split(a)
    rows = np.zeros((m + levels + 2, len(a)), dtype=np.float32)
    rows[i, a] = 1.0
    rows[m + p, a] = 1.0
    rows[m + levels + q, a] = 1.0
    return torch.from_numpy(rows)


class QuantumActor(nn.Module):
    """Parameter-shared quantum policy: logits = beta_a * <O_a>(z) (paper eq. for pi_theta).

    ``readout``: ``"paper"`` (one <Z> per action) or ``"factored"`` (one <Z> per action-factor
    value, summed per action; needs ``layout``). ``wiring``: ``"natural"`` (observation entry k
    on qubit k, the paper) or ``"lightcone"`` (a fixed permutation of the entries onto the
    qubits, :meth:`FactoryLayout.lightcone_order`, so that each factor's readout qubits can see
    the entries that factor needs; factored readout only). Neither adds a parameter.

    Named options, all off by default (then the module, its parameters and its outputs are the
    paper's, bit for bit):

    * ``input_weights``: a trainable weight per encoded angle, ``RY(pi w_k z_k)``, initialised
      to 1 (one row per encoding layer); trainable input scaling after Jerbi et al. 2021
      ("Parametrized quantum policies for reinforcement learning") and Skolik et al. 2022
      ("Quantum agents in the Gym"). The weighted input is still encoded as a product state,
      so the light-cone path of ``method = "auto"`` still applies. ``n_obs x reupload``
      parameters.
    * ``output_weights``: a trainable weight per readout, ``logit = w_r <O_r>`` summed as the
      readout sums, initialised to ``beta`` (so the first forward equals the paper's ``beta
      <O>``); trainable output scaling of the same papers. One parameter per readout output
      (the factored readout: ``M + |P| + 2``).
    * ``reupload = L``: data re-uploading (Pérez-Salinas et al. 2020): the encoding repeated
      before ``L`` of the ansatz's blocks, the same trainable rotations
      (:class:`qmarl.quantum.reupload.ReuploadingVQC`); the general state vector, not the
      light cone; exact, noiseless and by autograd only.
    """

    def __init__(
        self,
        n_obs: int,
        n_actions: int,
        beta: float = 3.0,
        n_rotations: int = 54,
        seed: int = 0,
        readout: str = "paper",
        layout: FactoryLayout | None = None,
        wiring: str = "natural",
        input_weights: bool = False,
        output_weights: bool = False,
        reupload: int = 1,
        **vqc,
    ):
        super().__init__()
        if readout not in READOUTS:
            raise ConfigError(f"readout must be one of {', '.join(READOUTS)}, got {readout!r}")
        if wiring not in WIRINGS:
            raise ConfigError(f"wiring must be one of {', '.join(WIRINGS)}, got {wiring!r}")
        if wiring == "lightcone" and readout != "factored":
            raise ConfigError("wiring 'lightcone' needs readout 'factored'")
        self.beta = beta
        factors = None
        if readout == "factored":
            factors = factor_matrix(layout)
            if factors.shape[0] > n_obs:
                raise ConfigError(
                    f"the factored readout needs {factors.shape[0]} qubits, the actor has {n_obs}"
                )
            circuit_readout = Readout("z", qubits=list(range(factors.shape[0])))
        else:
            circuit_readout = readout_for(n_obs, n_actions)
        self.register_buffer("factors", factors)
        order = None
        if wiring == "lightcone":
            m, levels, q = layout.factors
            groups = [
                list(range(m)),
                list(range(m, m + levels)),
                list(range(m + levels, m + levels + q)),
            ]
            radius = n_rotations // (3 * n_obs)  # one CZ ring per complete ansatz block
            order = torch.tensor(layout.lightcone_order(n_obs, radius, groups))
        self.register_buffer("order", order)
        if reupload == 1:
            self.vqc = VQC(
                n_obs,
                n_obs,
                "angle",
                n_rotations=n_rotations,
                readout=circuit_readout,
                seed=seed,
                **vqc,
            )
        else:
            self.vqc = _reuploading(n_obs, reupload, n_rotations, circuit_readout, seed, vqc)
        self.reupload = reupload
        dtype = self.vqc.theta.dtype
        self.input_weights = (
            nn.Parameter(torch.ones(reupload, n_obs, dtype=dtype)) if input_weights else None
        )
        n_out = self.vqc.n_outputs if factors is not None else n_actions
        self.output_weights = (
            nn.Parameter(torch.full((n_out,), float(beta), dtype=dtype)) if output_weights else None
        )
        self.n_actions = n_actions

    def encoded(self, obs: torch.Tensor) -> torch.Tensor:
        """What the circuit encodes: the observation in wiring order, times ``input_weights``
        (one row per encoding layer when ``reupload > 1``)."""
        x = obs if self.order is None else obs[:, self.order]
        if self.reupload > 1:
            x = x[:, None, :].expand(-1, self.reupload, -1)
            return x if self.input_weights is None else x * self.input_weights
        return x if self.input_weights is None else x * self.input_weights[0]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.vqc(self.encoded(obs))
        if self.output_weights is not None:
            z = z[:, : len(self.output_weights)] * self.output_weights
            return z if self.factors is None else z @ self.factors.to(z.dtype)
        if self.factors is not None:
            return self.beta * (z @ self.factors.to(z.dtype))
        return self.beta * z[:, : self.n_actions]


def _reuploading(n_obs, layers, n_rotations, readout, seed, vqc: dict):
    """The re-uploading circuit for :class:`QuantumActor` (``reupload > 1``); it simulates
    exactly, without noise or shots, and is differentiated by autograd."""
    from qmarl.quantum.reupload import ReuploadingVQC

    if vqc.get("grad", "backprop") != "backprop":
        raise ConfigError("reupload > 1 is differentiated by autograd only: grad 'backprop'")
    noise = vqc.get("noise")
    if (noise is not None and not noise.is_noiseless) or vqc.get("shots"):
        raise ConfigError("reupload > 1 simulates exactly: no noise, no shots")
    method = vqc.get("method", "statevector")
    extra = {"dtype": vqc["dtype"]} if "dtype" in vqc else {}
    try:
        return ReuploadingVQC(
            n_obs,
            n_obs,
            layers,
            n_rotations=n_rotations,
            readout=readout,
            seed=seed,
            method="reference" if method == "reference" else "statevector",
            **extra,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


class _TermCritic(nn.Module):
    """A critic that predicts the value of each of ``n_terms`` reward terms (1: the reward).

    ``term_totals(s, z) -> (B, n_terms)``: the team's value of each term; ``forward`` sums them
    into ``V(s)``. ``per_agent_terms(s, z) -> (B, N, n_terms)``: each agent's share of them,
    ``V_j(s) / N`` for a centralised critic (a state-only baseline, so the policy gradient stays
    unbiased), the heads ``v_j(z^n)`` for VDN (``credit = "shares"`` uses their sum,
    ``credit = "factors"`` the terms, docs/learning.md).
    """

    n_terms: int = 1

    def forward(self, state: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.term_totals(state, obs).sum(dim=-1)

    def per_agent_terms(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[1]
        return (self.term_totals(state, obs) / n)[:, None].expand(-1, n, -1)


class QuantumCritic(_TermCritic):
    """Centralised quantum critic: V(s) = beta_c * <Z_0>(s), 2-variable dense encoding.

    With ``n_terms > 1`` the value of reward term j is ``beta_c <Z_{r_j}>`` on readout qubits
    spread evenly over the register (a readout, not a parameter), and V their sum.
    """

    def __init__(
        self,
        n_state: int,
        beta: float = 35.0,
        n_rotations: int = 54,
        seed: int = 1,
        n_terms: int = 1,
        **vqc,
    ):
        super().__init__()
        self.beta, self.n_terms = beta, n_terms
        n_qubits = max(1, math.ceil(n_state / 2))
        if n_terms > n_qubits:
            raise ConfigError(f"a {n_qubits}-qubit critic cannot read {n_terms} reward terms")
        qubits = [j * n_qubits // n_terms for j in range(n_terms)]
        self.vqc = VQC(
            n_qubits,
            n_state,
            "dense2",
            n_rotations=n_rotations,
            readout=Readout("z", qubits=qubits),
            seed=seed,
            **vqc,
        )

    def term_totals(self, state: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.beta * self.vqc(state)[:, : self.n_terms]


class ClassicalActor(nn.Module):
    """A linear-tanh policy network on one agent's observation.

    ``layout`` given: the factored head, one output per action-factor value summed per action
    (``logit(i, p, q) = f_i + g_p + h_q``, the classical twin of the quantum factored readout);
    else one output per action."""

    def __init__(
        self,
        n_obs: int,
        n_actions: int,
        hidden: list[int],
        seed: int = 0,
        layout: FactoryLayout | None = None,
    ):
        super().__init__()
        factors = None if layout is None else factor_matrix(layout)
        self.register_buffer("factors", factors)
        out = n_actions if factors is None else factors.shape[0]
        self.net = _mlp([n_obs, *hidden, out], seed)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        y = self.net(obs)
        return y if self.factors is None else y @ self.factors.to(y.dtype)


class MLPCritic(_TermCritic):
    """A classical centralised critic on the state (Comp1, hybrid A2C after Schenk et al.);
    ``n_terms`` outputs, one per reward term."""

    def __init__(self, n_state: int, hidden: list[int], seed: int = 1, n_terms: int = 1):
        super().__init__()
        self.n_terms = n_terms
        self.net = _mlp([n_state, *hidden, n_terms], seed)

    def term_totals(self, state: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(state)


class VDNCritic(_TermCritic):
    """VDN value decomposition: V(s) = sum_n v(z^n), one shared head on each agent's observation
    (``n_terms`` outputs, one per reward term)."""

    def __init__(self, n_obs: int, hidden: list[int], seed: int = 1, n_terms: int = 1):
        super().__init__()
        self.n_terms = n_terms
        self.head = _mlp([n_obs, *hidden, n_terms], seed)

    def per_agent_terms(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Each agent's ``v_j(z^n)``: (B, N, n_obs) -> (B, N, n_terms)."""
        b, n, d = obs.shape
        return self.head(obs.reshape(b * n, d)).reshape(b, n, self.n_terms)

    def per_agent(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Each agent's value ``v(z^n)``: (B, N, n_obs) -> (B, N)."""
        return self.per_agent_terms(state, obs).sum(dim=-1)

    def term_totals(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``obs``: (B, N, n_obs) -> (B, n_terms)."""
        return self.per_agent_terms(state, obs).sum(dim=1)


class RandomActor(nn.Module):
    """Comp4, the random walk: uniform logits, no parameters."""

    def __init__(self, n_obs: int, n_actions: int):
        super().__init__()
        self.n_actions = n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.new_zeros(obs.shape[0], self.n_actions)


class RuleActor(nn.Module):
    """``rule``: a hand-written heuristic on each AMR's own observation (no parameters).

    * destination: the fleet is split over the warehouses in shares ``softmax(-gain * fill)``
      (an emptier warehouse gets more AMRs); AMR k takes the warehouse whose cumulative share
      covers ``(k + 1/2) / N``, so a shared rule does not herd;
    * quantity: the largest level the AMR actually carries (levels evenly spaced from
      ``p_min`` to ``p_max``, as fractions of the AMR capacity), else the smallest;
    * quality control: only when the load's precision is below ``qc_below`` (0: never, as QC
      costs ``w_d tau_qual = 0.3`` plus the detour and gains at most ``1 - 0.619``).

    Named options, each off at its default (the rule above, bit for bit):

    * ``qc_defects``: also QC when the load's defects, ``own load * (1 - precision)`` as a
      fraction of the AMR capacity, reach this (0: never by this test); QC removes them all,
      and a defect left on board costs precision in every later round until it is delivered;
    * ``fit_after_qc``: a level fits what is left after the QC the rule requests, ``own load *
      precision``, rather than the observed load (the defects QC removes cannot be delivered);
    * ``reserve``: a level fits when the AMR keeps at least ``reserve + fill_reserve * (f -
      1/2)`` of its capacity on board after delivering it, ``f`` the chosen warehouse's fill
      (a fuller warehouse: the AMR keeps more and conveys less; an emptier one: it may ask for
      more than it carries);
    * ``large_above``: at an own load of at least this, the largest level whatever the rest
      (the intake of the next round then fits; 1: only a full AMR, which takes it anyway).
    """

    def __init__(
        self,
        layout: FactoryLayout,
        gain: float,
        p_min: float,
        p_max: float,
        qc_below: float,
        qc_defects: float = 0.0,
        fit_after_qc: bool = False,
        reserve: float = 0.0,
        fill_reserve: float = 0.0,
        large_above: float = 1.0,
    ):
        super().__init__()
        for name, value, lo, hi in (
            ("qc_defects", qc_defects, 0.0, 1.0),
            ("reserve", reserve, -1.0, 1.0),
            ("fill_reserve", fill_reserve, -4.0, 4.0),
            ("large_above", large_above, 0.0, 1.0),
        ):
            if not lo <= value <= hi:
                raise ConfigError(f"rule {name} must be in [{lo:g}, {hi:g}], got {value}")
        if not isinstance(fit_after_qc, bool):
            raise ConfigError(f"rule fit_after_qc must be true or false, got {fit_after_qc!r}")
        self.layout, self.gain, self.qc_below = layout, gain, qc_below
        self.qc_defects, self.fit_after_qc = float(qc_defects), fit_after_qc
        self.reserve, self.fill_reserve = float(reserve), float(fill_reserve)
        self.large_above = float(large_above)
        n = layout.n_levels
        self.levels = np.linspace(p_min, p_max, n) if n > 1 else np.array([p_min])

    def choose(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B,) for observations (B, n_obs)."""
        lay = self.layout
        bits = obs[:, : lay.bits] > 0.5
        k = (bits * (1 << np.arange(lay.bits - 1, -1, -1))).sum(axis=1)
        fill = obs[:, lay.warehouses]
        share = np.exp(-self.gain * fill)
        share /= share.sum(axis=1, keepdims=True)
        pos = (k + 0.5) / lay.n_agents
        dest = np.minimum(
            (np.cumsum(share, axis=1) < pos[:, None]).sum(axis=1), lay.n_warehouses - 1
        )
        own = obs[:, lay.own_load]
        if self.qc_below > 0 or self.qc_defects > 0:
            # (the paper's observation has no precision entry: never QC)
            prec = obs[:, lay.precision]
            qc = prec < self.qc_below
            if self.qc_defects > 0:
                qc |= own * (1.0 - prec) >= self.qc_defects
            qc = qc.astype(int)
        else:
            qc = np.zeros(len(obs), dtype=int)
        if self.fit_after_qc:
            own = np.where(qc == 1, own * obs[:, lay.precision], own)
        room = own
        if self.reserve != 0.0 or self.fill_reserve != 0.0:
            f = fill[np.arange(len(obs)), dest]
            room = own - (self.reserve + self.fill_reserve * (f - 0.5))
        fits = self.levels[None, :] <= room[:, None] + 1e-9
        level = np.where(fits.any(axis=1), fits.sum(axis=1) - 1, 0)
        if self.large_above < 1.0:
            level = np.where(own >= self.large_above, len(self.levels) - 1, level)
        return lay.action(dest, level, qc)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        a = torch.as_tensor(self.choose(obs.detach().cpu().numpy()), device=obs.device)
        m, levels, q = self.layout.factors
        logits = obs.new_full((obs.shape[0], m * levels * q), -1e9)
        logits[torch.arange(len(a)), a] = 0.0
        return logits


PRIORS = ("none", "rule", "rule_tuned")  # rule: the rule's defaults; rule_tuned: TUNED_RULE's


class PriorActor(nn.Module):
    """A learning actor with the hand rule as its prior (a residual policy):
    ``logits(a | z) = base(a | z) + w * b(a | z)``, where ``b`` counts the factors of ``a``
    (destination, quantity, QC) that agree with the rule's choice on ``z`` (one-hot on the rule's
    action for the paper's joint readout). It adds no parameter: at ``w = 0`` it is the base
    actor, and a large ``w`` starts near the rule, so what the base learns is a correction of
    the rule. A factored base stays a product of three softmaxes. Every attribute the wrapper
    does not have (``vqc``, ``factors``, ...) is the base actor's."""

    def __init__(self, base: nn.Module, rule: RuleActor, weight: float):
        super().__init__()
        if not weight >= 0.0:
            raise ConfigError(f"prior_weight must be >= 0, got {weight}")
        self.base, self.rule, self.weight = base, rule, float(weight)

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("base"), name)

    def prior(self, obs: torch.Tensor) -> torch.Tensor:
        """``b(a | z)`` (B, A): the rule's agreement with each action."""
        chosen = torch.as_tensor(self.rule.choose(obs.detach().cpu().numpy()), device=obs.device)
        factors = getattr(self.base, "factors", None)
        if factors is None:
            out = obs.new_zeros(obs.shape[0], math.prod(self.rule.layout.factors))
            out[torch.arange(len(chosen)), chosen] = 1.0
            return out
        return factors.to(obs.dtype).T[chosen] @ factors.to(obs.dtype)

    def forward(self, obs: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """The logits; ``prior``: :meth:`prior` of ``obs`` when the caller has it already (an
        update's batch in its epochs, the teacher's demonstrations: a function of ``obs`` alone)."""
        logits = self.base(obs)
        prior = self.prior(obs) if prior is None else prior
        return logits + self.weight * prior.to(logits.dtype)

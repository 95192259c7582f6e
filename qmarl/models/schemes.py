"""The benchmark schemes of the paper's Table III and two references, as a registry.

| name | actor | critic | parameters (default scenario) |
|---|---|---|---|
| proposed | quantum | quantum | 54 + 54 = 108 |
| comp1 | quantum | classical on the state (hybrid A2C, Schenk et al.) | 54 + 55 = 109 |
| comp2 | classical | classical, VDN | 76 + 31 = 107 |
| comp3 | classical | classical, VDN | 20,952 + 19,993 = 40,945 |
| comp4 | random walk | none | 0 |
| rule | hand-written heuristic (:class:`qmarl.models.nets.RuleActor`) | none | 0 |
| planner | look-ahead in the environment, the rule as base policy (:mod:`qmarl.models.lookahead`) | none | 0 |

Those are the paper's networks (``configs/paper.toml``). The tuned configs (``credit =
"factors"``, factored heads, comp1 ``critic_hidden = 2``) give proposed 54 + 54 = 108 (the
critic reads four qubits), comp1 54 + 46 = 100, comp2 66 + 43 = 109, comp3 20,678 + 20,404.
The quantum actors' named options (off by default, :class:`qmarl.models.nets.QuantumActor`):
``input_weights = true`` adds 8 (one per encoded angle and encoding layer), ``output_weights =
true`` one per readout (6 with the factored readout), ``reupload = L`` none (the encoding
repeated before L of the same blocks; with ``input_weights`` 8 L). The CLI defaults of
proposed and comp1 turn both weights on (68-parameter actors: 122 and 114 in all).

Each scheme is one builder function; its keyword-only arguments are the scheme's model
options (the ``[model.<scheme>]`` table of a config), with the paper's values as defaults.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass

from torch import nn

from qmarl.errors import ConfigError
from qmarl.models.codec import FactoryLayout
from qmarl.models.lookahead import PlannerActor
from qmarl.models.nets import (
    PRIORS,
    READOUTS,
    ClassicalActor,
    MLPCritic,
    PriorActor,
    QuantumActor,
    QuantumCritic,
    RandomActor,
    RuleActor,
    VDNCritic,
)
from qmarl.quantum.noise import NoiseModel

__all__ = ["SCHEMES", "Scheme", "get_scheme"]

Sizes = tuple[int, int, int, int]  # agents, observation size, state size, actions


@dataclass(frozen=True)
class Scheme:
    """How to build one row of Table III for given environment sizes."""

    name: str
    description: str
    paper_parameters: str
    builder: Callable[..., tuple[nn.Module, nn.Module | None]]
    quantum: bool
    learns: bool = True

    def options(self) -> dict:
        """The scheme's model options and their defaults."""
        sig = inspect.signature(self.builder).parameters.values()
        return {p.name: p.default for p in sig if p.kind is inspect.Parameter.KEYWORD_ONLY}

    def resolve(self, options: dict) -> dict:
        """``options`` over the defaults; a key the scheme does not take is an error."""
        known = self.options()
        for key, value in options.items():
            if key not in known:
                raise ConfigError(
                    f"key 'model.{self.name}.{key}': scheme {self.name} has no option {key!r}"
                    + (f" (options: {', '.join(known)})" if known else " (it takes none)")
                )
            want = type(known[key])
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, want) or isinstance(value, bool) != (want is bool):
                raise ConfigError(
                    f"key 'model.{self.name}.{key}': must be a {want.__name__}, got {value!r}"
                )
        return known | options

    def build(
        self,
        sizes: Sizes,
        seed: int,
        grad: str = "backprop",
        options: dict | None = None,
        value_terms: int = 1,
    ) -> tuple[nn.Module, nn.Module | None]:
        """``(actor, critic)``; the critic is None for the schemes that do not learn. The critic
        predicts ``value_terms`` reward terms (1: the reward; ``credit = "factors"``: eq. 6's four
        weighted terms)."""
        opts = self.resolve(options or {})
        extra = {"grad": grad} if self.quantum else {}
        if self.learns:
            extra["value_terms"] = value_terms
        return self.builder(tuple(sizes), seed, **extra, **opts)


def _device(noise: str, shots: int) -> dict:
    """The VQC options of a quantum device: ``noise`` (a preset or ``key=value`` rates,
    :class:`qmarl.quantum.noise.NoiseModel`) and ``shots`` (0: exact expectations)."""
    try:
        model = NoiseModel.parse(noise)
    except ValueError as exc:
        raise ConfigError(f"noise {noise!r}: {exc}") from None
    if shots < 0:
        raise ConfigError(f"shots must be >= 0 (0: exact), got {shots}")
    return {"noise": model, "shots": shots or None}


TUNED_RULE = {
    "gain": 5.0,
    "qc_below": 0.7,
    "qc_defects": 0.15,
    "fit_after_qc": True,
    "reserve": 0.3,
    "fill_reserve": 0.4,
}
"""The tuned rule's options (docs/learning.md, "The best hand rule"), as ``configs/rule.toml``
sets them (``tests/test_rule.py`` holds the two equal): what ``prior = "rule_tuned"`` and the
planner's ``base = "rule_tuned"`` use."""

BASES = tuple(p for p in PRIORS if p != "none")  # the rules a planner can roll forward


def _rule_actor(sizes: Sizes, which: str = "rule") -> RuleActor:
    """The hand rule with the ``rule`` scheme's default settings (``which = "rule"``) or the
    tuned ones (``"rule_tuned"``, :data:`TUNED_RULE`)."""
    return _rule(sizes, 0, **(TUNED_RULE if which == "rule_tuned" else {}))[0]


def _with_prior(actor: nn.Module, sizes: Sizes, prior: str, weight: float) -> nn.Module:
    """``actor``, or with ``prior = "rule"`` (``"rule_tuned"``) the residual policy on the hand
    rule with its defaults (tuned options) (:class:`qmarl.models.nets.PriorActor`, weight
    ``prior_weight``)."""
    if prior not in PRIORS:
        raise ConfigError(f"prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    return actor if prior == "none" else PriorActor(actor, _rule_actor(sizes, prior), weight)


def _quantum_actor(
    sizes: Sizes,
    seed,
    grad,
    beta_actor,
    n_rotations,
    readout,
    wiring,
    noise="none",
    shots=0,
    input_weights=False,
    output_weights=False,
    reupload=1,
) -> QuantumActor:
    """The paper's shared quantum actor (RY angle encoding, the fixed ansatz, ``readout``,
    ``wiring`` of the observation onto the qubits), on a device with ``noise`` and ``shots``;
    ``input_weights``, ``output_weights`` and ``reupload`` are its named options (off: the
    paper's actor), :class:`qmarl.models.nets.QuantumActor`."""
    n, o, st, a = sizes
    layout = FactoryLayout.from_sizes(n, o, a, st) if readout == "factored" else None
    return QuantumActor(
        o,
        a,
        beta_actor,
        n_rotations,
        seed,
        readout,
        layout,
        wiring,
        input_weights,
        output_weights,
        reupload,
        grad=grad,
        **_device(noise, shots),
    )


def _proposed(
    sizes: Sizes,
    seed: int,
    grad: str = "backprop",
    value_terms: int = 1,
    *,
    beta_actor: float = 3.0,
    beta_critic: float = 35.0,
    n_rotations: int = 54,
    readout: str = "paper",
    wiring: str = "natural",
    noise: str = "none",
    shots: int = 0,
    prior: str = "none",
    prior_weight: float = 2.0,
    input_weights: bool = False,
    output_weights: bool = False,
    reupload: int = 1,
):
    actor = _quantum_actor(
        sizes,
        seed,
        grad,
        beta_actor,
        n_rotations,
        readout,
        wiring,
        noise,
        shots,
        input_weights,
        output_weights,
        reupload,
    )
    actor = _with_prior(actor, sizes, prior, prior_weight)
    critic = QuantumCritic(
        sizes[2],
        beta_critic,
        n_rotations,
        seed + 1,
        value_terms,
        grad=grad,
        **_device(noise, shots),
    )
    return actor, critic


def _comp1(
    sizes: Sizes,
    seed: int,
    grad: str = "backprop",
    value_terms: int = 1,
    *,
    beta_actor: float = 3.0,
    n_rotations: int = 54,
    readout: str = "paper",
    wiring: str = "natural",
    critic_hidden: int = 3,
    noise: str = "none",
    shots: int = 0,
    prior: str = "none",
    prior_weight: float = 2.0,
    input_weights: bool = False,
    output_weights: bool = False,
    reupload: int = 1,
):
    actor = _quantum_actor(
        sizes,
        seed,
        grad,
        beta_actor,
        n_rotations,
        readout,
        wiring,
        noise,
        shots,
        input_weights,
        output_weights,
        reupload,
    )
    actor = _with_prior(actor, sizes, prior, prior_weight)
    return actor, MLPCritic(sizes[2], [critic_hidden], seed + 1, value_terms)


def _classical_layout(sizes: Sizes, readout: str) -> FactoryLayout | None:
    """The factored head's layout (``readout = "factored"``), None for one output per action."""
    if readout not in READOUTS:
        raise ConfigError(f"readout must be one of {', '.join(READOUTS)}, got {readout!r}")
    n, o, st, a = sizes
    return FactoryLayout.from_sizes(n, o, a, st) if readout == "factored" else None


def _comp2(
    sizes: Sizes,
    seed: int,
    value_terms: int = 1,
    *,
    actor_hidden: int = 4,
    critic_hidden: int = 3,
    readout: str = "paper",
    prior: str = "none",
    prior_weight: float = 2.0,
):
    _, o, _, a = sizes
    actor = ClassicalActor(o, a, [actor_hidden], seed, _classical_layout(sizes, readout))
    return (
        _with_prior(actor, sizes, prior, prior_weight),
        VDNCritic(o, [critic_hidden], seed + 1, value_terms),
    )


def _comp3(
    sizes: Sizes,
    seed: int,
    value_terms: int = 1,
    *,
    hidden: int = 136,
    readout: str = "paper",
    prior: str = "none",
    prior_weight: float = 2.0,
):
    _, o, _, a = sizes
    actor = ClassicalActor(o, a, [hidden, hidden], seed, _classical_layout(sizes, readout))
    return (
        _with_prior(actor, sizes, prior, prior_weight),
        VDNCritic(o, [hidden, hidden], seed + 1, value_terms),
    )


def _comp4(sizes: Sizes, seed: int):
    _, o, _, a = sizes
    return RandomActor(o, a), None


def _rule(
    sizes: Sizes,
    seed: int,
    *,
    gain: float = 10.0,
    p_min: float = 0.12,
    p_max: float = 0.36,
    qc_below: float = 0.0,
    qc_defects: float = 0.0,
    fit_after_qc: bool = False,
    reserve: float = 0.0,
    fill_reserve: float = 0.0,
    large_above: float = 1.0,
):
    """The hand rule (:class:`qmarl.models.nets.RuleActor`); every option after ``qc_below``
    is off at its default, so ``_rule_actor`` (the prior and the planner's base) is unchanged,
    and ``configs/rule.toml`` sets the tuned ones."""
    n, o, st, a = sizes
    layout = FactoryLayout.from_sizes(n, o, a, st)
    if not layout.full and (qc_below > 0 or qc_defects > 0 or fit_after_qc):
        raise ConfigError(
            "the rule's QC options (qc_below, qc_defects, fit_after_qc; the tuned rule's) read "
            "the load's precision, which the paper's observation (observation = 'paper') does "
            "not hold: with it use the rule's defaults (prior = \"rule\", and the planner's "
            'base = "rule" for its teacher)'
        )
    return (
        RuleActor(
            layout,
            gain,
            p_min,
            p_max,
            qc_below,
            qc_defects=qc_defects,
            fit_after_qc=fit_after_qc,
            reserve=reserve,
            fill_reserve=fill_reserve,
            large_above=large_above,
        ),
        None,
    )


def _planner(
    sizes: Sizes,
    seed: int,
    *,
    samples: int = 2,
    depth: int = 2,
    passes: int = 1,
    gamma: float = 0.99,
    base: str = "rule",
    margin: float = 0.0,
):
    """The look-ahead planner; ``base``: the rule its futures roll forward, with its defaults
    (``"rule"``) or the tuned options (``"rule_tuned"``); ``margin``: the least gain in ``Q``
    (reward units) for which an AMR leaves its current action (0: any gain)."""
    if base not in BASES:
        raise ConfigError(f"base must be one of {', '.join(BASES)}, got {base!r}")
    rule = _rule_actor(sizes, base)
    return PlannerActor(rule, sizes[3], samples, depth, passes, gamma, seed, margin), None


SCHEMES: dict[str, Scheme] = {
    s.name: s
    for s in (
        Scheme(
            "proposed",
            "quantum actor + quantum centralised critic (the paper's QMARL)",
            "~110",
            _proposed,
            True,
        ),
        Scheme(
            "comp1",
            "quantum actor + classical critic (hybrid quantum-classical A2C)",
            "~110",
            _comp1,
            True,
        ),
        Scheme(
            "comp2",
            "classical actor + classical VDN critic, ~110 parameters",
            "~110",
            _comp2,
            False,
        ),
        Scheme(
            "comp3",
            "classical actor + classical VDN critic, ~40K parameters",
            "~40K",
            _comp3,
            False,
        ),
        Scheme("comp4", "random walk", "none", _comp4, False, learns=False),
        Scheme(
            "rule",
            "hand-written heuristic on each AMR's own observation (a yardstick)",
            "none",
            _rule,
            False,
            learns=False,
        ),
        Scheme(
            "planner",
            "look-ahead in the environment with the rule as base policy (a ceiling)",
            "none",
            _planner,
            False,
            learns=False,
        ),
    )
}


def get_scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise ConfigError(f"unknown scheme {name!r}; choose one of {', '.join(SCHEMES)}")
    return SCHEMES[name]

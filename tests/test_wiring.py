"""The actor's wiring of the observation onto its qubits (docs/learning.md, diagnosis 6).

After the ansatz's two CZ rings, <Z_r> depends only on the inputs of qubits within ring
distance 2 of r. With the natural wiring the factored readout's destination qubits (0, 1) cannot
see the warehouse loads (observation entries 4, 5); the ``lightcone`` wiring moves them in.
"""

import itertools

import pytest
import torch

from qmarl.config import TrainConfig
from qmarl.errors import ConfigError
from qmarl.learn.trainer import build_models
from qmarl.models.codec import FactoryLayout
from qmarl.models.nets import count_parameters

SIZES = [6, 8, 16, 8]  # agents, observation, state, actions of the default floor plan
LAYOUT = FactoryLayout.from_sizes(6, 8, 8)
GROUPS = [[0, 1], [2, 3], [4, 5]]  # readout qubits of destination, quantity, QC


def _actor(wiring: str):
    model = {"proposed": {"readout": "factored", "wiring": wiring}}
    actor, _, _ = build_models(TrainConfig(scheme="proposed", seed=3, model=model), SIZES)
    return actor


def _destination_logits_change(actor, entries: list[int]) -> float:
    """Largest change of the destination factor's logit difference when ``entries`` change."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(64, 8, generator=g)
    y = x.clone()
    y[:, entries] = torch.rand(64, len(entries), generator=g)
    with torch.no_grad():
        z = [actor.vqc(v if actor.order is None else v[:, actor.order]) for v in (x, y)]
    return float(((z[0][:, 0] - z[0][:, 1]) - (z[1][:, 0] - z[1][:, 1])).abs().max())


def test_natural_wiring_hides_the_warehouses_from_the_destination():
    warehouses = list(range(LAYOUT.warehouses.start, LAYOUT.warehouses.stop))
    # natural: unchanged up to float32 round-off; lightcone: the warehouses move the choice
    assert _destination_logits_change(_actor("natural"), warehouses) < 1e-5
    assert _destination_logits_change(_actor("lightcone"), warehouses) > 1e-2


def test_lightcone_order_is_an_optimal_permutation():
    order = LAYOUT.lightcone_order(8, 2, GROUPS)
    assert sorted(order) == list(range(8))

    def score(o):
        pos = {e: q for q, e in enumerate(o)}
        need = LAYOUT.factor_needs()
        return sum(
            min(abs(pos[e] - r) % 8, 8 - abs(pos[e] - r) % 8) <= 2
            for f, entries in enumerate(need)
            for e in entries
            for r in GROUPS[f]
        )

    best = max(score(p) for p in itertools.permutations(range(8)))
    assert score(order) == best > score(list(range(8)))
    # every factor sees what it needs from at least one of its readout qubits
    pos = {e: q for q, e in enumerate(order)}
    for f, entries in enumerate(LAYOUT.factor_needs()):
        for e in entries:
            assert any(min(abs(pos[e] - r), 8 - abs(pos[e] - r)) <= 2 for r in GROUPS[f]), (f, e)


def test_wiring_adds_no_parameter_and_is_checked():
    assert count_parameters(_actor("lightcone")) == count_parameters(_actor("natural")) == 54
    with pytest.raises(ConfigError, match="wiring must be one of"):
        _actor("spiral")
    bad = {"proposed": {"wiring": "lightcone"}}  # the paper's readout has no factors
    with pytest.raises(ConfigError, match="needs readout 'factored'"):
        build_models(TrainConfig(scheme="proposed", model=bad), SIZES)

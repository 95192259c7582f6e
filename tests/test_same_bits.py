"""The learner's faster paths give the same bits as the plain ones they replace.

Each speed-up of the update (docs/benchmarks.md, "The learner at the machine's speed") is taken
only when it changes no result: the compiled monomial loops against the tensor ops, the input
gradient through them against autograd's (and taken inside them against the GEMM), Adam's multi-tensor step against its loop, an update's
rule prior computed once against once per epoch.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qmarl.learn.cloning import cloning_loss, demo_prior, minibatch
from qmarl.models.nets import QuantumActor
from qmarl.quantum import lightcone


def _kron_case(chunks: int, rows: int, n: int, b: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    kron = torch.randn(rows * chunks, b, dtype=torch.float64, generator=g)
    kron[torch.rand(kron.shape, generator=g) < 0.2] = 0.0  # exact zeros, as sin(0) gives
    gather = torch.cat(
        [ch * rows + torch.randint(0, rows, (n,), generator=g) for ch in range(chunks)]
    )
    return kron, gather


@pytest.mark.parametrize("chunks", [1, 2, 3])
def test_compiled_monomials_are_the_tensor_ops_bits(chunks, monkeypatch):
    kron, gather = _kron_case(chunks, 81, 300, 77, seed=chunks)
    grad = torch.randn(300, 77, dtype=torch.float64)
    results = []
    for compiled in (True, False):
        monkeypatch.setattr(lightcone, "_compiled", lambda x, c=compiled: c)
        k = kron.clone().requires_grad_(True)
        out = lightcone.ChunkProduct.apply(k, gather, chunks)
        out.backward(grad)
        plain = lightcone._chunk_product(kron, gather, chunks)
        results.append((out.detach(), k.grad, plain))
    (a, ga, pa), (b, gb, pb) = results
    assert torch.equal(a, b) and torch.equal(pa, pb) and torch.equal(a, pa)
    assert torch.equal(ga, gb)
    assert ga.abs().sum() > 0  # (the gradient reached the table)


def test_actor_input_gradient_is_autograds_bits(monkeypatch):
    """The default actor (trainable input and output weights) through the light cone: every
    parameter's gradient with the compiled loops equals the one through plain tensor ops and
    autograd's own product rule."""
    obs = torch.rand(300, 8, dtype=torch.float64)
    obs[:, :3] = torch.randint(0, 2, (300, 3)).double()  # index bits: angles exactly 0
    grads = []
    for compiled in (True, False):
        monkeypatch.setattr(lightcone, "_compiled", lambda x, c=compiled: c)
        if not compiled:  # the plain product, by autograd
            monkeypatch.setattr(lightcone.ChunkProduct, "apply", staticmethod(_plain_apply))
        actor = QuantumActor(8, 8, input_weights=True, output_weights=True, seed=3)
        actor(obs).logsumexp(-1).sum().backward()
        grads.append([p.grad.clone() for p in actor.parameters()])
    assert all(torch.equal(x, y) for x, y in zip(*grads, strict=True))
    assert grads[0][1].abs().sum() > 0  # the input weights' gradient is there


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_fused_input_gradient_is_the_two_nodes_bits(dtype, monkeypatch):
    """``dL/dm = dense^T g`` taken term by term inside the compiled loop (one node) is the
    GEMM's value, then the same loop (two nodes): the default actor's every parameter gradient,
    both ways, for a loss whose gradient has exact zeros and both signs."""
    obs = torch.rand(500, 8, dtype=dtype)
    obs[:, :3] = torch.randint(0, 2, (500, 3)).to(dtype)
    used, grads = [], []
    fused = lightcone.LightconeOfKron.apply

    def two_nodes(kron, theta, engine, plan):
        c = engine.constants(kron.device, kron.dtype)
        mono = lightcone.ChunkProduct.apply(kron, c["gather"], c["chunks"])
        return lightcone.LightconeExpectation.apply(mono, theta, engine, plan)

    for apply in (fused, two_nodes):
        monkeypatch.setattr(
            lightcone.LightconeOfKron,
            "apply",
            staticmethod(lambda *a, f=apply: used.append(f) or f(*a)),
        )
        actor = QuantumActor(8, 8, input_weights=True, output_weights=True, seed=4).to(dtype)
        (actor(obs).clamp(-0.5, 0.5) * torch.linspace(-1, 1, 8, dtype=dtype)).sum().backward()
        grads.append([p.grad.clone() for p in actor.parameters()])
    assert used == [fused, two_nodes]  # (each path ran once)
    assert all(torch.equal(x, y) for x, y in zip(*grads, strict=True))
    assert grads[0][1].abs().sum() > 0  # (the input weights' gradient went through it)


def _plain_apply(kron, gather, chunks):
    parts = kron.index_select(0, gather).view(chunks, -1, kron.shape[1]).unbind(0)
    out = parts[0]
    for part in parts[1:]:
        out = out * part
    return out


def test_foreach_adam_is_the_loops_bits():
    def run(foreach):
        g = torch.Generator().manual_seed(1)
        ps = [
            torch.nn.Parameter(torch.randn(s, dtype=torch.float64, generator=g)) for s in (54, 8, 6)
        ]
        opt = torch.optim.Adam(ps, lr=0.01, weight_decay=1e-4, foreach=foreach)
        for i in range(50):
            for p in ps:
                p.grad = torch.randn(p.shape, dtype=torch.float64, generator=g) * 10.0 ** (
                    i % 5 - 2
                )
            opt.step()
        return ps

    assert all(torch.equal(a, b) for a, b in zip(run(False), run(True), strict=True))


def test_a_prior_given_once_is_the_prior_computed_each_time():
    from qmarl.models.codec import FactoryLayout
    from qmarl.models.nets import PriorActor
    from qmarl.models.schemes import _rule_actor

    layout = FactoryLayout.from_sizes(6, 8, 8, 16)
    base = QuantumActor(8, 8, readout="factored", layout=layout, seed=0)
    actor = PriorActor(base, _rule_actor((6, 8, 16, 8)), 3.0)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.random((500, 8)))
    actions = torch.as_tensor(rng.integers(0, 8, 500))
    prior = demo_prior(actor, obs)
    assert torch.equal(actor(obs), actor(obs, prior=prior))
    g = torch.Generator().manual_seed(2)
    mo, ma, mp = minibatch((obs, actions, prior), 64, g)
    assert torch.equal(mp, demo_prior(actor, mo))
    assert torch.equal(cloning_loss(actor, mo, ma, mp), cloning_loss(actor, mo, ma))
    assert demo_prior(base, obs) is None  # an actor without a prior

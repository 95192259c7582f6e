"""The quantum actor's named options: trainable input and output scaling, data re-uploading.

Each is checked against the gate-by-gate reference with autograd in float64, and the default
(every option off) is checked to be the paper's actor bit for bit.
"""

import functools

import pytest
import torch

from qmarl.config import TrainConfig, load_config
from qmarl.errors import ConfigError
from qmarl.learn.trainer import Trainer, build_models
from qmarl.models.codec import FactoryLayout
from qmarl.models.nets import QuantumActor, count_parameters
from qmarl.models.schemes import get_scheme
from qmarl.quantum import VQC, Readout
from qmarl.quantum.reupload import ReuploadingVQC, upload_blocks
from qmarl.run.evaluate import load_policy

SIZES = (6, 8, 16, 8)  # agents, observation, state, actions of the default factory
OPTIONS = ("input_weights", "output_weights", "reupload")


def _layout():
    n, o, st, a = SIZES
    return FactoryLayout.from_sizes(n, o, a, st)


def _actor(readout="factored", method="auto", **opts):
    layout = _layout() if readout == "factored" else None
    return QuantumActor(
        8, 8, 3.0, 54, 7, readout, layout, dtype=torch.float64, method=method, **opts
    )


def _perturb(actor, seed=0):
    """Move the options' parameters off their initial values (the same for a twin actor)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name in ("input_weights", "output_weights"):
            p = getattr(actor, name)
            if p is not None:
                p.add_(torch.rand(p.shape, generator=g, dtype=p.dtype) - 0.5)


def _outputs_and_grads(actor, obs):
    actor.zero_grad()
    out = actor(obs)
    (out.sin() * torch.arange(1, out.shape[1] + 1, dtype=out.dtype)).sum().backward()
    return out.detach(), {n: p.grad.clone() for n, p in actor.named_parameters()}


def test_default_actor_is_the_papers_bit_for_bit():
    obs = torch.rand(11, 8, dtype=torch.float64)
    for readout in ("factored", "paper"):
        actor = _actor(readout)
        assert [n for n, _ in actor.named_parameters()] == ["vqc.theta"]
        assert count_parameters(actor) == 54
        assert actor.input_weights is None and actor.output_weights is None
        z = actor.vqc(obs)
        if readout == "factored":
            want = 3.0 * (z @ actor.factors.to(z.dtype))
        else:
            want = 3.0 * z[:, :8]
        assert torch.equal(actor(obs), want)
    # the schemes' defaults and the CLI configs leave every option off
    for scheme in ("proposed", "comp1"):
        opts = get_scheme(scheme).options()
        assert (opts["input_weights"], opts["output_weights"], opts["reupload"]) == (False,) * 2 + (
            1,
        )
    cfg = load_config("configs/paper.toml")
    assert not set(OPTIONS) & set(cfg.model.get(cfg.scheme, {}))
    # rounds 3 and 14 of the tuning protocol made the scaling the CLI default of proposed and
    # comp1 (docs/learning.md): the same actor, the critics differ
    for scheme, critic_parameters in (("proposed", 54), ("comp1", 46)):
        cfg = load_config(f"configs/{scheme}.toml")
        actor, critic, _ = build_models(cfg, list(SIZES))
        assert (actor.input_weights is not None, actor.output_weights is not None) == (True, True)
        assert count_parameters(actor) + count_parameters(critic) == 68 + critic_parameters


def test_input_weights_at_one_change_nothing_and_keep_the_light_cone():
    obs = torch.rand(9, 8, dtype=torch.float64)
    plain, scaled = _actor(), _actor(input_weights=True)
    assert scaled.vqc.resolve(len(obs)) == "lightcone"
    assert torch.equal(plain(obs), scaled(obs))  # x * 1.0 is x exactly
    assert count_parameters(scaled) == 54 + 8


@pytest.mark.parametrize("readout", ["factored", "paper"])
def test_input_and_output_weights_match_the_gate_by_gate_reference(readout):
    obs = torch.rand(7, 8, dtype=torch.float64)
    fast = _actor(readout, input_weights=True, output_weights=True)
    ref = _actor(readout, "reference", input_weights=True, output_weights=True)
    assert fast.vqc.resolve(len(obs)) == "lightcone"
    assert count_parameters(fast) == 54 + 8 + (6 if readout == "factored" else 8)
    assert torch.equal(fast.output_weights, torch.full_like(fast.output_weights, 3.0))
    _perturb(fast), _perturb(ref)
    out, grads = _outputs_and_grads(fast, obs)
    out_ref, grads_ref = _outputs_and_grads(ref, obs)
    assert torch.allclose(out, out_ref, atol=1e-10, rtol=0)
    assert set(grads) == {"vqc.theta", "input_weights", "output_weights"}
    for name, g in grads.items():
        assert g.abs().max() > 1e-3, name  # every option's parameter moves the loss
        assert torch.allclose(g, grads_ref[name], atol=1e-10, rtol=0), name


@pytest.mark.parametrize("layers", [2, 3])
def test_reuploading_matches_the_gate_by_gate_reference(layers):
    obs = torch.rand(6, 8, dtype=torch.float64)
    fast = _actor(reupload=layers, input_weights=True)
    ref = _actor(method="reference", reupload=layers, input_weights=True)
    assert fast.vqc.method == "statevector" and ref.vqc.method == "reference"
    assert count_parameters(fast) == 54 + 8 * layers
    assert fast.input_weights.shape == (layers, 8)
    _perturb(fast), _perturb(ref)
    out, grads = _outputs_and_grads(fast, obs)
    out_ref, grads_ref = _outputs_and_grads(ref, obs)
    assert torch.allclose(out, out_ref, atol=1e-10, rtol=0)
    for name, g in grads.items():
        assert g.abs().max() > 1e-3, name
        assert torch.allclose(g, grads_ref[name], atol=1e-10, rtol=0), name
    # the encoding really is repeated: the outputs differ from the circuit that encodes once
    assert (out - _actor()(obs).detach()).abs().max() > 1e-2


def test_reuploading_circuit_places_the_encoding_before_its_blocks():
    assert upload_blocks(3, 1) == [0] and upload_blocks(3, 2) == [0, 1]
    assert upload_blocks(4, 2) == [0, 2] and upload_blocks(3, 3) == [0, 1, 2]
    c = ReuploadingVQC(8, 8, 2, n_rotations=54).circuit()
    names = [op.name for op in c.ops]
    # encoding (8 RY), block 1 (24 rotations, 8 CZ), encoding again, block 2, 6 RX
    assert names[:8] == ["ry"] * 8 and names[8:32] == ["rx"] * 8 + ["ry"] * 8 + ["rz"] * 8
    assert names[40:48] == ["ry"] * 8 and [op.param[1] for op in c.ops[40:48]] == list(range(8, 16))
    assert c.n_params == 54 and names.count("ry") == 16 + 16 + 0
    assert len(c.ops) == 8 + 32 + 8 + 32 + 6


def test_one_layer_of_reuploading_is_the_papers_circuit():
    x = torch.rand(5, 8, dtype=torch.float64)
    ro = Readout("z", qubits=list(range(6)))
    for n_rotations in (54, 48, 20):
        one = ReuploadingVQC(8, 8, 1, n_rotations=n_rotations, readout=ro, seed=3, dtype=x.dtype)
        vqc = VQC(8, 8, "angle", n_rotations=n_rotations, readout=ro, seed=3, dtype=x.dtype)
        assert torch.equal(one.theta, vqc.theta)
        assert torch.allclose(one(x), vqc(x), atol=1e-12, rtol=0)


def test_bad_options_are_refused_in_one_line():
    with pytest.raises(ConfigError, match="reupload must be 1 to 3"):
        _actor(reupload=4)
    with pytest.raises(ConfigError, match="autograd only"):
        get_scheme("proposed").build(SIZES, 0, "parameter_shift", {"reupload": 2})
    with pytest.raises(ConfigError, match="no noise, no shots"):
        get_scheme("comp1").build(SIZES, 0, options={"reupload": 2, "shots": 100})
    with pytest.raises(ConfigError, match="must be a bool"):
        get_scheme("proposed").build(SIZES, 0, options={"input_weights": 1})


@pytest.mark.parametrize(
    "options", [{"input_weights": True, "output_weights": True}, {"reupload": 2}]
)
def test_options_train_on_the_abstract_factory_and_reload(tmp_path, options):
    import factory3d

    cfg = TrainConfig(
        scheme="comp1",
        updates=2,
        seed=3,
        teacher="none",
        env={"drive": "abstract"},
        model={"comp1": {"readout": "factored"} | options},
    )
    env_fn = functools.partial(
        factory3d.make_env, "lcd_factory", episode_rounds=2, drive="abstract"
    )
    initial, _, _ = build_models(cfg, list(SIZES))
    before = {n: p.detach().clone() for n, p in initial.named_parameters()}
    trainer = Trainer(cfg, env_fn, out=tmp_path / "run", log=lambda *a: None, progress=False)
    trainer.train()
    after = dict(trainer.actor.named_parameters())
    assert set(before) == set(after) and len(before) == 1 + len(
        [k for k in options if k != "reupload"]
    )
    for name in before:  # the optimiser updates the options' parameters too
        assert not torch.equal(before[name], after[name].detach()), name
    _, loaded = load_policy(tmp_path / "run")  # the checkpoint holds them and reloads them
    for name, p in loaded.named_parameters():
        assert torch.equal(p.detach(), after[name].detach()), name

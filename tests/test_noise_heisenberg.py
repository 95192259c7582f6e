"""The Heisenberg-picture noisy path (qmarl.quantum.pauli), the default under noise: equal to the
density-matrix reference on the paper's circuits and on every encoder, readout and ansatz
shape, with the same gradients by backprop and by parameter shift, a parameter cache that
never serves stale values, and finite shots drawn from the exact outcome distribution."""

import math

import pytest
import torch

from qmarl.quantum import gates as G
from qmarl.quantum.density import density_probs
from qmarl.quantum.measure import Readout
from qmarl.quantum.noise import PRESETS, NoiseModel
from qmarl.quantum.paper import paper_circuit
from qmarl.quantum.pauli import ptm_of_unitary, rotation_ptms, walsh_hadamard
from qmarl.quantum.vqc import VQC

F64 = torch.float64
CHANNELS = {
    "depolarizing": NoiseModel(p1=3e-3, p2=3e-2),
    "relaxation": NoiseModel(t1=50e-6, t2=40e-6, gate_time_1q=1e-6, gate_time_2q=4e-6),
    "readout": NoiseModel(readout=0.04),
    "all (nisq)": PRESETS["nisq"],
    "strong": NoiseModel(
        p1=0.05, p2=0.1, t1=10e-6, t2=12e-6, gate_time_1q=1e-6, gate_time_2q=2e-6, readout=0.1
    ),
}


def _random(vqc: VQC, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, vqc.n_inputs, generator=g, dtype=F64)
    theta = (torch.rand(vqc.n_params, generator=g, dtype=F64) - 0.5) * 4 * math.pi
    vqc.theta.data.copy_(theta)
    return x, theta


def _reference(vqc: VQC, x, theta, noise) -> torch.Tensor:
    return density_probs(vqc.circuit(), x, theta, noise) @ vqc.observable


def test_pauli_transfer_matrices_of_the_rotations_and_the_walsh_hadamard_transform():
    angles = torch.tensor([0.3, -1.2, 2.5], dtype=F64)
    for axis, gate in enumerate((G.rx, G.ry, G.rz)):
        closed = rotation_ptms(angles, torch.tensor(axis))
        assert torch.allclose(closed, ptm_of_unitary(gate(angles)), atol=1e-15)
    diag = torch.tensor([[1.0, 2.0, -3.0, 5.0]], dtype=F64).T  # 2 qubits: |00>..|11>
    o = walsh_hadamard(diag, 2)[:, 0]  # coefficients of II, IZ, ZI, ZZ
    z = torch.tensor([1.0, -1.0], dtype=F64)
    one = torch.ones(2, dtype=F64)
    basis = [torch.kron(a, b) for a in (one, z) for b in (one, z)]
    assert torch.allclose(sum(c * v for c, v in zip(o, basis, strict=True)), diag[:, 0])


@pytest.mark.parametrize("kind", ["actor", "critic"])
@pytest.mark.parametrize("channel", list(CHANNELS))
def test_the_paper_circuits_equal_the_density_matrix_reference(kind, channel):
    noise = CHANNELS[channel]
    vqc = paper_circuit(kind, dtype=F64, noise=noise)
    assert vqc.noise_method == "heisenberg"
    x, theta = _random(vqc, batch=3, seed=4)
    out = vqc(x)
    ref = _reference(vqc, x, theta, noise)
    assert (out - ref).abs().max() <= 1e-10
    clean = paper_circuit(kind, dtype=F64)
    clean.theta.data.copy_(theta)
    assert (out - clean(x)).abs().max() > 1e-4  # the noise is there


SHAPES = {
    "1 qubit": dict(n=1, inputs=1, encoding="angle", rotations=3),
    "2 qubits, one CZ": dict(n=2, inputs=2, encoding="angle", rotations=12),
    "3 qubits, rx, fewer inputs": dict(n=3, inputs=2, encoding="angle", axis="rx", rotations=20),
    "4 qubits, rz, zz": dict(
        n=4,
        inputs=4,
        encoding="angle",
        axis="rz",
        rotations=24,
        readout=Readout("zz", pairs=[(0, 2), (1, 3)]),
    ),
    "5 qubits, dense2, z+zz": dict(
        n=5,
        inputs=9,
        encoding="dense2",
        rotations=33,
        readout=Readout("z+zz", qubits=[4, 1], pairs=[(0, 4)]),
    ),
    "4 qubits, dense4, probs": dict(
        n=4, inputs=13, encoding="dense4", rotations=30, readout=Readout("probs", n_outputs=5)
    ),
    "6 qubits, no complete block": dict(n=6, inputs=6, encoding="angle", rotations=10),
}


@pytest.mark.parametrize("shape", list(SHAPES))
def test_every_encoder_readout_and_ansatz_shape_equals_the_reference(shape):
    s = SHAPES[shape]
    noise = CHANNELS["strong"]
    vqc = VQC(
        s["n"],
        s["inputs"],
        s["encoding"],
        n_rotations=s["rotations"],
        readout=s.get("readout"),
        encoding_axis=s.get("axis", "ry"),
        dtype=F64,
        noise=noise,
        seed=5,
    )
    x, theta = _random(vqc, batch=4, seed=6)
    assert (vqc(x) - _reference(vqc, x, theta, noise)).abs().max() <= 1e-10


@pytest.mark.parametrize("kind", ["actor", "critic"])
def test_backprop_gradients_equal_the_density_matrix_backprop(kind):
    noise = PRESETS["nisq"]
    vqc = paper_circuit(kind, dtype=F64, noise=noise)
    x, theta = _random(vqc, batch=2, seed=7)
    x = x.requires_grad_(True)
    w = torch.linspace(-1, 1, vqc.n_outputs, dtype=F64)
    g_theta, g_x = torch.autograd.grad((vqc(x) * w).sum(), (vqc.theta, x))
    t = theta.clone().requires_grad_(True)
    ref_theta, ref_x = torch.autograd.grad((_reference(vqc, x, t, noise) * w).sum(), (t, x))
    assert (g_theta - ref_theta).abs().max() <= 1e-10
    assert (g_x - ref_x).abs().max() <= 1e-10
    assert g_theta.abs().max() > 1e-3


def test_the_parameter_shift_rule_equals_backprop_under_noise():
    noise = CHANNELS["strong"]
    kw = dict(encoding="dense2", n_rotations=36, seed=4, dtype=F64, noise=noise)
    auto, shift = VQC(5, 10, **kw), VQC(5, 10, grad="parameter_shift", **kw)
    x, theta = _random(auto, batch=3, seed=10)
    shift.theta.data.copy_(theta)
    w = torch.linspace(-1, 1, auto.n_outputs, dtype=F64)
    (g_auto,) = torch.autograd.grad((auto(x) * w).sum(), auto.theta)
    (g_shift,) = torch.autograd.grad((shift(x) * w).sum(), shift.theta)
    assert (g_shift - g_auto).abs().max() <= 1e-10 and g_auto.abs().max() > 1e-3


def test_the_cache_serves_unchanged_parameters_only():
    noise = PRESETS["nisq"]
    vqc = VQC(5, 5, n_rotations=40, dtype=F64, noise=noise)
    x, _ = _random(vqc, batch=2, seed=8)
    engine = vqc.heisenberg()
    with torch.no_grad():
        first = vqc(x)
        again = vqc(x[:1])
    assert engine.built == 1 and torch.equal(again, first[:1])  # a rollout's next round
    opt = torch.optim.SGD(vqc.parameters(), lr=0.1)
    vqc(x).sum().backward()  # with a gradient: computed afresh, not from the cache
    assert engine.built == 2
    opt.step()
    with torch.no_grad():
        moved = vqc(x)
    assert engine.built == 3 and (moved - first).abs().max() > 1e-4
    assert (moved - _reference(vqc, x, vqc.theta.detach(), noise)).abs().max() <= 1e-10
    vqc.noise = NoiseModel(p1=0.02)  # a new device (qmarl evaluate --noise): a new engine
    with torch.no_grad():
        other = vqc(x)
    assert (other - _reference(vqc, x, vqc.theta.detach(), vqc.noise)).abs().max() <= 1e-10


@pytest.mark.parametrize("method", ["density", "density-reference"])
def test_the_method_option_selects_the_density_matrix_and_agrees(method):
    noise = NoiseModel.parse(f"nisq,method={method}")
    assert noise.method == method and noise.p2 == PRESETS["nisq"].p2
    kw = dict(encoding="angle", n_rotations=20, seed=2, dtype=F64)
    slow = VQC(4, 4, noise=noise, **kw)
    fast = VQC(4, 4, noise=PRESETS["nisq"], **kw)
    assert slow.noise_method == method and fast.noise_method == "heisenberg"
    x = torch.rand(3, 4, dtype=F64)
    assert (slow(x) - fast(x)).abs().max() <= 1e-10
    with pytest.raises(ValueError, match="noise method must be one of"):
        NoiseModel.parse("nisq,method=fast")


def test_shots_sample_the_exact_outcome_distribution_of_the_measured_qubits():
    noise = PRESETS["nisq"]
    readout = Readout("z+zz", qubits=[1], pairs=[(1, 3)])  # measures qubits 1 and 3
    kw = dict(encoding="angle", n_rotations=24, readout=readout, seed=3, dtype=F64)
    vqc = VQC(4, 4, noise=noise, **kw)
    x, theta = _random(vqc, batch=3, seed=9)
    probs, values = vqc.outcome_distribution(x, theta)
    full = density_probs(vqc.circuit(), x, theta, noise).reshape(3, 2, 2, 2, 2)
    marginal = full.sum(dim=(1, 3)).reshape(3, 4)  # outcome index: bit of q1, bit of q3
    assert (probs - marginal).abs().max() <= 1e-10
    assert torch.equal(values, torch.tensor([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=F64))
    shots = VQC(4, 4, noise=noise, shots=4000, **kw)
    shots.theta.data.copy_(theta)
    est = torch.stack([shots(x) for _ in range(25)])  # 100,000 shots per output in all
    exact = probs @ values
    assert (est.mean(0) - exact).abs().max() <= 4 / math.sqrt(100_000)
    assert (est - exact).abs().max() > 1e-3  # each estimate carries shot noise
    again = VQC(4, 4, noise=noise, shots=4000, **kw)
    again.theta.data.copy_(theta)
    assert torch.equal(again(x), est[0])  # seeded: the same shots


def test_float32_stays_within_single_precision_of_the_float64_reference():
    noise = PRESETS["nisq"]
    vqc = paper_circuit("actor", noise=noise)  # float32, the training dtype
    wide = paper_circuit("actor", dtype=F64)
    x, theta = _random(wide, batch=4, seed=11)
    vqc.theta.data.copy_(theta.float())
    out = vqc(x.float()).double()
    ref = _reference(wide, x, theta.float().double(), noise)
    assert out.dtype == F64 and (out - ref).abs().max() <= 2e-5

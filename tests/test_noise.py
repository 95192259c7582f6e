"""Noisy circuits by density matrix: noise 0 is the noiseless simulator, each channel does what
its formula says, and the paper's actor and critic agree with Qiskit Aer's density-matrix
simulator under every channel."""

import math

import pytest
import torch

from qmarl.quantum.circuit import Circuit
from qmarl.quantum.density import density_probs, readout_confusion, simulate_density
from qmarl.quantum.measure import Readout
from qmarl.quantum.noise import PRESETS, NoiseModel
from qmarl.quantum.paper import paper_circuit

F64 = torch.float64


def _z(probs: torch.Tensor, n: int) -> torch.Tensor:
    """<Z_q> for every qubit (qubit 0 the most significant bit) from basis probabilities."""
    idx = torch.arange(2**n)
    signs = torch.stack([1 - 2 * ((idx >> (n - 1 - q)) & 1) for q in range(n)], 1).to(F64)
    return probs @ signs


def _paper(kind: str, batch: int = 3, seed: int = 0):
    vqc = paper_circuit(kind, seed=seed, dtype=F64)
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, vqc.n_inputs, generator=g, dtype=F64)
    theta = (torch.rand(vqc.n_params, generator=g, dtype=F64) - 0.5) * 4 * math.pi
    return vqc, x, theta


CHANNELS = {
    "depolarizing": NoiseModel(p1=3e-3, p2=3e-2),
    "relaxation": NoiseModel(t1=50e-6, t2=40e-6, gate_time_1q=1e-6, gate_time_2q=4e-6),
    "readout": NoiseModel(readout=0.04),
    "all (nisq)": PRESETS["nisq"],
}


@pytest.mark.parametrize("kind", ["actor", "critic"])
def test_noise_zero_is_the_noiseless_simulator(kind):
    vqc, x, theta = _paper(kind)
    exact = vqc.probs(x, theta[None], "reference")[0]
    assert torch.allclose(density_probs(vqc.circuit(), x, theta, NoiseModel()), exact, atol=1e-12)


@pytest.mark.parametrize("kind", ["actor", "critic"])
def test_fused_superoperators_match_the_gate_by_gate_reference(kind):
    vqc, x, theta = _paper(kind, batch=1, seed=1)
    for noise in (PRESETS["nisq"], NoiseModel()):  # every channel at once, and none
        fused = density_probs(vqc.circuit(), x, theta, noise, "fused")
        ref = density_probs(vqc.circuit(), x, theta, noise, "reference")
        assert (fused - ref).abs().max() <= 1e-12


def test_each_channel_follows_its_formula():
    a = 0.7
    one = Circuit(1).add("ry", 0, param=a)
    z = lambda noise: float(_z(density_probs(one, None, None, noise), 1)[0, 0])  # noqa: E731
    assert z(NoiseModel(p1=0.1)) == pytest.approx(0.9 * math.cos(a), abs=1e-12)
    assert z(NoiseModel(readout=0.05)) == pytest.approx(0.9 * math.cos(a), abs=1e-12)
    # T1 / T2 over one gate: populations relax by exp(-t/T1), coherences by exp(-t/T2)
    t, t1, t2 = 1e-6, 5e-6, 3e-6
    plus = Circuit(1).add("ry", 0, param=math.pi / 2)
    rho = simulate_density(plus, None, None, NoiseModel(t1=t1, t2=t2, gate_time_1q=t))[0]
    assert float(rho[1, 1].real) == pytest.approx(0.5 * math.exp(-t / t1), abs=1e-12)
    assert float(abs(rho[0, 1])) == pytest.approx(0.5 * math.exp(-t / t2), abs=1e-12)
    # two-qubit depolarizing mixes the pair: a Bell pair's <Z0 Z1> = 1 shrinks to 1 - p2
    bell = Circuit(2).add("h", 0).add("cnot", 0, 1)
    p = density_probs(bell, None, None, NoiseModel(p2=0.2))[0]
    assert float(p[0] + p[3] - p[1] - p[2]) == pytest.approx(0.8, abs=1e-12)


def test_readout_confusion_flips_each_bit_independently():
    probs = torch.tensor([[1.0, 0, 0, 0]], dtype=F64)  # |00>
    out = readout_confusion(probs, 0.1, 2)[0]
    assert torch.allclose(out, torch.tensor([0.81, 0.09, 0.09, 0.01], dtype=F64), atol=1e-15)


def test_gradients_flow_through_the_noisy_circuit_and_match_finite_differences():
    vqc, x, theta = _paper("actor", batch=2)
    theta = theta[:10].clone().requires_grad_(True)
    small = Circuit(8)
    small.ops = [
        op
        for op in vqc.circuit().ops
        if op.param is None or op.param[0] != "theta" or op.param[1] < 10
    ]
    noise = PRESETS["nisq"]
    loss = _z(density_probs(small, x, theta, noise), 8).sum()
    (grad,) = torch.autograd.grad(loss, theta)
    eps = 1e-6
    for i in (0, 4, 9):
        d = torch.zeros_like(theta)
        d[i] = eps
        with torch.no_grad():
            hi = _z(density_probs(small, x, theta + d, noise), 8).sum()
            lo = _z(density_probs(small, x, theta - d, noise), 8).sum()
        assert float(grad[i]) == pytest.approx(float(hi - lo) / (2 * eps), abs=1e-7)


def test_noise_models_parse_and_refuse_bad_rates():
    assert NoiseModel.parse("nisq") == PRESETS["nisq"]
    m = NoiseModel.parse("low,readout=0.05")
    assert m.readout == 0.05 and m.p2 == PRESETS["low"].p2
    assert NoiseModel.parse("p1=1e-3") == NoiseModel(p1=1e-3)
    assert NoiseModel().is_noiseless and not PRESETS["low"].is_noiseless
    for text, why in (
        ("loud", "unknown noise preset"),
        ("p1=2", "probability"),
        ("p3=0.1", "key=value"),
        ("p1=x", "not a number"),
    ):
        with pytest.raises(ValueError, match=why):
            NoiseModel.parse(text)
    with pytest.raises(ValueError, match="exceeds 2 t1"):
        NoiseModel(t1=1e-6, t2=3e-6)
    with pytest.raises(ValueError, match="fused or reference"):
        density_probs(Circuit(1), None, None, NoiseModel(), "fast")


def _aer_z(qasm: str, noise: NoiseModel, n: int) -> torch.Tensor:
    """<Z_q> of every qubit from Qiskit Aer's density-matrix simulator with the same noise."""
    from qiskit import QuantumCircuit
    from qiskit_aer import AerSimulator
    from qiskit_aer.noise import NoiseModel as AerNoise
    from qiskit_aer.noise import (
        amplitude_damping_error,
        depolarizing_error,
        pauli_error,
        phase_damping_error,
    )

    qc = QuantumCircuit.from_qasm_str(qasm.replace("measure q -> c;\n", ""))
    qc.remove_final_measurements(inplace=True)
    for q in range(n):
        qc.id(q)  # readout error, as a bit flip before the measurement
    qc.save_density_matrix()
    model = AerNoise(basis_gates=["rx", "ry", "rz", "cz", "id"])

    def relax(two: bool):
        gamma, lam = noise.damping(two)
        return amplitude_damping_error(gamma).compose(phase_damping_error(lam))

    one = depolarizing_error(noise.p1, 1).compose(relax(False))
    two = depolarizing_error(noise.p2, 2).compose(relax(True).tensor(relax(True)))
    model.add_all_qubit_quantum_error(one, ["rx", "ry", "rz"])
    model.add_all_qubit_quantum_error(two, ["cz"])
    flip = pauli_error([("X", noise.readout), ("I", 1 - noise.readout)])
    model.add_all_qubit_quantum_error(flip, ["id"])
    sim = AerSimulator(method="density_matrix", noise_model=model, fusion_enable=False)
    rho = sim.run(qc).result().data()["density_matrix"]
    probs = torch.tensor(rho.probabilities(), dtype=F64)  # qiskit: qubit 0 least significant
    idx = torch.arange(2**n)
    return torch.stack([(probs * (1 - 2 * ((idx >> q) & 1))).sum() for q in range(n)])


@pytest.mark.parametrize("kind", ["actor", "critic"])
@pytest.mark.parametrize("channel", list(CHANNELS))
def test_qiskit_aer_density_matrix_agrees(kind, channel):
    pytest.importorskip("qiskit_aer", reason="pip install -c constraints.txt -e '.[dev]'")
    noise = CHANNELS[channel]
    vqc, x, theta = _paper(kind, batch=2, seed=3)
    vqc.theta.data.copy_(theta)
    vqc.noise = noise
    ours = _z(density_probs(vqc.circuit(), x, theta, noise), 8)
    z_all = Readout("z", qubits=list(range(8))).matrix(8, F64)
    heisenberg = vqc.heisenberg().expectations(x, theta[None], z_all, key="z all")[0]
    for b in range(x.shape[0]):
        aer = _aer_z(vqc.to_qasm(x[b]), noise, 8)
        for path in (ours[b], heisenberg[b]):  # the density matrix and the Heisenberg picture
            assert (path - aer).abs().max() <= 1e-6
            assert (path - aer).abs().max() <= 1e-9  # float64 on both sides: far below 1e-6


def test_a_noisy_vqc_outputs_the_density_matrix_expectations_and_both_gradients_agree():
    from qmarl.quantum.vqc import VQC

    noise = PRESETS["nisq"]
    kw = dict(encoding="angle", n_rotations=20, seed=2, dtype=F64)
    clean = VQC(4, 4, **kw)
    noisy = VQC(4, 4, noise=noise, **kw)
    zero = VQC(4, 4, noise=NoiseModel(p1=0.0), **kw)  # rates 0: the noiseless path, same bits
    x = torch.rand(3, 4, dtype=F64)
    assert zero.noise is None and torch.equal(zero(x), clean(x))
    probs = density_probs(noisy.circuit(), x, noisy.theta.detach(), noise)
    assert torch.allclose(noisy(x), probs @ noisy.observable, atol=1e-12)
    assert not torch.allclose(noisy(x), clean(x), atol=1e-3)
    shift = VQC(4, 4, noise=noise, grad="parameter_shift", **kw)
    (g_auto,) = torch.autograd.grad(noisy(x).sum(), noisy.theta)
    (g_shift,) = torch.autograd.grad(shift(x).sum(), shift.theta)
    assert torch.allclose(g_auto, g_shift, atol=1e-10)  # the shift rule holds under the channels


def test_training_and_evaluation_run_on_a_noisy_device(tmp_path, capsys):
    import json
    from pathlib import Path

    from qmarl.cli import main

    cfg = tmp_path / "noisy.toml"
    paper = Path(__file__).parents[1] / "configs" / "paper.toml"
    cfg.write_text(
        f'extends = "{paper}"\n[model.proposed]\nnoise = "nisq,readout=0.05"\nshots = 64\n'
    )
    run = tmp_path / "run"
    argv = ["train", "--config", str(cfg), "--drive", "abstract", "--updates", "1"]
    assert main([*argv, "--episode-rounds", "2", "--out", str(run), "--quiet"]) == 0
    text = (run / "config.toml").read_text()
    assert 'noise = "nisq,readout=0.05"' in text and "shots = 64" in text
    capsys.readouterr()
    args = ["evaluate", str(run), "--episodes", "1", "--mode", "greedy", "--json"]
    assert main([*args, "--noise", "p1=0.01", "--shots", "16"]) == 0
    device = json.loads(capsys.readouterr().out)["device"]
    assert device["noise"]["p1"] == 0.01 and device["noise"]["p2"] == 0 and device["shots"] == 16
    comp2 = tmp_path / "comp2"
    base = ["train", "--scheme", "comp2", "--drive", "abstract", "--updates", "1", "--quiet"]
    assert main([*base, "--out", str(comp2)]) == 0
    assert main(["evaluate", str(comp2), "--episodes", "1", "--noise", "nisq"]) == 2
    assert "need a quantum actor" in capsys.readouterr().err


def test_training_with_noise_and_shots_is_seeded(tmp_path):
    from pathlib import Path

    from qmarl.cli import main

    cfg = tmp_path / "shots.toml"
    paper = Path(__file__).parents[1] / "configs" / "paper.toml"
    cfg.write_text(f'extends = "{paper}"\n[model.proposed]\nnoise = "p1=0.01,p2=0.02"\nshots = 8\n')
    argv = ["train", "--config", str(cfg), "--drive", "abstract", "--updates", "1"]
    argv += ["--episode-rounds", "2", "--quiet"]
    metrics = []
    for name, seed in (("a", "0"), ("b", "0"), ("c", "1")):
        assert main([*argv, "--seed", seed, "--out", str(tmp_path / name)]) == 0
        metrics.append((tmp_path / name / "metrics.csv").read_text())
    assert metrics[0] == metrics[1]  # the same seed: the same shots, the same run
    assert metrics[0] != metrics[2]

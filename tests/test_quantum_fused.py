"""The light-cone path (the whole ansatz fused into Pauli coefficients): structure, values,
gradients, limits, caching and reproducibility, against the gate-by-gate reference and Qiskit."""

import math

import pytest
import torch

from qmarl.quantum import VQC, Readout, paper_circuit
from qmarl.quantum.lightcone import MAX_ENTRIES

F64 = torch.float64


def test_paper_circuits_light_cones():
    """The counts the docs quote: <Z_q> of the actor spreads over 5 qubits; 74 terms for a qubit
    whose last-block RX moves Z, 10 for qubits 6 and 7 (no rotation there in block 3); one
    composed layer of Pauli paths per circuit."""
    actor = paper_circuit("actor").lightcone.structure.summary()
    assert actor["available"] and actor["max_support"] == 5
    assert actor["terms_per_output"] == [74] * 6 + [10, 10] and actor["terms"] == 464
    assert actor["paths_per_layer"] == [3096]
    critic = paper_circuit("critic").lightcone.structure.summary()
    assert critic["terms"] == 381 and critic["paths_per_layer"] == [3330]
    assert critic["max_support"] == 5
    # RY angle encoding leaves Y at 0: no term of the actor holds a Y
    assert all(2 not in s for _, s in paper_circuit("actor").lightcone.structure.terms)


@pytest.mark.parametrize("kind", ["actor", "critic"])
def test_light_cone_equals_qiskit_statevector(kind):
    """The exported QASM run by Qiskit's own statevector against the light cone, float64."""
    qiskit = pytest.importorskip("qiskit", reason="pip install -c constraints.txt -e '.[dev]'")
    from qiskit.quantum_info import Pauli, Statevector

    vqc = paper_circuit(kind, seed=7, dtype=F64)
    x = torch.rand(3, vqc.n_inputs, dtype=F64, generator=torch.Generator().manual_seed(3))
    ours = vqc(x).detach()
    assert vqc.resolve(3) == "lightcone"
    for b in range(3):
        qc = qiskit.qasm2.loads(vqc.to_qasm(x[b]))
        qc.remove_final_measurements()
        state = Statevector(qc)
        for col, q in enumerate(vqc.measured_qubits):
            label = ["I"] * 8
            label[7 - q] = "Z"  # qiskit: qubit 0 is the rightmost letter
            assert abs(state.expectation_value(Pauli("".join(label))).real - ours[b, col]) < 1e-12


def test_readouts_and_inputs_of_every_kind():
    """ZZ products, unencoded qubits (fewer inputs than qubits), every encoder and axis,
    against the reference, values and both gradients, float64."""
    cases = [
        VQC(
            5,
            3,
            "angle",
            n_rotations=27,
            encoding_axis="rx",
            seed=1,
            dtype=F64,
            readout=Readout("z+zz", qubits=[0, 4], pairs=[(0, 2), (1, 4)]),
        ),
        VQC(6, 7, "dense2", n_rotations=40, seed=2, dtype=F64),
        VQC(
            3,
            9,
            "dense4",
            n_rotations=20,
            seed=3,
            dtype=F64,
            readout=Readout("zz", pairs=[(0, 1), (0, 2)]),
        ),
        VQC(4, 4, "angle", n_rotations=24, encoding_axis="rz", seed=4, dtype=F64),
        VQC(10, 10, "angle", n_rotations=45, seed=5, dtype=F64),  # 3 chunks, 2 padding qubits
    ]
    for vqc in cases:
        assert vqc.lightcone.available, vqc.lightcone.structure.reason
        x = torch.rand(6, vqc.n_inputs, dtype=F64, requires_grad=True)
        theta = vqc.theta.detach()[None].clone().requires_grad_(True)
        w = torch.randn(1, 6, vqc.n_outputs, dtype=F64)
        got, ref = (vqc.expectations(x, theta, m) for m in ("lightcone", "reference"))
        assert (got - ref).abs().max() < 1e-12
        g_got = torch.autograd.grad((got * w).sum(), [theta, x])
        g_ref = torch.autograd.grad((ref * w).sum(), [theta, x])
        for a, b in zip(g_got, g_ref, strict=True):
            assert (a - b).abs().max() < 1e-12


def test_gradient_of_the_input_alone_and_of_theta_alone():
    """Frozen parameters (the input's gradient only) and data inputs (theta's only)."""
    vqc = paper_circuit("critic", seed=2, dtype=F64)
    x = torch.rand(4, 16, dtype=F64, requires_grad=True)
    vqc.theta.requires_grad_(False)
    (g_x,) = torch.autograd.grad(vqc(x).sum(), x)
    vqc.theta.requires_grad_(True)
    vqc.method = "reference"
    (r_x,) = torch.autograd.grad(vqc(x).sum(), x)
    assert (g_x - r_x).abs().max() < 1e-12
    vqc.method = "auto"
    data = x.detach()
    (g_t,) = torch.autograd.grad(vqc(data).sum(), vqc.theta)
    vqc.method = "reference"
    (r_t,) = torch.autograd.grad(vqc(data).sum(), vqc.theta)
    assert (g_t - r_t).abs().max() < 1e-12


def test_parameters_exactly_zero_or_on_the_axes():
    """Rotation entries that are exactly 0 (theta = 0, pi/2): the paths' gradients use products
    of the other factors, never a division."""
    vqc = paper_circuit("actor", dtype=F64)
    with torch.no_grad():
        vqc.theta.copy_(torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2] * 14)[:54])
    x = torch.rand(5, 8, dtype=F64)
    (g,) = torch.autograd.grad(vqc(x).sum(), vqc.theta)
    vqc.method = "reference"
    (r,) = torch.autograd.grad(vqc(x).sum(), vqc.theta)
    assert torch.isfinite(g).all() and (g - r).abs().max() < 1e-12


def test_circuits_beyond_the_limits_are_refused_by_name():
    deep = VQC(8, 8, n_rotations=120)
    assert not deep.lightcone.available
    assert str(MAX_ENTRIES) in deep.lightcone.structure.reason
    with pytest.raises(ValueError, match="method 'lightcone' does not take this circuit"):
        deep.resolve(1, "lightcone")
    probs = VQC(4, 4, n_rotations=12, readout=Readout("probs", n_outputs=16))
    assert not probs.lightcone.available and probs.resolve(1) == "adjoint"
    assert "probability readout" in probs.lightcone.structure.reason


def test_same_inputs_same_bits_cached_or_rebuilt_with_or_without_grad():
    """Results are a pure function of the parameters and inputs: a cached plan, a rebuilt one,
    a fresh module, autograd on or off, inference mode, give the same bits."""
    x = torch.rand(33, 8, generator=torch.Generator().manual_seed(0))
    first = paper_circuit("actor", seed=3)
    a = first(x)
    b = first(x)
    with torch.no_grad():
        c = first(x)
    with torch.inference_mode():
        d = first(x)
    e = paper_circuit("actor", seed=3)(x)
    for other in (b, c, d, e):
        assert torch.equal(a.detach(), other.detach())
    assert first.lightcone.plans_built == 1
    g1 = torch.autograd.grad(first(x).square().sum(), first.theta)[0]
    fresh = paper_circuit("actor", seed=3)
    assert torch.equal(g1, torch.autograd.grad(fresh(x).square().sum(), fresh.theta)[0])


def test_probabilities_and_shots_still_come_from_the_state():
    """The light cone outputs the readout only; probabilities (and finite shots, which sample
    them) come from the Schrödinger picture and agree with the reference."""
    vqc = paper_circuit("actor", seed=1, dtype=F64)
    x = torch.rand(3, 8, dtype=F64)
    theta = vqc.theta.detach()[None]
    assert torch.allclose(vqc.probs(x, theta), vqc.probs(x, theta, "reference"), atol=1e-12)
    exact = vqc(x).detach()
    assert torch.allclose(vqc.probs(x, theta)[0] @ vqc.observable, exact, atol=1e-12)

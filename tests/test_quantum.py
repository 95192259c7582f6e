"""The state-vector simulator against closed forms, known states and its own reference path."""

import cmath
import math
import re

import pytest
import torch

from qmarl.quantum import VQC, Circuit, Encoding, Op, Readout, paper_circuit
from qmarl.quantum.circuit import GATE_TABLE
from qmarl.quantum.statevector import zero_state

C128 = torch.complex128


def _unitary_error(u: torch.Tensor) -> float:
    eye = torch.eye(u.shape[-1], dtype=u.dtype)
    return (u @ u.conj().transpose(-1, -2) - eye).abs().max().item()


@pytest.mark.parametrize("gate", GATE_TABLE, ids=lambda g: g.name)
def test_every_gate_of_the_table_is_unitary(gate):
    t = torch.linspace(-7, 7, 11, dtype=torch.float64)
    op = Op(
        gate.name,
        tuple(range(gate.arity)),
        matrix=torch.linalg.qr(
            torch.randn(2, 2, dtype=C128, generator=torch.Generator().manual_seed(0))
        )[0],
    )
    u = gate.unitary(op, t if gate.takes_angle else None, torch.float64, None)
    assert u.shape[-2:] == (2**gate.arity, 2**gate.arity) and _unitary_error(u) < 1e-12


def test_bell_and_ghz_states():
    bell = Circuit(2).add("h", 0).add("cnot", 0, 1).state(dtype=torch.float64)[0]
    assert torch.allclose(bell, torch.tensor([1, 0, 0, 1], dtype=C128) / math.sqrt(2))
    ghz = Circuit(3).add("h", 0).add("cnot", 0, 1).add("cnot", 1, 2).state(dtype=torch.float64)[0]
    expected = torch.zeros(8, dtype=C128)
    expected[0] = expected[7] = 1 / math.sqrt(2)
    assert torch.allclose(ghz, expected)


def test_controlled_rotations_and_general_unitary():
    # CRX(pi) maps |10> to -i|11>; with the control at |0> nothing happens.
    c = Circuit(2).add("x", 0).add("crx", 0, 1, param=math.pi)
    assert torch.allclose(c.state(dtype=torch.float64)[0], torch.tensor([0, 0, 0, -1j], dtype=C128))
    idle = Circuit(2).add("cry", 0, 1, param=1.0).add("crz", 0, 1, param=2.0)
    assert torch.allclose(
        idle.state(dtype=torch.float64)[0], torch.tensor([1, 0, 0, 0], dtype=C128)
    )
    u = torch.linalg.qr(torch.randn(2, 2, dtype=C128))[0]
    psi = Circuit(1).unitary(u, 0).state(dtype=torch.float64)[0]
    assert torch.allclose(psi, u[:, 0])
    s_then_s = Circuit(1).add("h", 0).add("s", 0).add("s", 0).state(dtype=torch.float64)[0]
    z_after_h = Circuit(1).add("h", 0).add("z", 0).state(dtype=torch.float64)[0]
    assert torch.allclose(s_then_s, z_after_h)
    t4 = Circuit(1).add("h", 0).add("t", 0).add("t", 0).state(dtype=torch.float64)[0]
    assert torch.allclose(t4, Circuit(1).add("h", 0).add("s", 0).state(dtype=torch.float64)[0])


def test_closed_forms_of_the_encoders():
    t = torch.linspace(0, 1, 9, dtype=torch.float64)[:, None]
    angle = VQC(1, 1, "angle", depth=1, dtype=torch.float64)
    probs = angle.probs(t, torch.zeros(1, 3, dtype=torch.float64))[0]
    assert torch.allclose(probs[:, 0] - probs[:, 1], torch.cos(math.pi * t[:, 0]))  # <Z>=cos(pi x)
    ab = torch.rand(16, 2, dtype=torch.float64)
    dense = VQC(1, 2, "dense2", depth=1, dtype=torch.float64)
    p = dense.probs(ab, torch.zeros(1, 3, dtype=torch.float64))[0]
    expected = torch.cos(math.pi * ab[:, 0]) * torch.cos(math.pi * ab[:, 1])  # RX(a) then RY(b)
    assert torch.allclose(p[:, 0] - p[:, 1], expected)


def test_encoders_reject_too_many_inputs_and_pad_with_zero():
    with pytest.raises(ValueError, match="9 inputs .* 8 qubits .*8 slots"):
        Encoding("angle", 8).check(9)
    with pytest.raises(ValueError, match="17 inputs"):
        VQC(8, 17, "dense2")
    enc = Encoding("dense4", 3).qubit_states(torch.rand(5, 4, dtype=torch.float64))
    assert torch.allclose(enc[:, 1:, 0].abs(), torch.ones(5, 2, dtype=torch.float64))  # still |0>


def _random_vqc(n, rng, dtype):
    enc = ["angle", "dense2", "dense4"][int(rng.integers(3))]
    n_inputs = int(rng.integers(1, n * {"angle": 1, "dense2": 2, "dense4": 4}[enc] + 1))
    pairs = [(0, n - 1)] if n > 1 else []
    readout = Readout("z+zz", qubits=list(range(n)), pairs=pairs)
    axis = ["rx", "ry", "rz"][int(rng.integers(3))]
    return VQC(
        n,
        n_inputs,
        enc,
        n_rotations=int(rng.integers(1, 7 * n)),
        readout=readout,
        encoding_axis=axis,
        seed=int(rng.integers(1000)),
        dtype=dtype,
    )


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
@pytest.mark.parametrize("batch", [1, 7, 32, 256])
def test_fast_paths_equal_gate_by_gate_reference(dtype, tol, batch):
    """Every fast path against the gate-by-gate reference of the same precision; the light
    cone in float32 against the complex128 reference instead, because it is the more accurate
    of the two float32 paths (a few hundred real products per output against 2^n complex64
    amplitudes through every gate: at 10 qubits the complex64 reference itself is ~1.2e-6 off
    the complex128 one, the light cone ~1.5e-7)."""
    import copy

    import numpy as np

    rng = np.random.default_rng(batch)
    for n in range(1, 11):
        vqc = _random_vqc(n, rng, dtype)
        x = torch.rand(batch, vqc.n_inputs, dtype=dtype, generator=torch.Generator().manual_seed(n))
        theta = torch.stack([vqc.theta.detach(), vqc.theta.detach() * -0.7])
        ref = vqc.expectations(x, theta, "reference")
        for method in ("adjoint", "layered", "fused"):
            fast = vqc.expectations(x, theta, method)
            assert (fast - ref).abs().max().item() < tol, (n, method)
        if dtype == torch.float32:
            v64 = copy.deepcopy(vqc).double()
            ref = v64.expectations(x.double(), theta.double(), "reference")
        for method in ("lightcone", "auto") if vqc.lightcone.available else ("auto",):
            fast = vqc.expectations(x, theta, method).to(ref.dtype)
            assert (fast - ref).abs().max().item() < tol, (n, method)


def _values_and_grads(vqc, x, theta, weights, method):
    """Outputs and the gradients of ``sum(weights * outputs)`` for theta (S, P) and x."""
    theta = theta.clone().requires_grad_(True)
    x = x.clone().requires_grad_(True)
    out = vqc.expectations(x, theta, method)
    g_theta, g_x = torch.autograd.grad((out * weights).sum(), [theta, x])
    return out.detach(), g_theta, g_x


@pytest.mark.parametrize("method", ["adjoint", "lightcone"])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
@pytest.mark.parametrize("batch", [1, 7, 32, 256])
def test_hand_written_backwards_equal_reference(method, dtype, tol, batch):
    """The hand-written backwards (the adjoint sweep; the light cone's paths) against autograd
    through the gate-by-gate reference.

    Random circuits of 1-10 qubits with every encoder and readout (theta a batch of 2 parameter
    sets, the input differentiated too); the loss is a weighted mean so gradients are O(1).
    Where the reference's autograd is slow (batch * 2**n > 2**13) the autograd of the
    ``layered`` path stands in for it: a second, independent implementation whose values match
    the reference in the test above. Circuits whose light cone is too large for the light-cone
    path are skipped by it (most of these shallow ones are not).
    """
    import copy

    import numpy as np

    rng = np.random.default_rng(100 + batch)
    taken = 0
    for n in range(1, 11):
        vqc = _random_vqc(n, rng, dtype)
        if method == "lightcone" and not vqc.lightcone.available:
            continue
        taken += 1
        g = torch.Generator().manual_seed(n)
        x = torch.rand(batch, vqc.n_inputs, dtype=dtype, generator=g)
        theta = torch.stack([vqc.theta.detach(), vqc.theta.detach() * -0.7])
        weights = torch.randn(2, batch, vqc.n_outputs, dtype=dtype, generator=g)
        weights /= batch * vqc.n_outputs
        ref_method = "reference" if batch * 2**n <= 2**13 else "layered"
        if method == "lightcone" and dtype == torch.float32:  # the more accurate float32 path:
            v64 = copy.deepcopy(vqc).double()  # against the float64 reference (see above)
            ref = _values_and_grads(v64, x.double(), theta.double(), weights.double(), ref_method)
        else:
            ref = _values_and_grads(vqc, x, theta, weights, ref_method)
        fast = _values_and_grads(vqc, x, theta, weights, method)
        names = ("value", "d/dtheta", "d/dx")
        for name, a, b in zip(names, fast, ref, strict=True):
            assert (a.to(b.dtype) - b).abs().max().item() < tol, (n, name, ref_method)
        if dtype == torch.float32:  # and against the float64 truth
            v64 = copy.deepcopy(vqc).double()
            truth = _values_and_grads(v64, x.double(), theta.double(), weights.double(), "layered")
            for name, a, b in zip(names[1:], fast[1:], truth[1:], strict=True):
                assert (a.double() - b).abs().max().item() < tol, (n, name, "float64")
    assert taken >= 6, taken


@pytest.mark.parametrize("method", ["auto", "adjoint"])
@pytest.mark.parametrize("kind", ["actor", "critic"])
@pytest.mark.parametrize("batch", [1, 7, 32, 256])
def test_paper_circuits_fast_paths_equal_reference(kind, batch, method):
    """Both paper circuits through ``forward`` (what the networks call; ``auto`` is the light
    cone) against the float64 gate-by-gate reference: to 1e-12 in float64 and 1e-6 in float32,
    values and gradients."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(batch, 16 if kind == "critic" else 8, dtype=torch.float64, generator=g)
    ref = None
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
        vqc = paper_circuit(kind, seed=4, dtype=dtype)
        w = torch.ones(batch, vqc.n_outputs, dtype=dtype) / (batch * vqc.n_outputs)
        if ref is None:
            vqc.method = "reference"
            out = vqc(x)
            ref = (out.detach(), torch.autograd.grad((out * w).sum(), vqc.theta)[0])
        vqc.method = method
        assert vqc.resolve(batch) == ("lightcone" if method == "auto" else method)
        out = vqc(x.to(dtype))
        fast = (out.detach(), torch.autograd.grad((out * w).sum(), vqc.theta)[0])
        for a, b in zip(fast, ref, strict=True):
            assert (a.double() - b).abs().max().item() < tol, dtype


@pytest.mark.parametrize("method", ["lightcone", "adjoint"])
def test_plan_cache_follows_every_parameter_change(method):
    """The cached theta-dependent part is reused while theta is unchanged and never stale."""
    vqc = paper_circuit("actor", seed=2, dtype=torch.float64, method=method)
    x = torch.rand(5, 8, dtype=torch.float64)
    engine = vqc.lightcone if method == "lightcone" else vqc.engine

    def check():  # the cached path against a fresh gate-by-gate evaluation
        ref = vqc.expectations(x, vqc.theta.detach()[None], "reference")[0]
        assert (vqc(x) - ref).abs().max().item() < 1e-12

    check()
    built = engine.plans_built
    with torch.no_grad():
        for _ in range(3):
            vqc(x)
    assert engine.plans_built == built  # unchanged parameters: no rebuild
    optimisers = [
        torch.optim.Adam([vqc.theta], lr=0.05),
        torch.optim.Adam([vqc.theta], lr=0.05, foreach=False),
        torch.optim.SGD([vqc.theta], lr=0.1, momentum=0.9),
        torch.optim.AdamW([vqc.theta], lr=0.05, fused=True),
    ]
    for opt in optimisers:
        for _ in range(2):
            opt.zero_grad()
            vqc(x).sum().backward()
            opt.step()
            check()
    before = engine.plans_built
    state = {k: v * 0.5 for k, v in vqc.state_dict().items()}
    vqc.load_state_dict(state)
    check()
    vqc.theta.data[3] += 0.25  # a write the autograd version counter does not see
    check()
    assert engine.plans_built == before + 2


def test_plan_made_under_inference_mode_serves_training():
    """A server's inference-mode forward fills the cache; training then differentiates it."""
    vqc = paper_circuit("critic", seed=6, dtype=torch.float64)
    x = torch.rand(3, 16, dtype=torch.float64)
    with torch.inference_mode():
        first = vqc(x)
    x.requires_grad_(True)
    out = vqc(x)
    g_theta, g_x = torch.autograd.grad(out.sum(), [vqc.theta, x])
    vqc.method = "layered"
    r_theta, r_x = torch.autograd.grad(vqc(x).sum(), [vqc.theta, x])
    assert torch.allclose(first, out.detach(), atol=1e-13)
    assert (g_theta - r_theta).abs().max() < 1e-12 and (g_x - r_x).abs().max() < 1e-12


@pytest.mark.parametrize("method", ["lightcone", "adjoint"])
def test_hand_written_gradients_equal_parameter_shift(method):
    """The analytic gradients of the paper's critic: the light cone's or the adjoint sweep's
    backward, and the parameter shift (the shifted circuits through the same method)."""
    vqc = paper_circuit("critic", seed=5, dtype=torch.float64, method=method)
    x = torch.rand(9, 16, dtype=torch.float64)
    (g_adj,) = torch.autograd.grad(vqc(x).square().sum(), vqc.theta)
    vqc.grad = "parameter_shift"
    (g_ps,) = torch.autograd.grad(vqc(x).square().sum(), vqc.theta)
    assert (g_adj - g_ps).abs().max().item() < 1e-12


def test_auto_uses_the_light_cone_then_the_adjoint_path_up_to_its_qubit_limit():
    """Shallow circuits (the paper's) take the light cone at every batch size; circuits whose
    light cone is too large the adjoint path up to 12 qubits, then the layered one."""
    assert paper_circuit("actor").resolve(1) == "lightcone"
    assert paper_circuit("critic").resolve(4096) == "lightcone"
    deep = VQC(8, 8, n_rotations=120)
    assert not deep.lightcone.available and deep.resolve(1) == "adjoint"
    assert VQC(13, 13, n_rotations=3).resolve(1) == "lightcone"
    few = VQC(4, 8, "dense2", n_rotations=36)  # 444 terms against 16 amplitudes: slower
    assert few.lightcone.available and few.resolve(4096) == "adjoint"
    assert VQC(13, 13, n_rotations=13 * 12).resolve(1) == "layered"
    assert VQC(8, 8, method="fused").resolve(1) == "fused"


def test_sixteen_qubits_match_reference():
    vqc = VQC(16, 16, "angle", n_rotations=40, dtype=torch.float64)
    x = torch.rand(2, 16, dtype=torch.float64)
    ref = vqc.expectations(x, vqc.theta.detach()[None], "reference")
    assert (vqc.expectations(x, vqc.theta.detach()[None], "layered") - ref).abs().max() < 1e-12


def test_batched_equals_per_sample_loop():
    vqc = paper_circuit("critic", dtype=torch.float64)
    x = torch.rand(9, 16, dtype=torch.float64)
    batched = vqc(x)
    loop = torch.cat([vqc(x[i : i + 1]) for i in range(9)])
    assert torch.allclose(batched, loop, atol=1e-13)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
@pytest.mark.parametrize("kind", ["actor", "critic"])
def test_parameter_shift_equals_autograd(kind, dtype, tol):
    vqc = paper_circuit(kind, seed=3, dtype=dtype)
    x = torch.rand(6, vqc.n_inputs, dtype=dtype, generator=torch.Generator().manual_seed(0))
    weights = torch.randn(6, vqc.n_outputs, dtype=dtype)
    (g_ad,) = torch.autograd.grad((vqc(x) * weights).sum(), vqc.theta)
    vqc.grad = "parameter_shift"
    (g_ps,) = torch.autograd.grad((vqc(x) * weights).sum(), vqc.theta)
    assert (g_ad - g_ps).abs().max().item() < tol


def test_finite_shots_converge_within_four_standard_errors():
    vqc = paper_circuit("actor", seed=1, dtype=torch.float64)
    x = torch.rand(4, 8, dtype=torch.float64)
    exact = vqc(x).detach()
    vqc.shots = 4000
    est = vqc(x).detach()
    se = torch.sqrt((1 - exact**2) / 4000)
    assert ((est - exact).abs() <= 4 * se + 1e-12).all()
    assert not torch.equal(est, exact)


def test_readouts_on_known_states():
    bell = Circuit(2).add("h", 0).add("cnot", 0, 1).state(dtype=torch.float64)
    probs = bell.abs() ** 2
    zz = Readout("zz", pairs=[(0, 1)]).matrix(2, torch.float64)
    z = Readout("z", qubits=[0, 1]).matrix(2, torch.float64)
    assert torch.allclose(probs @ zz, torch.ones(1, 1, dtype=torch.float64))
    assert torch.allclose(probs @ z, torch.zeros(1, 2, dtype=torch.float64), atol=1e-15)
    p = Readout("probs", n_outputs=4).matrix(2, torch.float64)
    assert torch.allclose(probs @ p, torch.tensor([[0.5, 0, 0, 0.5]], dtype=torch.float64))


def test_paper_circuits_shape_and_deterministic_init():
    actor, critic = paper_circuit("actor"), paper_circuit("critic")
    assert (actor.n_inputs, actor.n_outputs, actor.n_params) == (8, 8, 54)
    assert (critic.n_inputs, critic.n_outputs, critic.n_params) == (16, 1, 54)
    assert actor.measured_qubits == list(range(8)) and critic.measured_qubits == [0]
    assert torch.equal(paper_circuit("actor", seed=5).theta, paper_circuit("actor", seed=5).theta)
    assert not torch.equal(paper_circuit("actor", seed=5).theta, actor.theta)
    s = actor.summary()
    assert s["qubits"] == 8 and s["trainable_parameters"] == 54
    assert s["gate_counts"]["cz"] == 16 and s["gate_counts"]["ry"] == 8 + 16
    out = actor(torch.rand(3, 8))
    assert out.shape == (3, 8) and (out.abs() <= 1 + 1e-6).all()


_QASM_GATE = re.compile(r"^(\w+)(?:\(([^)]*)\))? (q\[\d+\](?:,q\[\d+\])*);$")


def _qelib1(name: str, args: list[float]) -> torch.Tensor:
    """The matrix of a qelib1.inc gate, written from the OpenQASM 2.0 definitions (independent
    of qmarl's gate table): u3, its controlled cu3, crz, cx, cz and the one-qubit gates."""

    def u3(t, p, lam):
        c, s = math.cos(t / 2), math.sin(t / 2)
        e = cmath.exp
        return [[c, -e(1j * lam) * s], [e(1j * p) * s, e(1j * (p + lam)) * c]]

    def ctrl(m):
        return [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, *m[0]], [0, 0, *m[1]]]

    r = 1 / math.sqrt(2)
    table = {
        "h": lambda: [[r, r], [r, -r]],
        "x": lambda: [[0, 1], [1, 0]],
        "y": lambda: [[0, -1j], [1j, 0]],
        "z": lambda: [[1, 0], [0, -1]],
        "s": lambda: [[1, 0], [0, 1j]],
        "t": lambda: [[1, 0], [0, cmath.exp(1j * math.pi / 4)]],
        "rx": lambda a: u3(a, -math.pi / 2, math.pi / 2),
        "ry": lambda a: u3(a, 0, 0),
        "rz": lambda a: [[cmath.exp(-0.5j * a), 0], [0, cmath.exp(0.5j * a)]],
        "u3": u3,
        "cu3": lambda t, p, lam: ctrl(u3(t, p, lam)),
        "crz": lambda a: ctrl([[cmath.exp(-0.5j * a), 0], [0, cmath.exp(0.5j * a)]]),
        "cx": lambda: ctrl([[0, 1], [1, 0]]),
        "cz": lambda: ctrl([[1, 0], [0, -1]]),
    }
    if name not in table:
        raise AssertionError(f"unexpected gate {name}")
    return torch.tensor(table[name](*args), dtype=C128)


def _simulate_qasm(text: str) -> torch.Tensor:
    """A small independent OpenQASM 2.0 reader for the gates our export uses (dense matrices
    on the whole register; global phases of u3 compared up to a phase by the callers)."""
    lines = [ln.strip() for ln in text.strip().splitlines()]
    assert lines[0] == "OPENQASM 2.0;" and lines[1] == 'include "qelib1.inc";'
    n = int(re.match(r"qreg q\[(\d+)\];", lines[2]).group(1))
    psi = zero_state(n, 1, torch.float64)[0]
    for ln in lines[4:]:
        if ln.startswith("measure"):
            continue
        name, args, wires = _QASM_GATE.match(ln).groups()
        qs = [int(w) for w in re.findall(r"\d+", wires)]
        m = _qelib1(name, [float(a) for a in args.split(",")] if args else [])
        rest = [q for q in range(n) if q not in qs]
        t = psi.reshape([2] * n).permute(*qs, *rest).reshape(2 ** len(qs), -1)
        t = (m @ t).reshape([2] * n).permute(*torch.argsort(torch.tensor(qs + rest)).tolist())
        psi = t.reshape(-1)
    return psi[None]


@pytest.mark.parametrize("gate", GATE_TABLE, ids=lambda g: g.name)
def test_every_gate_of_the_table_simulates_and_exports_like_qelib1(gate):
    """Each row on wires (2,) or (2, 0) after a layer that makes the state generic: the
    simulator's state equals the independent reader's state of the exported QASM."""
    c = Circuit(3).add("ry", 0, param=0.4).add("ry", 1, param=1.1).add("rx", 2, param=2.3)
    c.add("crz", 0, 1, param=0.9)
    wires = (2,) if gate.arity == 1 else (2, 0)
    u = torch.linalg.qr(torch.randn(2, 2, dtype=C128, generator=torch.Generator().manual_seed(1)))[
        0
    ]
    c.add(gate.name, *wires, param=0.77 if gate.takes_angle else None, matrix=u)
    psi = c.state(dtype=torch.float64)
    back = _simulate_qasm(c.to_qasm())
    phase = (back.conj() * psi).sum() / (back.abs() ** 2).sum()  # u3 is U up to a global phase
    assert abs(abs(phase) - 1) < 1e-12 and torch.allclose(back * phase, psi, atol=1e-12)
    if gate.name != "unitary":
        assert torch.allclose(back, psi, atol=1e-12)


def test_unknown_gates_and_wrong_arity_are_refused():
    with pytest.raises(ValueError, match="unknown gate 'swap'"):
        Circuit(2).add("swap", 0, 1)
    with pytest.raises(ValueError, match="gate cz acts on 2 qubit"):
        Circuit(2).add("cz", 0)


def test_qasm_export_parses_back_to_the_same_state():
    actor = paper_circuit("actor", seed=2, dtype=torch.float64)
    x = torch.rand(8, dtype=torch.float64)
    qasm = actor.to_qasm(x)
    assert qasm.count("cz ") == 16 and "qreg q[8];" in qasm
    psi = _simulate_qasm(qasm)
    ref = actor.circuit().state(x[None], actor.theta.detach())
    assert torch.allclose(psi, ref, atol=1e-12)


def test_two_qubit_qasm_matches_hand_written():
    c = (
        Circuit(2)
        .add("ry", 0, param=("x", 0, 1.0))
        .add("rx", 1, param=("theta", 0))
        .add("cz", 0, 1)
    )
    text = c.to_qasm(torch.tensor([0.5]), torch.tensor([0.25]))
    assert text == (
        'OPENQASM 2.0;\ninclude "qelib1.inc";\nqreg q[2];\ncreg c[2];\n'
        "ry(0.5) q[0];\nrx(0.25) q[1];\ncz q[0],q[1];\nmeasure q -> c;\n"
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    vqc = paper_circuit("actor", dtype=torch.float64)
    x = torch.rand(32, 8, dtype=torch.float64)
    cpu = vqc(x)
    (g_cpu,) = torch.autograd.grad(cpu.sum(), vqc.theta)
    gpu = vqc.to("cuda")(x.cuda())
    (g_gpu,) = torch.autograd.grad(gpu.sum(), vqc.theta)
    assert gpu.device.type == "cuda" and vqc.resolve(32) == "lightcone"
    assert torch.allclose(cpu, gpu.cpu(), atol=1e-12)
    assert torch.allclose(g_cpu, g_gpu.cpu(), atol=1e-12)


def test_circuit_cli_prints_summary_and_writes_qasm(tmp_path):
    import json
    import subprocess
    import sys

    qasm = tmp_path / "critic.qasm"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "qmarl",
            "circuit",
            "--kind",
            "critic",
            "--json",
            "--qasm",
            str(qasm),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert (
        out["qubits"] == 8 and out["trainable_parameters"] == 54 and len(out["expectations"]) == 1
    )
    assert qasm.read_text().startswith("OPENQASM 2.0;") and qasm.read_text().count("cz ") == 16
    bad = subprocess.run(
        [sys.executable, "-m", "qmarl", "circuit", "--input", "1,2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "takes 8 inputs, got 2" in bad.stderr

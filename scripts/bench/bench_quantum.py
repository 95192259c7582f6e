"""Benchmark the paper's actor and critic circuits: samples/second, forward and forward+backward.

Paths: our gate-by-gate ``reference``, ``layered`` and ``fused`` (autograd through the
simulator), ``adjoint`` (the layered forward as one autograd node with a hand-written adjoint
backward), ``auto`` (what a VQC uses by default: for these circuits the ``lightcone`` path, the
ansatz fused into Pauli coefficients in the Heisenberg picture and met by the batch in one
GEMM), plus -- when installed, never a dependency -- PennyLane ``default.qubit`` (torch
interface, backprop, parameter broadcasting) and TensorCircuit-NG (JAX backend, jit, timed
after warm-up).

Every forward+backward of ours is preceded by an in-place parameter update (what a training
step does), so the plan cache misses on every call; forwards run with unchanged parameters (what
a policy server does between updates). Timing windows of all paths are interleaved round-robin
for each batch, so a noisy machine slows every path alike; the table quotes medians.

The learner's step is timed too: a forward+backward of actor and critic together on one
update's batch (``--learner-batch``, 360 = T x N x K decisions), for ``adjoint`` and ``auto``.

    python scripts/bench/bench_quantum.py [--threads 2] [--batches 1,8,32,256,1024,4096] [--repeats 7]
    python scripts/bench/bench_quantum.py --peers-python /path/to/venv/bin/python   # peers live there
    python scripts/bench/bench_quantum.py --profile   # torch operator counts and per-operator cost
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from qmarl.quantum import paper_circuit

OURS = ("reference", "layered", "fused", "adjoint", "lightcone", "auto")
PEERS = ("pennylane", "tensorcircuit")
DEFAULT_PATHS = ("layered", "fused", "adjoint", "auto", *PEERS)
FLOORS = {"pennylane": (50.0, 32), "tensorcircuit": (3.0, 256)}  # ratio, from this batch up


def window(fn, min_time: float) -> float:
    """Seconds per call over one timing window of at least ``min_time``."""
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_time:
            return elapsed / calls


def interleaved(fns: dict, repeats: int, min_time: float, budget: float) -> dict[str, float]:
    """Median seconds per call of each function, windows taken round-robin.

    A function whose windows already used ``budget`` seconds stops after 3 samples.
    """
    for fn in fns.values():
        fn()  # warm-up (compilation, caches)
    samples: dict[str, list[float]] = {k: [] for k in fns}
    spent = dict.fromkeys(fns, 0.0)
    for r in range(repeats):
        for name, fn in fns.items():
            if r >= 3 and spent[name] > budget:
                continue
            t0 = time.perf_counter()
            samples[name].append(window(fn, min_time))
            spent[name] += time.perf_counter() - t0
    return {k: statistics.median(v) for k, v in samples.items()}


def ours(kind: str, method: str):
    vqc = paper_circuit(kind)
    vqc.method = method
    step = [1e-3]

    def make(batch: int):
        x = torch.rand(batch, vqc.n_inputs)

        def fwd():
            with torch.no_grad():
                vqc(x)

        def fwd_bwd():
            with torch.no_grad():  # an optimiser step: new parameter values every call
                vqc.theta.add_(step[0])
                step[0] = -step[0]
            vqc.theta.grad = None
            vqc(x).sum().backward()

        return fwd, fwd_bwd

    return make


def pennylane(kind: str):
    import pennylane as qml

    vqc = paper_circuit(kind)
    n = vqc.n_qubits
    dev = qml.device("default.qubit", wires=n)
    ops = vqc.circuit().ops
    wires_out = vqc.measured_qubits

    @qml.qnode(dev, interface="torch", diff_method="backprop")
    def circuit(x, theta):
        for op in ops:
            if op.name == "cz":
                qml.CZ(wires=list(op.wires))
                continue
            kind_, idx = op.param[0], op.param[1]
            angle = x[:, idx] * op.param[2] if kind_ == "x" else theta[idx]
            getattr(qml, op.name.upper())(angle, wires=op.wires[0])
        return [qml.expval(qml.PauliZ(q)) for q in wires_out]

    theta = vqc.theta.detach().clone().requires_grad_(True)

    def make(batch: int):
        x = torch.rand(batch, vqc.n_inputs)

        def fwd():
            with torch.no_grad():
                circuit(x, theta)

        def fwd_bwd():
            theta.grad = None
            torch.stack(circuit(x, theta)).sum().backward()

        return fwd, fwd_bwd

    return make


def tensorcircuit(kind: str):
    import jax
    import jax.numpy as jnp
    import tensorcircuit as tc

    tc.set_backend("jax")
    vqc = paper_circuit(kind)
    n, ops, wires_out = vqc.n_qubits, vqc.circuit().ops, vqc.measured_qubits

    def expect(x, theta):
        c = tc.Circuit(n)
        for op in ops:
            if op.name == "cz":
                c.cz(*op.wires)
                continue
            angle = x[op.param[1]] * op.param[2] if op.param[0] == "x" else theta[op.param[1]]
            getattr(c, op.name)(op.wires[0], theta=angle)
        return jnp.stack([c.expectation_ps(z=[q]).real for q in wires_out])

    batched = jax.vmap(expect, in_axes=(0, None))
    fwd_j = jax.jit(batched)
    grad_j = jax.jit(jax.value_and_grad(lambda x, t: batched(x, t).sum(), argnums=1))
    theta = jnp.asarray(vqc.theta.detach().numpy())

    def make(batch: int):
        x = jnp.asarray(torch.rand(batch, vqc.n_inputs).numpy())
        fwd_j(x, theta).block_until_ready()  # compile for this shape before timing
        grad_j(x, theta)[1].block_until_ready()
        return (
            lambda: fwd_j(x, theta).block_until_ready(),
            lambda: grad_j(x, theta)[1].block_until_ready(),
        )

    return make


def profile(kinds: list[str], batches: list[int]) -> None:
    """Torch operator calls per call of ``auto`` and ``layered`` and the cost of one operator."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.calls = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.calls += 1
            return func(*args, **(kwargs or {}))

    a = torch.zeros(4)
    per_op = min(window(lambda: torch.add(a, 1.0), 0.05) for _ in range(7))
    print(f"\none small torch operator (torch.add on 4 floats): {1e6 * per_op:.2f} us")
    print("| circuit | path | batch | aten calls fwd (no grad) | aten calls fwd+bwd (new theta) |")
    print("|---|---|---|---|---|")
    for kind in kinds:
        for method in ("layered", "adjoint", "auto"):
            for b in batches:
                fwd, fwd_bwd = ours(kind, method)(b)
                fwd(), fwd_bwd()
                counts = []
                for fn in (fwd, fwd_bwd):
                    c = Count()
                    with c:
                        fn()
                    counts.append(c.calls)
                print(f"| {kind} | {method} | {b} | {counts[0]} | {counts[1]} |")


def reexec_with_peers(python: str) -> None:
    """Run this script under ``python`` (a venv with the peers), this repository importable."""
    argv, skip = [], False
    for a in sys.argv[1:]:
        if skip or a.startswith("--peers-python"):
            skip = a == "--peers-python"
            continue
        argv.append(a)
    root = str(Path(__file__).resolve().parents[2])  # the repository
    path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONPATH=path, QMARL_BENCH_REEXEC="1")
    os.execve(python, [python, __file__, *argv], env)


def latency_b1(kind: str, repeats: int) -> tuple[float, float]:
    """Forward latency (s) of ``auto`` at batch 1: parameters unchanged, and just updated."""
    vqc = paper_circuit(kind)
    x = torch.rand(1, vqc.n_inputs)
    step = [1e-3]

    def cached():
        with torch.no_grad():
            vqc(x)

    def updated():
        with torch.no_grad():
            vqc.theta.add_(step[0])
            step[0] = -step[0]
            vqc(x)

    t = interleaved({"cached": cached, "updated": updated}, repeats, 0.05, 10.0)
    return t["cached"], t["updated"]


def learner_step(batch: int, repeats: int, min_time: float) -> dict[str, float]:
    """Seconds per forward+backward of the paper's actor and critic together at ``batch`` (an
    update's minibatch), parameters updated before each, for ``adjoint`` and ``auto``."""
    fns = {}
    for method in ("adjoint", "auto"):
        actor, critic = paper_circuit("actor", seed=0), paper_circuit("critic", seed=1)
        actor.method = critic.method = method
        obs, state = torch.rand(batch, actor.n_inputs), torch.rand(batch, critic.n_inputs)
        step = [1e-3]

        def fwd_bwd(actor=actor, critic=critic, obs=obs, state=state, step=step):
            with torch.no_grad():
                actor.theta.add_(step[0])
                critic.theta.add_(step[0])
                step[0] = -step[0]
            actor.theta.grad = critic.theta.grad = None
            logits = 3.0 * actor(obs)
            loss = (
                torch.log_softmax(logits, -1)[:, 0].mean() + (35.0 * critic(state)).square().mean()
            )
            loss.backward()

        fns[method] = fwd_bwd
    return interleaved(fns, repeats, min_time, 20.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", default="1,8,32,256,1024,4096")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--min-time", type=float, default=0.05, help="seconds per timing window")
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per path and cell")
    ap.add_argument("--kinds", default="actor,critic")
    ap.add_argument("--paths", default=",".join(DEFAULT_PATHS))
    ap.add_argument("--learner-batch", type=int, default=360, help="0: skip the learner's step")
    ap.add_argument("--peers-python", help="interpreter of a venv that has the peers installed")
    ap.add_argument("--profile", action="store_true", help="operator counts instead of timings")
    args = ap.parse_args()
    kinds, batches = args.kinds.split(","), [int(b) for b in args.batches.split(",")]
    missing = [
        p
        for p, mod in zip(PEERS, ("pennylane", "tensorcircuit"), strict=True)
        if importlib.util.find_spec(mod) is None
    ]
    if args.peers_python and missing and not os.environ.get("QMARL_BENCH_REEXEC"):
        reexec_with_peers(args.peers_python)
    torch.set_num_threads(args.threads)
    if args.threads == 1:  # the same for JAX (read when it is first imported)
        flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()
    if args.profile:
        profile(kinds, batches)
        return
    factories = {m: (lambda k, m=m: ours(k, m)) for m in OURS}
    factories.update(pennylane=pennylane, tensorcircuit=tensorcircuit)
    paths = args.paths.split(",")
    for name in paths:
        if name in missing:
            print(f"{name}: not installed (pass --peers-python, see the docstring)")
    paths = [p for p in paths if p not in missing]
    load = "/".join(f"{v:.1f}" for v in os.getloadavg())
    print(
        f"torch {torch.__version__}, {args.threads} threads, median of {args.repeats} windows, "
        f"load average {load} on {os.cpu_count()} CPUs at the start"
    )
    for kind in kinds:
        makers = {name: factories[name](kind) for name in paths}
        fwd, fb = {p: {} for p in paths}, {p: {} for p in paths}
        for b in batches:
            fns = {p: makers[p](b) for p in paths}
            tf = interleaved(
                {p: f[0] for p, f in fns.items()}, args.repeats, args.min_time, args.budget
            )
            tb = interleaved(
                {p: f[1] for p, f in fns.items()}, args.repeats, args.min_time, args.budget
            )
            for p in paths:
                fwd[p][b], fb[p][b] = b / tf[p], b / tb[p]
            print(f"  {kind} batch {b} done", file=sys.stderr, flush=True)
        print(f"\n## {kind} (8 qubits, 54 rotations), samples/s")
        print("| path | " + " | ".join(f"fwd b={b} | fwd+bwd b={b}" for b in batches) + " |")
        print("|" + "---|" * (1 + 2 * len(batches)))
        for p in paths:
            cells = " | ".join(f"{fwd[p][b]:,.0f} | {fb[p][b]:,.0f}" for b in batches)
            print(f"| {p} | {cells} |")
        if "auto" not in paths:
            continue
        print("\nratios of `auto` to each other path (fwd+bwd; fwd):")
        for p in paths:
            if p != "auto":
                cells = ", ".join(
                    f"b={b}: {fb['auto'][b] / fb[p][b]:.1f}x; {fwd['auto'][b] / fwd[p][b]:.1f}x"
                    for b in batches
                )
                print(f"  auto / {p}: {cells}")
        for peer, (floor, start) in FLOORS.items():
            if peer in paths:
                cells = [(b, fb["auto"][b] / fb[peer][b]) for b in batches if b >= start]
                worst = min((r for _, r in cells), default=float("nan"))
                print(
                    f"  floor auto >= {floor:g}x {peer} (fwd+bwd, batch >= {start}): "
                    f"lowest {worst:.1f}x -> {'met' if worst >= floor else 'NOT met'}"
                )
        own = [p for p in paths if p in ("layered", "fused", "adjoint", "lightcone", "auto")]
        best = ", ".join(f"b={b}: {max(own, key=lambda p: fb[p][b])}" for b in batches)
        print(f"  fastest of our paths (fwd+bwd): {best}")
        cached, updated = latency_b1(kind, args.repeats)
        print(
            f"  auto forward latency at batch 1: {1e3 * cached:.3f} ms (parameters unchanged), "
            f"{1e3 * updated:.3f} ms (just updated: the plan is rebuilt)"
        )
    if args.learner_batch:
        t = learner_step(args.learner_batch, args.repeats, args.min_time)
        print(
            f"\nlearner step (actor + critic forward+backward, batch {args.learner_batch}): "
            f"adjoint {1e3 * t['adjoint']:.2f} ms, auto {1e3 * t['auto']:.2f} ms "
            f"({t['adjoint'] / t['auto']:.1f}x)"
        )


if __name__ == "__main__":
    main()

"""Benchmark the paper's actor and critic circuits: samples/second, forward and forward+backward.

Paths: our gate-by-gate ``reference``, the ``layered`` and ``fused`` fast paths and ``auto``
(what a VQC uses by default), plus -- when installed, never a dependency -- PennyLane
``default.qubit`` (torch interface, backprop, parameter broadcasting) and TensorCircuit-NG
(JAX backend, jit, timed after warm-up). All in one run, on the same threads; medians.

    python scripts/bench_quantum.py [--threads 2] [--batches 1,32,256,4096] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from qmarl.quantum import paper_circuit


def median_time(fn, repeats: int, min_time: float = 0.05) -> float:
    """Median seconds per call over ``repeats`` timing windows of at least ``min_time``."""
    fn()
    samples = []
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                break
        samples.append(elapsed / calls)
    return statistics.median(samples)


def ours(kind: str, method: str):
    vqc = paper_circuit(kind)
    vqc.method = method

    def make(batch: int):
        x = torch.rand(batch, vqc.n_inputs)

        def fwd():
            with torch.no_grad():
                vqc(x)

        def fwd_bwd():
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", default="1,32,256,4096")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--kinds", default="actor,critic")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    paths = {
        "reference": lambda k: ours(k, "reference"),
        "layered": lambda k: ours(k, "layered"),
        "fused": lambda k: ours(k, "fused"),
        "auto": lambda k: ours(k, "auto"),
        "pennylane": pennylane,
        "tensorcircuit": tensorcircuit,
    }
    for kind in args.kinds.split(","):
        results: dict[str, dict[int, tuple[float, float]]] = {}
        for name, factory in paths.items():
            try:
                make = factory(kind)
            except ImportError:
                continue
            results[name] = {}
            for b in batches:
                fwd, fwd_bwd = make(b)
                results[name][b] = (
                    b / median_time(fwd, args.repeats),
                    b / median_time(fwd_bwd, args.repeats),
                )
        print(
            f"\n## {kind} (8 qubits, 54 rotations), samples/s, median of {args.repeats}, "
            f"{args.threads} threads"
        )
        head = "| path | " + " | ".join(f"fwd b={b} | fwd+bwd b={b}" for b in batches) + " |"
        print(head)
        print("|" + "---|" * (1 + 2 * len(batches)))
        for name, row in results.items():
            cells = " | ".join(f"{row[b][0]:,.0f} | {row[b][1]:,.0f}" for b in batches)
            print(f"| {name} | {cells} |")
        print("\nratios of `auto` to each other path (fwd+bwd):")
        for name, row in results.items():
            if name != "auto":
                r = [results["auto"][b][1] / row[b][1] for b in batches]
                print(
                    f"  auto / {name}: "
                    + ", ".join(f"b={b}: {v:.1f}x" for b, v in zip(batches, r, strict=True))
                )
        b1 = results["auto"][batches[0]][0]
        print(f"  auto forward latency at batch {batches[0]}: {1e3 * batches[0] / b1:.3f} ms")


if __name__ == "__main__":
    main()

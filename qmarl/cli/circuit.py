"""``qmarl circuit``: the paper's actor or critic circuit, its summary, drawing and outputs."""

from __future__ import annotations

import argparse
import json

from qmarl.errors import QmarlError
from qmarl.io import atomic_write_text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("circuit", help="summarise the paper's actor/critic circuit")
    p.add_argument("--kind", choices=["actor", "critic"], default="actor")
    p.add_argument("--seed", type=int, default=0, help="parameter initialisation seed")
    p.add_argument("--input", default=None, help="comma-separated inputs in [0, 1] (default 0.5)")
    p.add_argument("--qasm", default=None, metavar="FILE", help="write OpenQASM 2.0 here")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(run=run)


def parse_inputs(text: str | None, n: int) -> list[float]:
    if text is None:
        return [0.5] * n
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise QmarlError(f"--input: {exc}") from None
    if len(values) != n:
        raise QmarlError(f"--input: the circuit takes {n} inputs, got {len(values)}")
    return values


def run(args: argparse.Namespace) -> int:
    import torch

    from qmarl.quantum import paper_circuit  # torch: when it runs, not for qmarl --help

    vqc = paper_circuit(args.kind, seed=args.seed, dtype=torch.float64)
    x = parse_inputs(args.input, vqc.n_inputs)
    with torch.no_grad():
        out = vqc(torch.tensor([x], dtype=torch.float64))[0].tolist()
    summary = vqc.summary() | {"kind": args.kind, "input": x, "expectations": out}
    if args.qasm:
        atomic_write_text(args.qasm, vqc.to_qasm(x))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(
        f"{args.kind} circuit: {summary['qubits']} qubits, {summary['gates']} gates, "
        f"depth {summary['depth']}, {summary['trainable_parameters']} trainable parameters"
    )
    print(
        f"encoding {summary['encoding']}, readout {summary['readout']} on {summary['measured_qubits']}"
    )
    print(vqc.circuit().draw())
    print("expectations: " + ", ".join(f"{v:+.4f}" for v in out))
    if args.qasm:
        print(f"wrote {args.qasm}")
    return 0

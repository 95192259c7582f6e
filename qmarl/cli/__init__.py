"""The ``qmarl`` command line: the one place that wires the learner to the factory.

Each subcommand lives in its own module and registers itself with :func:`build_parser`.
Errors a user can fix (bad flags, files, configs) end as a single line and exit code 2.
Registering the subcommands imports nothing heavy (no factory, MuJoCo or torch): each
subcommand imports what it needs when it runs, so ``qmarl --help`` and ``--version`` are quick.
"""

from __future__ import annotations

import argparse
import sys

from qmarl import __version__
from qmarl.cli import (
    circuit,
    demo,
    evaluate,
    physics,
    render,
    reproduce,
    scenario,
    serve,
    train,
    vda5050,
)
from qmarl.errors import QmarlError
from qmarl.runtime import configure_torch

COMMANDS = [demo, train, evaluate, render, reproduce, serve, circuit, scenario, physics, vda5050]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qmarl",
        description="Quantum multi-agent actor-critic for a physics-grounded smart factory.",
    )
    parser.add_argument("--version", action="version", version=f"qmarl-factory {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="torch threads per process (default 1, measured best for these circuit sizes; "
        "0: torch's default; also $QMARL_THREADS)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that are the user's to fix: printed as one line, no traceback."""
    import factory3d

    return (QmarlError, factory3d.FactoryError)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # --help and --version exit here, before any heavy import
    if args.command is None:
        parser.print_help()
        return 0
    # chooses the headless GL backend before a subcommand imports mujoco; the package itself is
    # light (its exports load on first use)
    import factory3d  # noqa: F401

    try:
        configure_torch(args.threads)  # before the subcommand runs torch (qmarl.runtime)
        return int(args.run(args) or 0)
    except user_errors() as exc:
        print(f"qmarl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qmarl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""``qmarl demo``: the README's main job on the built-in default scenario."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="show the installation (versions, GL backend)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import mujoco
    import numpy
    import torch

    import factory3d
    import qmarl

    print(f"qmarl-factory {qmarl.__version__}")
    print(f"  mujoco {mujoco.__version__}, torch {torch.__version__}, numpy {numpy.__version__}")
    print(f"  GL backend: {factory3d.gl_backend() or 'none'}")
    return 0

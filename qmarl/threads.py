"""Threads per process: one place that chooses them, measured rather than assumed.

The paper-sized circuits (8 qubits: 256 x 256 unitaries, batches of 6-12 agents per round and a
few hundred rows per update) are far below the size where torch's intra-op threads pay off:
with a second process on the cores (the reproduction's parallel workers, any other run) two
threads per process stall on each other and a training run is several times slower, and on a
quiet machine one and two threads are level (``scripts/bench_train.py`` measures both side by
side; docs/benchmarks.md has the table). So every ``qmarl`` process uses **one** thread unless
the user says otherwise: ``qmarl --threads N COMMAND`` or ``$QMARL_THREADS`` (``0``: torch's
own default, one per core).
"""

from __future__ import annotations

import os
import sys

from qmarl.errors import ConfigError

__all__ = ["DEFAULT_THREADS", "THREADS_ENV", "resolve_threads", "use_threads"]

THREADS_ENV = "QMARL_THREADS"
"""environment variable with the thread count (0: torch's default)"""
DEFAULT_THREADS = 1
"""threads per process when neither ``--threads`` nor ``$QMARL_THREADS`` is given"""
_LIBRARY_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def resolve_threads(requested: int | None = None) -> int:
    """The thread count: ``requested``, else ``$QMARL_THREADS``, else :data:`DEFAULT_THREADS`."""
    if requested is None:
        text = os.environ.get(THREADS_ENV, "").strip()
        if not text:
            return DEFAULT_THREADS
        try:
            requested = int(text)
        except ValueError:
            raise ConfigError(f"${THREADS_ENV}: must be an integer >= 0, got {text!r}") from None
    if requested < 0:
        raise ConfigError(f"threads must be >= 0 (0: torch's default), got {requested}")
    return requested


def use_threads(requested: int | None = None) -> int:
    """Apply the thread count to this process (and the worker processes it starts: they
    inherit the environment); returns it (0: left to torch)."""
    n = resolve_threads(requested)
    if n == 0:
        return 0
    os.environ[THREADS_ENV] = str(n)
    for var in _LIBRARY_VARS:  # read by torch's and NumPy's libraries when they load
        os.environ[var] = str(n)
    if "torch" in sys.modules:  # already loaded: tell it directly
        import torch

        torch.set_num_threads(n)
    return n

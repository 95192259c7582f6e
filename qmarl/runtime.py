"""How a ``qmarl`` process runs torch: its threads and its CPU kernels, chosen in one place.

**Threads**, measured rather than assumed.

The paper-sized circuits (8 qubits: 256 x 256 unitaries, batches of 6-12 agents per round and a
few hundred rows per update) are far below the size where torch's intra-op threads pay off:
with a second process on the cores (the reproduction's parallel workers, any other run) two
threads per process stall on each other and a training run is several times slower, and on a
quiet machine one and two threads are level (``scripts/bench/bench_train.py`` measures both side by
side; docs/benchmarks.md has the table). So every ``qmarl`` process uses **one** thread unless
the user says otherwise: ``qmarl --threads N COMMAND`` or ``$QMARL_THREADS`` (``0``: torch's
own default, one per core).

**Kernels.** torch picks its vectorised kernels (``ATEN_CPU_CAPABILITY``) and MKL its GEMM code
path by the CPU, and they round differently: the same seeded run wrote other metrics.csv bytes
under AVX-512 and AVX2 kernels, and with MKL's default path also with 1 and 2 threads. So a
process uses torch's AVX2 kernels and MKL's strict conditional-numerical-reproducibility mode on
its AVX2 path (``MKL_CBWR=AVX2,STRICT``) wherever the CPU has AVX2: the same config and seed give
the same bytes on every such x86-64 CPU and at any thread count, as the physics does.
``$QMARL_KERNELS=native`` keeps the machine's own choice (results then depend on the CPU). Both
must be set before torch first runs a kernel: the CLI calls :func:`configure_torch` first thing.
"""

from __future__ import annotations

import os
import sys

from qmarl.errors import ConfigError

__all__ = [
    "DEFAULT_THREADS",
    "KERNELS_ENV",
    "THREADS_ENV",
    "configure_torch",
    "portable_kernels",
    "resolve_threads",
    "use_threads",
]

THREADS_ENV = "QMARL_THREADS"
"""environment variable with the thread count (0: torch's default)"""
DEFAULT_THREADS = 1
"""threads per process when neither ``--threads`` nor ``$QMARL_THREADS`` is given"""
_LIBRARY_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
KERNELS_ENV = "QMARL_KERNELS"
"""environment variable: ``portable`` (the default) or ``native`` (the CPU's fastest kernels)"""
PORTABLE = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2,STRICT"}
"""the kernel settings of a portable process (on CPUs with AVX2)"""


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


def _has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo") as fh:
            return any(line.startswith("flags") and " avx2" in line for line in fh)
    except OSError:
        return False


def portable_kernels() -> dict[str, str]:
    """The kernel settings this process should run with (empty: the machine's own choice)."""
    choice = os.environ.get(KERNELS_ENV, "portable").strip().lower()
    if choice not in ("portable", "native"):
        raise ConfigError(f"${KERNELS_ENV}: must be portable or native, got {choice!r}")
    if choice == "native" or not _has_avx2():
        return {}
    return dict(PORTABLE)


def configure_torch(threads: int | None = None) -> int:
    """Threads (:func:`use_threads`) and portable kernels for this process and the worker
    processes it starts; call it before torch runs its first kernel."""
    os.environ.update(portable_kernels())
    return use_threads(threads)

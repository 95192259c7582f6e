"""An emulated AVX2 machine, and the physics rounds that must keep their bits on it.

A physics round must give the same bits on every x86-64 CPU with AVX2 (``factory3d.numerics``).
An AVX-512 machine runs other kernels than an AVX2 one in three libraries; this profile makes
it run the AVX2 machine's:

* NumPy: ``NPY_DISABLE_CPU_FEATURES`` names every dispatch target above ``X86_V3``
  (``X86_V4``, ``AVX512_ICL``, ``AVX512_SPR`` on NumPy 2.4; older NumPy's ``AVX512F``,
  ``AVX512_SKX``, ...);
* OpenBLAS: ``OPENBLAS_CORETYPE=Haswell``;
* Numba: ``NUMBA_CPU_NAME=haswell`` with no extra features (``NUMBA_CPU_FEATURES=""``; a
  name alone keeps the host's features, AVX-512 included), a kernel cache of its own.

:func:`profile_facts` says what a process really runs, so a test can check that the profile
took effect. Run a command under the profile with ``python tests/cpu_profile.py CMD ...``
(``make test-avx2``, which ``.ci/run`` runs after ``make test``).

:data:`JAM_ROUNDS` are rounds of both drives that, between them, exercise every jam mechanism
of the fleet controller; :func:`jam_round_digests` replays them and returns, per round, the
SHA-256 of every tick's controls and of the result, and how often each mechanism acted.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import hashlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

PROFILE_ENV = "QMARL_CPU_PROFILE"  # "avx2" in a process started under the profile


def _numpy_targets() -> tuple[list[str], dict[str, bool]]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return list(__cpu_dispatch__), dict(__cpu_features__)


def _above_avx2(target: str) -> bool:
    return "512" in target or target == "X86_V4"


def avx2_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with the emulated AVX2 profile."""
    dispatch, _ = _numpy_targets()
    cache = Path(tempfile.gettempdir()) / "qmarl-numba-haswell"
    return (dict(os.environ) if base is None else dict(base)) | {
        "NPY_DISABLE_CPU_FEATURES": " ".join(t for t in dispatch if _above_avx2(t)),
        "OPENBLAS_CORETYPE": "Haswell",
        "NUMBA_CPU_NAME": "haswell",
        "NUMBA_CPU_FEATURES": "",
        "NUMBA_CACHE_DIR": str(cache),
        PROFILE_ENV: "avx2",
    }


def openblas_core() -> str | None:
    """The kernel family NumPy's bundled OpenBLAS chose for this CPU (None without one)."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "libscipy_openblas*"))
    if not libs:
        return None
    get = ctypes.CDLL(libs[0]).scipy_openblas_get_corename64_
    get.restype = ctypes.c_char_p
    return get().decode()


def profile_facts() -> dict:
    """What this process runs: NumPy's dispatch targets in use, OpenBLAS's kernel family, the
    CPU and features Numba compiles for, and whether Numba vectorises with SVML."""
    import numba
    from numba.core.registry import cpu_target

    dispatch, features = _numpy_targets()
    codegen = cpu_target.target_context.codegen()
    return {
        "numpy_simd": [t for t in dispatch if features.get(t)],
        "openblas": openblas_core(),
        "numba_cpu": codegen._get_host_cpu_name(),
        "numba_features": codegen._get_host_cpu_features(),
        "numba_svml": bool(getattr(numba.config, "USING_SVML", False)),
    }


def profile_problems(facts: dict) -> list[str]:
    """Why ``facts`` are not an AVX2 machine's (empty if they are)."""
    out = []
    if any(_above_avx2(t) for t in facts["numpy_simd"]):
        out.append(f"NumPy still dispatches to {facts['numpy_simd']}")
    if facts["openblas"] not in (None, "Haswell"):
        out.append(f"OpenBLAS runs its {facts['openblas']} kernels")
    if facts["numba_cpu"] != "haswell" or "avx512" in facts["numba_features"]:
        out.append(f"Numba compiles for {facts['numba_cpu']} {facts['numba_features']!r}")
    if facts["numba_svml"]:
        out.append("Numba vectorises with SVML")
    return out


# name -> (plan, AMRs, drive, the joint errand's index or its stops, queue_cap or None)
JAM_ROUNDS: dict[str, tuple[str, int, str, int | str, int | None]] = {
    "head-on (detour)": (
        "lcd_factory",
        6,
        "planar",
        "W1>spawn:0|W1>spawn:1|qc>defect>W1>spawn:2|W2>spawn:3|W1>spawn:4|W1>spawn:5",
        None,
    ),
    "angled pair (escape)": ("lcd_factory", 6, "planar", 2618, None),
    "all to W1 (queue cap)": (
        "lcd_factory",
        6,
        "planar",
        "|".join(f"W1>spawn:{k}" for k in range(6)),
        3,
    ),
    "pushed off its path (re-route)": ("lcd_factory", 6, "wheels", 656, None),
    "pushed behind the bays (re-route)": ("lcd_factory", 6, "wheels", 688, None),
    "XL queue (dock hand-over)": ("lcd_factory_xl", 12, "planar", "random:51", 0),
}


def errands_from_text(scenario, runner, text: str) -> list:
    """Errands written ``W1>spawn:0|qc>defect>W2>spawn:1|...`` (one ``|``-part per AMR)."""
    from factory3d import Errand, Stop

    c = scenario.constants
    by_name = {s.name: s for s in [*scenario.warehouses, scenario.qc, scenario.defect]}
    by_name |= {s.name: s for s in runner.homes}
    dwell = {"qc": c["dwell_qc"], "defect": c["dwell_qc"]}
    return [
        Errand([Stop(by_name[s], dwell.get(s, c["dwell_dock"])) for s in part.split(">")])
        for part in text.split("|")
    ]


@contextlib.contextmanager
def counting_mechanisms():
    """Count, while inside, how often each jam mechanism acted: a detour loaded, an escape
    commanded, a re-route (and a way out of a lane) loaded, a dock grant handed over, a robot
    held in its bay by the queue cap, a back-off."""
    import factory3d.fleet.controller as controller
    from factory3d.fleet.docks import DockQueues
    from factory3d.fleet.traffic import Traffic

    counts = dict.fromkeys(
        ("detour", "escape", "reroute", "way_out", "hand_over", "queue_hold", "back_off"), 0
    )
    saved = []

    def patch(owner, name, wrap):
        original = getattr(owner, name)
        saved.append((owner, name, original))
        setattr(owner, name, wrap(original))

    def counted(key, acted):
        def wrap(fn):
            def inner(*a, **k):
                out = fn(*a, **k)
                counts[key] += bool(acted(a, out))
                return out

            return inner

        return wrap

    patch(controller.FleetRound, "_detour", counted("detour", lambda a, out: out))
    patch(controller, "escape_command", counted("escape", lambda a, out: out is not None))
    patch(controller.FleetRound, "_reroute", counted("reroute", lambda a, out: out))
    patch(controller, "way_out", counted("way_out", lambda a, out: out is not None))
    patch(DockQueues, "hand_over", counted("hand_over", lambda a, out: out))
    patch(
        controller.FleetRound,
        "_queue_on_arrival",
        counted("queue_hold", lambda a, out: a[0].queue_cap and out >= a[0].queue_cap),
    )
    patch(Traffic, "back_off", counted("back_off", lambda a, out: out))
    try:
        yield counts
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def run_jam_round(name: str) -> tuple[object, dict, list[np.ndarray]]:
    """Round ``name`` of :data:`JAM_ROUNDS`: its result, mechanism counts and every tick's
    controls (physics cache off)."""
    from factory3d import PhysicsRunner, load_scenario, make_env
    from factory3d.rounds.errands import random_errands

    plan, n, drive, errand, cap = JAM_ROUNDS[name]
    if isinstance(errand, int):  # the env's joint errand
        env = make_env(plan, drive=drive, physics_cache="off", n_amrs=n)
        env.reset(seed=0)
        sc, runner = env.scenario, env.physics
        errands = env.joint_errands(*env.joint_errand(errand))
    else:
        sc = load_scenario(plan, n_amrs=n)
        runner = PhysicsRunner(sc, drive=drive)
        if errand.startswith("random:"):
            errands = random_errands(sc, runner, np.random.default_rng([0, int(errand[7:])]))
        else:
            errands = errands_from_text(sc, runner, errand)
    if cap is not None:
        sc.constants["queue_cap"] = cap
    runner.control_log = []
    with counting_mechanisms() as counts:
        result = runner.run_round(errands)
    return result, dict(counts), runner.control_log


def jam_round_digests() -> dict[str, dict]:
    """Per round of :data:`JAM_ROUNDS`: the digests of its controls and result, and its
    mechanism counts."""
    out = {}
    for name in JAM_ROUNDS:
        result, counts, ctrl = run_jam_round(name)
        fields = [np.atleast_1d(np.asarray(getattr(result, f))) for f in _NUMERIC_FIELDS]
        out[name] = {
            "ticks": len(ctrl),
            "controls": _digest(ctrl),
            "result": _digest(fields),
            "sim_time": repr(float(result.sim_time)),
            "mechanisms": counts,
        }
    return out


_NUMERIC_FIELDS = (
    "travel_time",
    "distance",
    "wait_time",
    "robot_contacts",
    "obstacle_contacts",
    "timed_out",
    "sim_time",
    "steps",
)


if __name__ == "__main__":  # python tests/cpu_profile.py CMD ...: CMD under the profile
    if len(sys.argv) < 2:
        sys.exit("usage: python tests/cpu_profile.py CMD [ARG ...]")
    os.execvpe(sys.argv[1], sys.argv[1:], avx2_env())

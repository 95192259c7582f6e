"""The same bits on every x86-64 CPU: what feeds a physics round, checked three ways.

1. Statically: no module on the way to a round calls a NumPy function that NumPy or OpenBLAS
   computes with other kernels on other CPUs (transcendental ufuncs, BLAS, ``@``).
2. The replacements (``factory3d.numerics``) are the C library's functions, bit for bit, in
   Python and in Numba kernels alike.
3. Rounds of both drives that exercise every jam mechanism keep their recorded bits, natively
   and under an emulated AVX2 machine (``tests/cpu_profile.py``). Recorded on an AVX2 machine
   with ``python tests/test_cpu_independence.py --record``.
"""

from __future__ import annotations

import ast
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from cpu_profile import PROFILE_ENV, avx2_env, profile_facts, profile_problems
from jam_rounds import JAM_ROUNDS, jam_round_digests

ROOT = Path(__file__).resolve().parents[1]
RECORDED = Path(__file__).parent / "data" / "jam_rounds.json"

# NumPy functions whose float64 loops are chosen per CPU with other rounding (SVML or NumPy's
# own AVX-512 kernels), or that go through BLAS
CPU_DEPENDENT = {
    *"sin cos tan arcsin arccos arctan arctan2 sinh cosh tanh arcsinh arccosh arctanh".split(),
    *"exp exp2 expm1 log log2 log10 log1p logaddexp logaddexp2 power float_power cbrt".split(),
    *"hypot angle dot vdot inner matmul einsum tensordot convolve correlate".split(),
}
PHYSICS_PACKAGES = ("floorplan", "fleet", "rounds", "env")  # everything but render/


def _physics_modules() -> list[Path]:
    pkg = ROOT / "factory3d"
    return [pkg / "numerics.py"] + sorted(
        p for sub in PHYSICS_PACKAGES for p in (pkg / sub).rglob("*.py")
    )


def _cpu_dependent_calls(path: Path, root: Path = ROOT) -> list[str]:
    """``file:line: what`` for every CPU-dependent NumPy call, ``@`` and ``.dot`` in ``path``
    (sorted by line)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        what = None
        if isinstance(node, ast.BinOp | ast.AugAssign) and isinstance(node.op, ast.MatMult):
            what = "the @ operator (BLAS)"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            chain, f = [], node.func
            while isinstance(f, ast.Attribute):
                chain.insert(0, f.attr)
                f = f.value
            if isinstance(f, ast.Name):
                chain.insert(0, f.id)
            name = ".".join(chain)
            if chain[0] in ("np", "numpy") and len(chain) == 2 and chain[1] in CPU_DEPENDENT:
                what = name
            elif chain[:2] in (["np", "linalg"], ["numpy", "linalg"]):
                # norm along an axis is sqrt(add.reduce(x * x)): fixed order, no BLAS
                if chain[2:] != ["norm"] or not any(k.arg == "axis" for k in node.keywords):
                    what = f"{name} (BLAS/LAPACK)"
            elif chain[-1] == "dot":
                what = f"{name} (BLAS)"
        if what:
            out.append((node.lineno, f"{path.relative_to(root)}:{node.lineno}: {what}"))
    return [hit for _, hit in sorted(out)]


def test_nothing_on_the_way_to_a_round_calls_cpu_dependent_numpy():
    # on main before this test, the wheel drive's yaw came from np.arctan2 (SVML on AVX-512
    # CPUs, the C library on AVX2 ones): two jam rounds ended otherwise on an AMD EPYC
    found = [hit for path in _physics_modules() for hit in _cpu_dependent_calls(path)]
    assert found == []


def test_the_scan_finds_what_it_forbids(tmp_path):
    src = tmp_path / "bad.py"
    src.write_text(
        "import numpy as np\n"
        "a = np.arctan2(y, x)\n"
        "b = np.exp(1j * t)\n"
        "c = m @ v\n"
        "d = np.linalg.norm(v)\n"
        "e = np.linalg.norm(v, axis=1)\n"
        "f = x.dot(y)\n"
        "g = np.sqrt(x) + np.abs(z)\n"
    )
    hits = [h.split(": ", 1)[1] for h in _cpu_dependent_calls(src, tmp_path)]
    assert hits == [
        "np.arctan2",
        "np.exp",
        "the @ operator (BLAS)",
        "np.linalg.norm (BLAS/LAPACK)",
        "x.dot (BLAS)",
    ]


def _special_and_random(rng, n):
    x = rng.normal(size=n) * rng.choice([1e-8, 1.0, 1e4], n)
    special = [0.0, -0.0, 1.0, -1.0, math.pi, -math.pi, 1e-300, 1e300]
    x[: min(n, 8)] = special[: min(n, 8)]
    return x


def test_the_c_library_over_arrays_is_bit_identical_to_math():
    from factory3d.numerics import atan2, unit

    rng = np.random.default_rng(7)
    for n in (1, 9, 4000):  # short and long loops
        y, x = _special_and_random(rng, n), _special_and_random(rng, n)[::-1].copy()
        want = np.array([math.atan2(a, b) for a, b in zip(y, x, strict=True)])
        assert atan2(y, x).tobytes() == want.tobytes()
        assert atan2(y.reshape(-1, 1), x.reshape(-1, 1)).shape == (n, 1)
        e = unit(y)
        assert e.real.tobytes() == np.array([math.cos(a) for a in y]).tobytes()
        assert e.imag.tobytes() == np.array([math.sin(a) for a in y]).tobytes()


def test_numba_kernels_call_the_c_library():
    # a kernel's math.sin is the C library's (no SVML vectoriser, no fast-math): the same bits
    # as Python's math module, in loops long enough to be vectorised
    from factory3d.numerics import kernel

    @kernel
    def apply(x, y, out):
        for k in range(x.size):
            out[0, k] = math.atan2(x[k], y[k])
            out[1, k] = math.sin(x[k])
            out[2, k] = math.cos(x[k])
            out[3, k] = math.exp(-abs(x[k]))
            out[4, k] = x[k] * y[k] + x[k]  # never contracted into an FMA

    rng = np.random.default_rng(8)
    x, y = rng.uniform(-9, 9, 4096), rng.uniform(-9, 9, 4096)
    out = np.empty((5, x.size))
    apply(x, y, out)
    want = [
        [math.atan2(a, b) for a, b in zip(x, y, strict=True)],
        [math.sin(a) for a in x],
        [math.cos(a) for a in x],
        [math.exp(-abs(a)) for a in x],
        [a * b + a for a, b in zip(x, y, strict=True)],
    ]
    assert out.tobytes() == np.array(want).tobytes()


def _in_profile(code: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=avx2_env() | {"PYTHONPATH": str(Path(__file__).parent)},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.splitlines()[-1])


def test_the_emulated_avx2_profile_takes_effect():
    facts = _in_profile(
        "import json, factory3d, cpu_profile; print(json.dumps(cpu_profile.profile_facts()))"
    )
    assert profile_problems(facts) == []
    assert facts["numba_cpu"] == "haswell" and facts["numba_features"] == ""
    native = profile_facts()
    if native["openblas"] is not None:
        assert facts["openblas"] == "Haswell"
    if os.environ.get(PROFILE_ENV) != "avx2":  # (this process runs natively)
        assert native["numba_features"] != ""  # the host's features, which the profile drops
    assert not native["numba_svml"]


def _recorded() -> dict:
    return json.loads(RECORDED.read_text())["rounds"]


def test_the_jam_rounds_exercise_every_mechanism():
    recorded = _recorded()
    assert sorted(recorded) == sorted(JAM_ROUNDS)
    acted = {m for r in recorded.values() for m, n in r["mechanisms"].items() if n}
    assert acted == set(next(iter(recorded.values()))["mechanisms"])
    assert {JAM_ROUNDS[name].drive for name in recorded} == {"planar", "wheels"}
    assert not any(r["result"] == "" for r in recorded.values())


def test_jam_rounds_keep_their_recorded_bits():
    assert jam_round_digests() == _recorded()


def test_jam_rounds_keep_their_recorded_bits_on_an_emulated_avx2_cpu():
    got = _in_profile(
        "import json, factory3d, cpu_profile, jam_rounds\n"
        "print(json.dumps({'facts': cpu_profile.profile_facts(),"
        " 'rounds': jam_rounds.jam_round_digests()}))"
    )
    assert profile_problems(got["facts"]) == []
    assert got["rounds"] == _recorded()


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    facts = profile_facts()
    if any("512" in t for t in facts["numpy_simd"]):
        sys.exit("record on an AVX2 machine (or under tests/cpu_profile.py)")
    cpu = {k: facts[k] for k in ("numpy_simd", "openblas", "numba_cpu")}
    RECORDED.write_text(json.dumps({"cpu": cpu, "rounds": jam_round_digests()}, indent=1) + "\n")

"""Record physics rounds bit for bit, and check a controller change against the recording.

Every round is a seeded random joint errand (per AMR a uniformly drawn warehouse, quality
control with probability 1/2, then home; round ``i`` of a configuration draws from
``default_rng([seed, i])``), plus a few hand-made jams (every AMR to one warehouse with QC,
which queues and may time out). For each round the recording keeps every
:class:`~factory3d.fleet.errand.RoundResult` field in an exact form (arrays as dtype, shape and the
SHA-256 of their bytes; floats as ``float.hex``) and the SHA-256 of every control tick's
``ctrl`` vector (the runner's ``control_log``), so a comparison names the first tick at which
two controllers differ.

    python scripts/research/record_rounds.py record FILE [--configs plan:drive:amrs:rounds,...]
    python scripts/research/record_rounds.py compare FILE

``compare`` re-simulates the configurations stored in FILE and exits non-zero on the first
difference.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time

import numpy as np

import factory3d
from factory3d import Errand, PhysicsRunner
from factory3d.rounds.errands import jam_errands, random_errands

DEFAULT_CONFIGS = (
    "lcd_factory:planar:6:16,lcd_factory:wheels:6:8,lcd_factory:planar:4:3,"
    "lcd_factory_xl:planar:6:8,lcd_factory_xl:wheels:6:3,lcd_factory_xl:planar:12:8,"
    "lcd_factory_xl:planar:24:2"
)
JAMS = 1  # hand-made rounds per configuration: every AMR to the first warehouse with QC


def exact(value) -> object:
    """A JSON-able form of a result field that differs whenever a bit of it differs."""
    if isinstance(value, np.ndarray):
        return [str(value.dtype), list(value.shape), hashlib.sha256(value.tobytes()).hexdigest()]
    if isinstance(value, float):
        return float.hex(value)
    if isinstance(value, dict):
        return {k: [type(x).__name__ + repr(x) for x in v] for k, v in value.items()}
    return [type(value).__name__, value]


def record_round(runner: PhysicsRunner, errands: list[Errand]) -> dict:
    runner.control_log = []
    res = runner.run_round(errands)
    log, runner.control_log = runner.control_log, None
    fields = {name: exact(getattr(res, name)) for name in res.__dataclass_fields__}
    ticks = [hashlib.sha256(c.tobytes()).hexdigest()[:16] for c in log]
    return {"fields": fields, "ticks": ticks, "timed_out": bool(res.timed_out.any())}


def run_config(spec: str, seed: int) -> list[dict]:
    plan, drive, n, rounds = spec.split(":")
    sc = factory3d.load_scenario(plan, n_amrs=int(n))
    runner = PhysicsRunner(sc, drive=drive)
    out = [record_round(runner, jam_errands(sc, runner)) for _ in range(JAMS)]
    for i in range(int(rounds)):
        out.append(
            record_round(runner, random_errands(sc, runner, np.random.default_rng([seed, i])))
        )
    return out


def compare(spec: str, want: list[dict], got: list[dict]) -> list[str]:
    problems = []
    for i, (w, g) in enumerate(zip(want, got, strict=True)):
        for name, value in w["fields"].items():
            if g["fields"].get(name) != value:
                problems.append(f"{spec} round {i}: field {name} differs")
        if w["ticks"] != g["ticks"]:
            first = next(
                (t for t, (a, b) in enumerate(zip(w["ticks"], g["ticks"], strict=False)) if a != b),
                min(len(w["ticks"]), len(g["ticks"])),
            )
            problems.append(
                f"{spec} round {i}: controls differ from tick {first} "
                f"({len(w['ticks'])} -> {len(g['ticks'])} ticks)"
            )
    return problems


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("record", "compare"))
    ap.add_argument("file")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS)
    ap.add_argument("--seed", type=int, default=13)
    args = ap.parse_args()
    if args.mode == "record":
        data = {"seed": args.seed, "configs": {}}
        for spec in args.configs.split(","):
            t0 = time.perf_counter()
            data["configs"][spec] = run_config(spec, args.seed)
            rounds = data["configs"][spec]
            print(
                f"{spec}: {len(rounds)} rounds, {sum(len(r['ticks']) for r in rounds)} ticks, "
                f"{sum(r['timed_out'] for r in rounds)} time-outs, "
                f"{time.perf_counter() - t0:.1f} s",
                flush=True,
            )
        with open(args.file, "w") as f:
            json.dump(data, f)
        return
    with open(args.file) as f:
        data = json.load(f)
    problems, total = [], 0
    for spec, want in data["configs"].items():
        t0 = time.perf_counter()
        got = run_config(spec, data["seed"])
        found = compare(spec, want, got)
        problems += found
        total += len(want)
        print(
            f"{spec}: {len(want)} rounds, {'identical' if not found else 'DIFFERENT'}, "
            f"{time.perf_counter() - t0:.1f} s",
            flush=True,
        )
    for p in problems[:20]:
        print(p)
    print(f"{total} rounds compared: {'all bit-identical' if not problems else 'DIFFERENCES'}")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()

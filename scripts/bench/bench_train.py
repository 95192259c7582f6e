"""What a training run costs, measured as a user runs it: the real ``qmarl train`` command in
fresh processes (start-up, plots and teardown included), on the default plan with a warm
physics cache, side by side in one run:

* **threads**: one per process (the default, ``qmarl.threads``) against torch's own default
  (``--threads 0``: one per core);
* **debug images**: off (``--no-debug-images``) against on (the default: a PNG of each time-out
  round, drawn once per distinct round);
* **alone** on the machine, or **beside** a second identical run (as the reproduction's
  parallel workers and any other job share the cores);
* **kernels**: portable (the default, ``qmarl.runtime``: torch's AVX2 kernels, MKL's strict
  reproducible path) against the machine's own (``QMARL_KERNELS=native``).

Each cell is the median of ``--repeats`` runs; the ratio column compares a row with the first
row (one thread, no debug images, alone). Warm the cache first (``qmarl physics warm``).

    python scripts/bench/bench_train.py [--config configs/proposed.toml] [--updates 50] [--repeats 3]
    python scripts/bench/bench_train.py --first-contact    # qmarl --help, a one-episode comp4 run
    python scripts/bench/bench_train.py --drives --updates 50   # the abstract factory vs the planar drive

``--split`` prints where a default run's time goes, as the user runs it: ``qmarl train
--config configs/proposed.toml`` with its teacher's demonstrations played in one process and no
demonstrations cache (before the cache), played in worker processes into a fresh cache (cold),
read from that cache (warm), beside ``configs/comp4.toml`` (no teacher); the columns are the
CLI's own split (teacher: the demonstrations played or read; cloning; env; actor; update) and
start-up (everything else: imports, environments, checkpoints, the plot), then the wall time per
training episode over the first row's (comp4's) and the update's time per PPO epoch (one epoch:
one pass over an update's T x N x K decisions, with the teacher's cloning minibatch beside it).
``--rows comp4,warm`` picks rows (a warm row without a cold one reads ``--demos DIR``, filled
first and untimed when empty).

    python scripts/bench/bench_train.py --split --updates 100 --repeats 3
    python scripts/bench/bench_train.py --split --rows comp4,warm --updates 500 --repeats 1

``--drives`` compares the environment time per training episode of the paper's abstract
factory (``--drive abstract``) with the planar drive's on a warm cache, on a cold one (a fresh
cache file) and with the cache off; the abstract factory with and without a cache.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from qmarl.config import load_config

PROPOSED = "configs/proposed.toml"

SPLIT = re.compile(r"time env ([0-9.]+) s .*actor ([0-9.]+) s, update ([0-9.]+) s")
TEACHER = re.compile(r"teacher ([0-9.]+) s, cloning ([0-9.]+) s")
EPISODES = re.compile(r"done: [0-9]+ updates, ([0-9]+) training episodes")


def _start(argv: list[str], env: dict | None = None) -> tuple[subprocess.Popen, float]:
    cmd = [sys.executable, "-m", "qmarl", *argv]
    env = os.environ | (env or {})
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return proc, time.perf_counter()


def _finish(proc: subprocess.Popen, t0: float) -> dict:
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(proc.args)} failed:\n{err[-2000:]}")
    m = SPLIT.search(out)
    env, actor, update = (float(x) for x in m.groups()) if m else (float("nan"),) * 3
    m = TEACHER.search(out)
    teacher, cloning = (float(x) for x in m.groups()) if m else (0.0, 0.0)
    m = EPISODES.search(out)
    return {
        "wall": wall,
        "teacher": teacher,
        "cloning": cloning,
        "env": env,
        "actor": actor,
        "update": update,
        "episodes": int(m.group(1)) if m else 0,
    }


def _train_argv(args, out: Path, threads: int, debug: bool) -> list[str]:
    argv = ["--threads", str(threads), "train", "--config", args.config]
    argv += ["--updates", str(args.updates), "--seed", "0", "--out", str(out), "--force", "--quiet"]
    return argv if debug else [*argv, "--no-debug-images"]


def _measure(args, tmp: Path, threads: int, debug: bool, beside: bool, kernels: str) -> dict:
    """Median over repeats of one configuration (with ``beside``: two runs at once)."""
    runs = []
    for r in range(args.repeats):
        n = 2 if beside else 1
        procs = [
            _start(
                _train_argv(args, tmp / f"t{threads}d{int(debug)}b{k}r{r}", threads, debug),
                {"QMARL_KERNELS": kernels},
            )
            for k in range(n)
        ]
        runs += [_finish(p, t0) for p, t0 in procs]
    return {k: statistics.median(run[k] for run in runs) for k in runs[0]}


def bench_training(args) -> None:
    rows = [
        (1, False, False, "portable"),
        (0, False, False, "portable"),
        (1, True, False, "portable"),
        (1, False, False, "native"),
        (1, False, True, "portable"),
        (0, False, True, "portable"),
    ]
    print(
        f"qmarl train --config {args.config} --updates {args.updates} (warm physics cache), "
        f"median of {args.repeats} fresh processes"
    )
    print(
        "| threads | debug images | machine | kernels | wall [s] | env [s] | actor [s] | "
        "update [s] | wall / first row |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    first = None
    with tempfile.TemporaryDirectory() as d:
        for threads, debug, beside, kernels in rows:
            m = _measure(args, Path(d), threads, debug, beside, kernels)
            first = first or m["wall"]
            label = "1" if threads == 1 else "torch default"
            print(
                f"| {label} | {'on' if debug else 'off'} | {'beside a 2nd run' if beside else 'alone'} "
                f"| {kernels} | {m['wall']:.1f} | {m['env']:.1f} | {m['actor']:.1f} | {m['update']:.1f} "
                f"| {m['wall'] / first:.2f} |",
                flush=True,
            )


def bench_drives(args) -> None:
    rows = [  # (drive, physics cache: warm = the user's, cold = a fresh file, or off)
        ("planar", "warm"),
        ("planar", "cold"),
        ("planar", "off"),
        ("abstract", "warm"),
        ("abstract", "off"),
    ]
    print(
        f"qmarl train --config {args.config} --updates {args.updates} ({args.cold_updates} with "
        f"the physics simulated), median of {args.repeats} fresh processes; env [s] is the time "
        "spent stepping environments"
    )
    print(
        "| drive | physics cache | wall [s] | env [s] | env per episode [ms] | per episode / first row |"
    )
    print("|---|---|---|---|---|---|")
    first = None
    with tempfile.TemporaryDirectory() as d:
        for drive, cache in rows:
            runs = []
            updates = (
                args.cold_updates
                if cache in ("cold", "off") and drive != "abstract"
                else args.updates
            )
            for r in range(args.repeats):
                out = Path(d) / f"{drive}-{cache}-{r}"
                argv = ["train", "--config", args.config, "--updates", str(updates)]
                argv += ["--drive", drive, "--out", str(out), "--force", "--quiet"]
                if cache == "cold":
                    argv += ["--physics-cache", str(Path(d) / f"cold{r}.sqlite")]
                elif cache == "off":
                    argv += ["--physics-cache", "off"]
                runs.append(_finish(*_start(argv)))
            m = {k: statistics.median(run[k] for run in runs) for k in runs[0]}
            episodes = updates * _envs(args.config)
            per = m["env"] / episodes
            first = first or per
            print(
                f"| {drive} | {cache} | {m['wall']:.1f} | {m['env']:.2f} | "
                f"{1000 * per:.1f} | {per / first:.3f} |",
                flush=True,
            )


def bench_split(args) -> None:
    """The default run's split, its teacher played as before, cold, warm; comp4 beside it."""
    rows = [  # (key, label, config, teacher cache: off / a fresh folder / the cold row's, workers)
        ("comp4", "comp4 (no teacher)", "configs/comp4.toml", "off", 0),
        ("before", "proposed, teacher in 1 process, no cache (before)", PROPOSED, "off", 1),
        ("cold", "proposed, teacher in worker processes, cache cold", PROPOSED, "cold", 0),
        ("warm", "proposed, teacher cache warm", PROPOSED, "warm", 0),
    ]
    rows = [row for row in rows if row[0] in args.rows.split(",")]
    epochs = load_config(PROPOSED).epochs
    print(
        f"qmarl train --config CONFIG --updates {args.updates} (warm physics cache, debug images "
        f"on), median of {args.repeats} fresh processes; seconds of the whole run"
    )
    print(
        "| run | wall [s] | teacher [s] | cloning [s] | env [s] | actor [s] | update [s] | "
        "start-up and rest [s] | per episode [s] | per episode / first row | update per epoch "
        "[ms] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    per_first = None
    with tempfile.TemporaryDirectory() as d:
        demos = Path(args.demos) if args.demos else Path(d) / "demos"
        filled = demos.is_dir() and any(demos.iterdir())
        if "warm" in args.rows.split(",") and "cold" not in args.rows.split(",") and not filled:
            # no cold row: the warm row reads --demos, filled first (untimed) when it is empty
            argv = ["train", "--config", PROPOSED, "--updates", str(args.updates), "--seed", "0"]
            argv += ["--out", str(Path(d) / "fill"), "--force", "--quiet"]
            _finish(*_start([*argv, "--teacher-cache", str(demos)]))
        for key, label, config, cache, workers in rows:
            runs = []
            for r in range(args.repeats):
                folder = "off" if cache == "off" else str(Path(d) / f"demos{r}")  # warm: cold's
                if key == "warm" and "cold" not in args.rows.split(","):
                    folder = str(demos)
                argv = ["train", "--config", config, "--updates", str(args.updates), "--seed", "0"]
                argv += ["--out", str(Path(d) / f"{cache}-{r}"), "--force", "--quiet"]
                argv += ["--teacher-cache", folder, "--teacher-workers", str(workers)]
                runs.append(_finish(*_start(argv)))
            m = {k: statistics.median(run[k] for run in runs) for k in runs[0]}
            rest = m["wall"] - sum(m[k] for k in ("teacher", "cloning", "env", "actor", "update"))
            per = m["wall"] / m["episodes"]
            per_first = per_first or per
            per_epoch = 1000 * m["update"] / (args.updates * epochs)
            print(
                f"| {label} | {m['wall']:.1f} | {m['teacher']:.1f} | {m['cloning']:.1f} | "
                f"{m['env']:.1f} | {m['actor']:.1f} | {m['update']:.1f} | {rest:.1f} | "
                f"{per:.3f} | {per / per_first:.1f} | {per_epoch:.2f} |",
                flush=True,
            )


def _envs(config: str) -> int:
    return load_config(config).envs


def bench_first_contact(args) -> None:
    """Start-up as a newcomer meets it: ``qmarl --help``, ``--version`` and a one-episode
    ``comp4`` run on a warm cache (medians of ``--repeats`` fresh processes)."""
    with tempfile.TemporaryDirectory() as d:
        one = ["train", "--scheme", "comp4", "--envs", "1", "--updates", "1"]
        one += ["--out", str(Path(d) / "one"), "--force", "--quiet", "--no-debug-images"]
        cases = {"qmarl --help": ["--help"], "qmarl --version": ["--version"]}
        cases["qmarl train --scheme comp4 (1 episode)"] = one
        print(f"start-up, median of {args.repeats} fresh processes")
        print("| command | wall [s] |")
        print("|---|---|")
        for name, argv in cases.items():
            walls = []
            for _ in range(args.repeats):
                proc, t0 = _start(argv)
                proc.communicate()
                walls.append(time.perf_counter() - t0)
            print(f"| {name} | {statistics.median(walls):.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/proposed.toml")
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--first-contact", action="store_true", help="start-up times instead")
    ap.add_argument("--drives", action="store_true", help="abstract vs planar, cold and warm")
    ap.add_argument("--split", action="store_true", help="a default run's split, comp4 beside")
    ap.add_argument(
        "--rows",
        default="comp4,before,cold,warm",
        help="--split: which rows (comp4, before, cold, warm; warm alone fills its cache first)",
    )
    ap.add_argument(
        "--demos",
        help="--split: the warm row's demonstrations folder when no cold row runs (kept between "
        "runs; filled, untimed, when empty)",
    )
    ap.add_argument("--cold-updates", type=int, default=5, help="--drives: updates of cold rows")
    args = ap.parse_args()
    if args.first_contact:
        bench_first_contact(args)
    elif args.drives:
        bench_drives(args)
    elif args.split:
        bench_split(args)
    else:
        bench_training(args)


if __name__ == "__main__":
    main()

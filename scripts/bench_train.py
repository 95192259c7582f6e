"""Wall time per training episode for each scheme on the default scenario (planar drive).

Splits each episode into environment stepping, actor forwards (action selection) and the
update, and projects the time of a 1000-episode ``proposed`` run.

    python scripts/bench_train.py [--episodes 3] [--envs 1] [--workers 0]

``--cache-study DIR`` measures the physics-round cache instead, each step a fresh process of
the real command: ``qmarl physics warm`` of the default plan into an empty cache, a
``proposed`` run of ``--study-episodes`` episodes with a cold (empty) cache and one with the
warmed cache, and a short run with the cache off as the baseline; it prints the wall times,
the per-episode split (environment / actor / update) and the hit rate after 100, 300 and
1000 episodes.

    python scripts/bench_train.py --cache-study runs/cache-study [--study-episodes 1000]
"""

from __future__ import annotations

import argparse
import functools
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import factory3d
from qmarl.config import TrainConfig
from qmarl.ctde import Trainer
from qmarl.schemes import SCHEMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--envs", type=int, default=1)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-study", metavar="DIR", help="measure the physics cache (see above)")
    ap.add_argument("--study-episodes", type=int, default=1000)
    ap.add_argument("--baseline-episodes", type=int, default=20)
    ap.add_argument("--warm-workers", type=int, default=2)
    ap.add_argument("--warm-limit", type=int, help="warm only N joint errands (a smoke test)")
    ap.add_argument(
        "--phases", default="baseline,cold,warm", help="runs of the study (comma-separated)"
    )
    args = ap.parse_args()
    if args.cache_study:
        cache_study(Path(args.cache_study), args)
        return
    torch.set_num_threads(args.threads)
    env_fn = functools.partial(factory3d.make_env, "lcd_factory", drive="planar")
    print(
        f"per-episode wall time, {args.episodes} episodes each, K = {args.envs} env(s), {args.workers} worker(s)"
    )
    print(
        "| scheme | episode [s] | environment [s] | actor forward [ms] | update [ms] | env share |"
    )
    print("|---|---|---|---|---|---|")
    per_episode = {}
    for name in SCHEMES:
        cfg = TrainConfig(
            scheme=name, episodes=args.episodes, envs=args.envs, workers=args.workers, seed=0
        )
        trainer = Trainer(cfg, env_fn, log=lambda *a: None, progress=False)
        t0 = time.perf_counter()
        trainer.train()
        wall = (time.perf_counter() - t0) / args.episodes
        t = {k: v / args.episodes for k, v in trainer.timing.items()}
        per_episode[name] = wall
        print(
            f"| {name} | {wall:.2f} | {t['env']:.2f} | {1e3 * t['actor']:.1f} | {1e3 * t['update']:.1f} | {100 * t['env'] / wall:.0f} % |",
            flush=True,
        )
    proj = 1000 * per_episode["proposed"]
    print(
        f"\nprojected 1000-episode proposed run: {proj / 60:.1f} min ({statistics.mean(per_episode.values()):.2f} s/episode over schemes)"
    )


def _qmarl(*argv: str) -> tuple[float, str]:
    """Run ``qmarl ARGV`` in a fresh process; (wall seconds, stdout)."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "qmarl", *argv], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"qmarl {' '.join(argv)} failed:\n{r.stderr[-2000:]}")
    return wall, r.stdout


def _train(out: Path, cache: str, episodes: int) -> dict:
    argv = ["train", "--scheme", "proposed", "--episodes", str(episodes), "--seed", "0"]
    argv += ["--out", str(out), "--force", "--quiet", "--physics-cache", cache]
    wall, stdout = _qmarl(*argv)
    print(f"  {out.name}: {wall:.0f} s; {stdout.strip().splitlines()[-1]}", flush=True)
    split = {
        k: float(re.search(rf"{k} ([0-9.]+) s", stdout).group(1))
        for k in ("env", "actor", "update")
    }
    lines = (out / "metrics.csv").read_text().splitlines()
    col = lines[0].split(",").index("physics_cache_hit_rate")
    rates = [float(row.split(",")[col]) for row in lines[1:]]
    return {"wall": wall, "episodes": len(rates), "split": split, "rates": rates}


def cache_study(folder: Path, args) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    warm_cache, cold_cache = folder / "warm.sqlite", folder / "cold.sqlite"
    for f in folder.glob("*.sqlite*"):
        f.unlink()
    n = args.study_episodes
    print(f"physics-cache study: default plan, planar drive, proposed, seed 0, {n} episodes")
    phases = set(args.phases.split(","))
    runs = {}
    if "baseline" in phases:
        runs["cache off"] = _train(folder / "off", "off", args.baseline_episodes)
        print(f"baseline, cache off: {runs['cache off']['wall']:.0f} s", flush=True)
    if "cold" in phases:
        runs["cold cache"] = _train(folder / "cold", str(cold_cache), n)
        print(f"cold run: {runs['cold cache']['wall']:.0f} s", flush=True)
    if "warm" in phases:
        warm = ["physics", "warm", "--physics-cache", str(warm_cache), "--quiet"]
        warm += ["--workers", str(args.warm_workers)]
        warm += ["--limit", str(args.warm_limit)] if args.warm_limit else []
        wall, stdout = _qmarl(*warm)
        print(f"qmarl physics warm (--workers {args.warm_workers}): {wall:.0f} s; {stdout.strip()}")
        runs["warm cache"] = _train(folder / "warm", str(warm_cache), n)
        print(f"warm run: {runs['warm cache']['wall']:.0f} s", flush=True)
    print()
    print(
        "| run | episodes | wall [min] | per episode [s] | env [s/ep] | actor [s/ep] "
        "| update [s/ep] | hit rate (cumulative) after 100 / 300 / 1000 ep |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, r in runs.items():
        e = r["episodes"]
        per = {k: v / e for k, v in r["split"].items()}
        hits = " / ".join(
            f"{100 * statistics.mean(r['rates'][:k]):.0f} %" if e >= k else "-"
            for k in (100, 300, 1000)
        )
        print(
            f"| {name} | {e} | {r['wall'] / 60:.1f} | {r['wall'] / e:.2f} | {per['env']:.3f} "
            f"| {per['actor']:.3f} | {per['update']:.3f} | {hits} |"
        )
    print()
    base = runs.get("cache off")
    for name in [k for k in ("cold cache", "warm cache") if k in runs and base]:
        r = runs[name]
        print(
            f"{name}: {r['wall'] / r['episodes']:.2f} s/episode vs {base['wall'] / base['episodes']:.2f} "
            f"with the cache off: {base['wall'] / base['episodes'] / (r['wall'] / r['episodes']):.1f}x"
        )
        at = [k for k in (100, 300, 1000) if k <= r["episodes"]]
        window = ", ".join(
            f"ep {k - 9}-{k}: {100 * statistics.mean(r['rates'][k - 10 : k]):.0f} %" for k in at
        )
        print(f"  hit rate per episode around {window}")


if __name__ == "__main__":
    main()

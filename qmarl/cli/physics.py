"""``qmarl physics warm|info|merge|record|compare``: fill the physics-round cache ahead of
training, inspect it, merge other nodes' caches into it (a cluster's nodes share their rounds),
or record rounds bit for bit and check a changed controller (or another CPU) against them."""

from __future__ import annotations

import argparse
import time

from qmarl.cli.common import add_physics_cache_flag, physics_cache_kwargs
from qmarl.errors import QmarlError

MAX_WARM = 100_000  # joint errands warmed without --limit (the default plan has 4,096)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "physics", help="the physics-round cache: warm it, show what it holds, merge others"
    )
    ss = p.add_subparsers(dest="physics_command", metavar="ACTION", required=True)
    w = ss.add_parser("warm", help="simulate every joint errand of a floor plan into the cache")
    i = ss.add_parser("info", help="where the cache is and how many rounds it holds")
    m = ss.add_parser(
        "merge",
        help="copy the rounds of other caches (other nodes' files) into this one",
        description="Copy into this cache every round of the given cache files that was "
        "simulated for the same model digest (floor plan, drive, AMR count, controller code, "
        "versions) and passes its checksum; rows of other digests and damaged rows are refused, "
        "rows this cache has are kept. The other files are only read.",
    )
    m.add_argument("others", nargs="+", metavar="OTHER.sqlite", help="cache files to merge in")
    r = ss.add_parser(
        "record",
        help="simulate seeded rounds and record every result field and control tick exactly",
        description="Simulate, never from the cache, one hand-made jam and N seeded random "
        "joint errands per configuration, and write every result field (exactly) and the "
        "SHA-256 of every control tick to FILE (JSON). `qmarl physics compare FILE` checks a "
        "changed controller, or another machine, against it.",
    )
    r.add_argument("file", metavar="FILE.json", help="the recording to write")
    r.add_argument(
        "--configs",
        help="comma-separated plan:drive:amrs:rounds (default: both plans, both drives, "
        "4 to 24 AMRs, 48 rounds)",
    )
    r.add_argument("--seed", type=int, default=13, help="seed of the random rounds")
    c = ss.add_parser(
        "compare",
        help="simulate a recording's rounds again; exit 1 on the first bit that differs",
    )
    c.add_argument("file", metavar="FILE.json", help="a recording of qmarl physics record")
    r.set_defaults(run=record)
    c.set_defaults(run=compare)
    for q in (w, i, m):
        q.add_argument("--scenario", default="lcd_factory", help="floor plan name or MJCF path")
        q.add_argument("--drive", default="planar", choices=["planar", "wheels"])
        q.add_argument("--n-amrs", dest="n_amrs", type=int, help="AMRs (default: the plan's)")
        add_physics_cache_flag(q)
    w.add_argument("--workers", type=int, default=1, help="processes simulating (default 1)")
    w.add_argument("--limit", type=int, help="warm at most N joint errands (a seeded sample)")
    w.add_argument("--seed", type=int, default=0, help="seed of the --limit sample")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(run=warm)
    i.set_defaults(run=info)
    m.set_defaults(run=merge)


def _env_kwargs(args) -> dict:
    kw = {"drive": args.drive} | physics_cache_kwargs(args)
    if args.n_amrs:
        kw["n_amrs"] = args.n_amrs
    return kw


def _open(args):
    import factory3d

    env = factory3d.make_env(args.scenario, **_env_kwargs(args))
    if env.physics.cache is None:
        env.close()
        raise QmarlError("the physics cache is off (--physics-cache off or $QMARL_PHYSICS_CACHE)")
    return env


def info(args: argparse.Namespace) -> int:
    env = _open(args)
    cache = env.physics.cache
    print(f"physics cache: {cache.path or '(memory only: the file could not be used)'}")
    print(
        f"  {args.scenario}, {args.drive} drive, {env.n} AMRs: {len(cache):,} of "
        f"{env.n_joint_errands:,} joint errands stored (model digest {cache.digest[:12]})"
    )
    print("  clear it by deleting the file (it is rebuilt on demand)")
    env.close()
    return 0


def _sample(space: int, limit: int | None, seed: int) -> list[int]:
    import numpy as np

    if limit is None or limit >= space:
        return list(range(space))
    rng = np.random.default_rng(seed)
    if space <= 10 * MAX_WARM:
        return sorted(int(k) for k in rng.choice(space, size=limit, replace=False))
    picked: set[int] = set()  # a huge space: draw until distinct
    while len(picked) < limit:
        picked.add(int(rng.integers(0, space)) if space < 2**63 else int(rng.random() * space))
    return sorted(picked)


_worker_env = None


def _init_worker(scenario: str, kwargs: dict) -> None:
    global _worker_env
    import factory3d

    _worker_env = factory3d.make_env(scenario, **kwargs)


def _simulate(index: int) -> tuple[bool, bool]:
    """Drive joint errand ``index`` into the cache: (came from the cache, timed out)."""
    result, cached = _worker_env.run_errand(*_worker_env.joint_errand(index))
    return cached, bool(result.timed_out.any())


def warm(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise QmarlError(f"--workers must be >= 1, got {args.workers}")
    if args.limit is not None and args.limit < 1:
        raise QmarlError(f"--limit must be >= 1, got {args.limit}")
    env = _open(args)
    space, base = env.n_joint_errands, 2 * env.m
    if space > MAX_WARM and args.limit is None:
        env.close()
        raise QmarlError(
            f"{args.scenario} with {env.n} AMRs has {base}^{env.n} = {space:,} joint errands, "
            f"too many to simulate ahead (at ~0.2 s each); warm a seeded sample with --limit N, "
            "or skip warming: training fills the cache on demand"
        )
    stored = env.physics.cache.keys()
    todo = [
        k
        for k in _sample(space, args.limit, args.seed)
        if env.round_key(*env.joint_errand(k)) not in stored
    ]
    picked = min(space, args.limit or space)
    path = env.physics.cache.path
    print(
        f"{args.scenario}, {args.drive} drive, {env.n} AMRs: {picked:,} joint errands, "
        f"{picked - len(todo):,} already in {path}; simulating {len(todo):,} "
        f"with {args.workers} worker(s)",
        flush=True,
    )
    kwargs = _env_kwargs(args)
    t0 = time.perf_counter()
    timeouts = 0
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="round", dynamic_ncols=True, desc="warm")
    try:
        if args.workers == 1:
            global _worker_env
            _worker_env = env
            results = map(_simulate, todo)
            timeouts = _drain(results, bar)
        else:
            import multiprocessing as mp

            env.close()
            ctx = mp.get_context("spawn")
            with ctx.Pool(args.workers, _init_worker, (args.scenario, kwargs)) as pool:
                timeouts = _drain(pool.imap_unordered(_simulate, todo, chunksize=4), bar)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    wall = time.perf_counter() - t0
    rate = len(todo) / wall if wall > 0 else 0.0
    print(
        f"warmed {len(todo):,} rounds in {wall:.1f} s ({rate:.2f} rounds/s); "
        f"{timeouts} timed out (stored as measured); cache {path}"
    )
    return 0


def _drain(results, bar) -> int:
    timeouts = 0
    for _, timed_out in results:
        timeouts += timed_out
        if bar is not None:
            bar.update(1)
    return timeouts


def _snapshot(other: str, into) -> None:
    """A consistent copy of cache file ``other`` at ``into`` (SQLite's backup, read-only on
    ``other``, safe while another process writes it); a :class:`QmarlError` if it is not SQLite."""
    import sqlite3
    from pathlib import Path

    path = Path(other)
    if not path.is_file():
        raise QmarlError(f"{other}: no such cache file")
    try:
        src = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=60.0)
        try:
            with sqlite3.connect(into) as dst:
                src.backup(dst)
            dst.close()
        finally:
            src.close()
    except sqlite3.Error as exc:
        raise QmarlError(f"{other}: not a physics cache (SQLite says: {exc})") from None


def merge(args: argparse.Namespace) -> int:
    """Copy the verified rounds of ``args.others`` for this plan's model digest into the cache."""
    import logging
    import tempfile
    from pathlib import Path

    import factory3d

    env = _open(args)
    ours = env.physics.cache
    try:
        if ours.path is None:
            raise QmarlError("the physics cache is in memory only (its file could not be used)")
        for other in args.others:
            if Path(other).resolve() == ours.path.resolve():
                raise QmarlError(f"{other}: is this cache itself (--physics-cache)")
        have = ours.keys()
        total_added = 0
        for other in args.others:
            with tempfile.TemporaryDirectory() as tmp:
                copy = Path(tmp) / "other.sqlite"
                _snapshot(other, copy)
                factory3d_log = logging.getLogger("factory3d")
                level = factory3d_log.level
                factory3d_log.setLevel(logging.ERROR)  # this command counts what it refuses
                try:
                    theirs = factory3d.RoundCache(copy, ours.digest, ours.n)
                    if theirs.refused or copy.with_name(copy.name + ".bad").exists():
                        raise QmarlError(
                            f"{other}: not a physics cache of this version (another program's "
                            "or another schema's file, or damaged); nothing merged from it"
                        )
                    added = refused = 0
                    stored = len(theirs)
                    for key in sorted(theirs.keys() - have):
                        result = theirs.get(key)  # None: its checksum or its contents are bad
                        if result is None:
                            refused += 1
                            continue
                        ours.put(key, result)
                        have.add(key)
                        added += 1
                    theirs.close()
                finally:
                    factory3d_log.setLevel(level)
            total_added += added
            note = (
                ""
                if stored
                else " (none of this model digest: another plan, drive, AMR count or version?)"
            )
            print(
                f"{other}: {added:,} rounds added, {refused:,} damaged rows refused{note} "
                "(rows of other model digests are never read)"
            )
        print(
            f"physics cache {ours.path}: {len(ours):,} rounds of {args.scenario}, {args.drive} "
            f"drive, {env.n} AMRs (model digest {ours.digest[:12]}); {total_added:,} new"
        )
    finally:
        env.close()
    return 0


def record(args: argparse.Namespace) -> int:
    import factory3d

    configs = args.configs.split(",") if args.configs else None
    t0 = time.perf_counter()

    def progress(spec: str, rounds: list[dict]) -> None:
        ticks = sum(len(r["ticks"]) for r in rounds)
        outs = sum(r["timed_out"] for r in rounds)
        print(f"{spec}: {len(rounds)} rounds, {ticks:,} ticks, {outs} time-outs", flush=True)

    kw = {"configs": configs} if configs else {}
    try:
        data = factory3d.record_rounds(args.file, seed=args.seed, progress=progress, **kw)
    except OSError as exc:
        raise QmarlError(f"{args.file}: cannot write the recording ({exc.strerror})") from None
    n = sum(len(v) for v in data["configs"].values())
    print(f"{n} rounds recorded to {args.file} in {time.perf_counter() - t0:.0f} s")
    return 0


def compare(args: argparse.Namespace) -> int:
    import factory3d

    def progress(spec: str, found: list[str]) -> None:
        print(f"{spec}: {'identical' if not found else 'DIFFERENT'}", flush=True)

    total, problems = factory3d.compare_recording(args.file, progress=progress)
    for line in problems[:20]:
        print(line)
    verdict = "all bit-identical" if not problems else f"{len(problems)} differences"
    print(f"{total} rounds compared: {verdict}")
    return 1 if problems else 0

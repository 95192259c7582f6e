"""Training throughput with N environment workers on Ray, side by side in one run.

Trains ``--scheme`` (default proposed, the tuned config) on the XL plan (``lcd_factory_xl``,
its own 12 AMRs) with the physics cache off (every round simulated, about 1 s of physics each), K = 2
environments per update, the environments in N = 1 or N = 2 Ray workers (``--workers 1,2``),
the learner in this process. The N values alternate, ``--repeats`` times each, in one Ray
instance; each cell is the median of the repeats. Throughput counts training episodes per hour
of the training loop (environment, actor and update time; not the start of Ray or of the
workers, nor the first update, in which the workers load MuJoCo and compile kernels; it trains
``--updates`` more). The same metrics come out for every N (checked: a difference is an error).

Then it projects a 1,000-episode XL run (30-round episodes) on 1, 2, 8 and 32 workers, each on
a core of its own, from the workers' measured CPU time per environment round and the learner's
measured time per environment round (serial: it does not shrink with more workers). The column
"cores the workers got" is the workers' CPU time over the environment time: on a machine with a
free core per worker it is N; where other work holds the cores it says how many they got.

    python scripts/bench/bench_distributed.py                        # a local Ray instance, 2 CPUs
    python scripts/bench/bench_distributed.py --two-node             # starts 2 `ray start` nodes here
    python scripts/bench/bench_distributed.py --address auto         # a cluster you started
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

RAY = Path(sys.executable).with_name("ray")


def start_two_nodes(temp: str) -> str:
    """A head and a worker node on this machine (one CPU each); returns the head's address."""
    from qmarl.serve.client import free_port

    port = free_port()
    common = ["--num-cpus", "1", "--disable-usage-stats"]
    subprocess.run(
        [str(RAY), "start", "--head", "--port", str(port), "--temp-dir", temp, *common],
        check=True,
        capture_output=True,
    )
    subprocess.run(
        [str(RAY), "start", "--address", f"127.0.0.1:{port}", *common],
        check=True,
        capture_output=True,
    )
    return f"127.0.0.1:{port}"


def node_pids(temp: str) -> list[int]:
    """The processes of the nodes started with ``--temp-dir temp`` and their descendants (not
    ``ray stop``, which stops every Ray node of this user on the machine)."""
    procs = [p for p in os.listdir("/proc") if p.isdigit()]
    found = []
    for p in procs:
        try:
            with open(f"/proc/{p}/cmdline", "rb") as f:
                if temp.encode() in f.read() and int(p) != os.getpid():
                    found.append(int(p))
        except OSError:
            continue
    todo, out = list(found), set()
    while todo:
        p = todo.pop()
        if p in out:
            continue
        out.add(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return sorted(out)


def stop_nodes(temp: str) -> None:
    import signal
    import time

    pids = node_pids(temp)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        for _ in range(50):
            if not any(os.path.exists(f"/proc/{pid}") for pid in pids):
                return
            time.sleep(0.1)


def train_once(
    args, workers: int, address: str, backend: str = "ray"
) -> tuple[float, list[dict], dict]:
    """Seconds of the training loop after its first update (the workers' first rounds load
    MuJoCo and compile kernels), the metrics rows and the loop's env/actor/update split."""
    from qmarl.cli.common import env_factory
    from qmarl.config import default_config_path, load_config
    from qmarl.learn.callbacks import Callback
    from qmarl.learn.trainer import Trainer

    class Timed(Callback):
        def on_update_end(self, trainer, update, row):
            if update == 0:
                self.warm = dict(trainer.timing)
                self.pids = trainer.pool.worker_pids()
                self.cpu0 = sum(map(cpu_seconds, self.pids))
            if update + 1 == trainer.cfg.updates:
                self.cpu1 = sum(map(cpu_seconds, self.pids))

    cfg = load_config(args.config or default_config_path(args.scheme))
    cfg.scheme, cfg.updates, cfg.envs, cfg.seed = args.scheme, args.updates + 1, args.envs, 0
    cfg.workers, cfg.backend = workers, backend
    cfg.ray_address = address if backend == "ray" else ""
    env = {k: v for k, v in cfg.env.items() if k != "n_amrs"}  # the plan's own fleet
    cfg.env = env | {"scenario": args.scenario, "episode_rounds": args.rounds}
    env_fn = env_factory(cfg, physics_cache="off")
    timed = Timed()
    trainer = Trainer(cfg, env_fn, out=None, log=lambda *a: None, progress=False, callbacks=[timed])
    rows = trainer.train()
    timing = {k: v - timed.warm[k] for k, v in trainer.timing.items()}
    timing["worker_cpu"] = timed.cpu1 - timed.cpu0
    return sum(timing.values()) - timing["worker_cpu"], rows, timing


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (a worker: a Ray actor or a local one)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def nodes_used() -> int:
    import ray

    return len([n for n in ray.nodes() if n["Alive"]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", default="proposed")
    ap.add_argument("--config", help="default: the tuned configs/<scheme>.toml")
    ap.add_argument("--scenario", default="lcd_factory_xl")
    ap.add_argument("--workers", default="1,2", help="N values, alternated")
    ap.add_argument(
        "--backends",
        default="ray",
        help="ray, local or both (ray,local: local worker processes too)",
    )
    ap.add_argument("--envs", type=int, default=2, help="K environments per update")
    ap.add_argument("--updates", type=int, default=2, help="timed updates per run")
    ap.add_argument("--rounds", type=int, default=5, help="rounds per episode")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--address", default="", help="a running Ray cluster (default: a local one)")
    ap.add_argument("--two-node", action="store_true", help="start two `ray start` nodes here")
    args = ap.parse_args()
    os.environ["QMARL_PHYSICS_CACHE"] = "off"
    ns = [int(v) for v in args.workers.split(",")]
    temp = tempfile.mkdtemp(prefix="qmarl-ray-")
    address = args.address
    try:
        if args.two_node:
            address = start_two_nodes(temp)
        from qmarl.run.envpool import init_ray

        init_ray(address, num_cpus=max(ns))
        where = f"{nodes_used()} Ray node(s)" + (f" at {address}" if address else " (local)")
        warm = argparse.Namespace(**(vars(args) | {"updates": 0, "rounds": 1}))
        train_once(warm, ns[0], address)  # this process's own first update (torch) untimed
        cells = [(b, n) for b in args.backends.split(",") for n in ns]
        secs: dict[tuple, list[float]] = {c: [] for c in cells}
        splits: dict[tuple, dict] = {}
        reference = None
        for rep in range(args.repeats):
            for backend, n in cells:
                wall, rows, timing = train_once(args, n, address, backend)
                if reference is None:
                    reference = rows
                elif rows != reference:
                    raise SystemExit(f"{backend} N = {n}, repeat {rep + 1}: metrics differ")
                secs[(backend, n)].append(wall)
                splits[(backend, n)] = timing
                print(
                    f"  repeat {rep + 1}, {backend} N = {n}: {wall:.1f} s",
                    file=sys.stderr,
                    flush=True,
                )
        episodes = args.updates * args.envs
        env_rounds = episodes * args.rounds
        print(
            f"{args.scheme} on {args.scenario} (12 AMRs), cache off, K = {args.envs} "
            f"environments, {args.updates} timed updates (after one warm-up update) x "
            f"{args.rounds} rounds ({episodes} episodes, {env_rounds} environment rounds) per "
            f"run; {where}; medians of {args.repeats}, the cells alternated"
        )
        print(
            "\n| backend | env workers N | loop time [s] (runs) | env / actor / update [s], "
            "last run | cores the workers got | episodes per hour | ratio to N = 1 |"
        )
        print("|---|---|---|---|---|---|---|")
        for backend, n in cells:
            med = statistics.median(secs[(backend, n)])
            base = statistics.median(secs[(backend, ns[0])])
            t = splits[(backend, n)]
            runs = ", ".join(f"{v:.1f}" for v in secs[(backend, n)])
            print(
                f"| {backend} | {n} | {med:.1f} ({runs}) | {t['env']:.1f} / {t['actor']:.2f} / "
                f"{t['update']:.2f} | {t['worker_cpu'] / t['env']:.2f} "
                f"| {3600 * episodes / med:.0f} | {base / med:.2f}x |"
            )
        # projection: a 1,000-episode run of 30-round episodes, K = N environments, each
        # worker on a core of its own: the workers' CPU per environment round (what a free core
        # gives), and the learner's share of the loop per round, which does not parallelise
        first = cells[0][0]
        one = [secs[(first, ns[0])], splits[(first, ns[0])]]
        cpu_round = one[1]["worker_cpu"] / env_rounds
        learner_round = (one[1]["actor"] + one[1]["update"]) / env_rounds
        print(
            f"\nprojected 1,000-episode {args.scenario} run (30 rounds per episode, K = N "
            f"environments, every worker on a core of its own, the learner serial): "
            f"{cpu_round:.2f} CPU s of physics per environment round (the workers' CPU time), "
            f"{learner_round:.3f} s of learner (actor and update) per environment round"
        )
        print("\n| workers | hours |\n|---|---|")
        for n in (1, 2, 8, 32):
            print(f"| {n} | {1000 * 30 * (cpu_round / n + learner_round) / 3600:.2f} |")
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        if args.two_node:
            stop_nodes(temp)
        shutil.rmtree(temp, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Load test of the policy server: N concurrent simulated robots on loopback.

Starts ``qmarl serve RUN_DIR --processes P`` on a free loopback port, then N robots (asyncio,
keep-alive HTTP/1.1, one connection each) each send one observation to ``POST /act``, wait for
the answer and send the next, for a bounded number of rounds and seconds (closed loop: a robot
never has two requests in flight). Reports throughput, p50/p99 latency, errors, the mean batch
the server formed (from ``GET /health``) and where the CPU went during each wave: the server's
processes, this load generator, and the whole machine (other work on it included), each as a
share of all cores. Several ``--processes`` values are measured one after the other in one run.
The robots all come from one address, so the server is started with a per-client connection
limit above their number and a header timeout longer than their connecting takes.

    python scripts/bench/load_test.py RUN_DIR [--robots 6,60,600] [--processes 1,2] [--rounds 20]
        [--baseline OLD_CHECKOUT]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import subprocess
import sys
import time

import numpy as np

from qmarl.serve.client import PolicyClient, free_port

TICK = os.sysconf("SC_CLK_TCK")

try:  # the lighter event loop where installed (the serve extra): less of the cores for the robots
    from uvloop import run
except ImportError:  # pragma: no cover
    run = asyncio.run


def tree_cpu(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` and its live children."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / TICK
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except (OSError, IndexError, ValueError):
            continue
    return total


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]
    return (sum(v) - idle) / TICK, sum(v) / TICK


async def robot(
    host: str,
    port: int,
    obs: list[float],
    rounds: int,
    start: asyncio.Event,
    lat: list,
    errors: list,
    ready: list,
) -> None:
    body = json.dumps({"observation": obs}).encode()
    request = (
        f"POST /act HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode() + body
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError:
        errors.append("connect")
        return
    ready.append(1)
    await start.wait()
    deadline = start.deadline
    try:
        for _ in range(rounds):
            if time.perf_counter() > deadline:
                break
            t0 = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            lat.append(time.perf_counter() - t0)
            if b" 200 " not in head[: head.index(b"\r\n")]:
                errors.append(head.split(b"\r\n", 1)[0].decode())
    except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as exc:
        errors.append(type(exc).__name__)
    finally:
        writer.close()


async def wave(port: int, n: int, rounds: int, seconds: float) -> dict:
    rng = np.random.default_rng(n)
    lat: list[float] = []
    errors: list[str] = []
    ready: list[int] = []
    start = asyncio.Event()
    robots = [
        asyncio.create_task(
            robot(
                "127.0.0.1",
                port,
                rng.random(8).round(4).tolist(),
                rounds,
                start,
                lat,
                errors,
                ready,
            )
        )
        for _ in range(n)
    ]
    while len(ready) + len(errors) < n:  # every robot connected (keep-alive) before the clock
        await asyncio.sleep(0.01)
    t0 = time.perf_counter()
    start.deadline = t0 + seconds
    start.set()
    await asyncio.gather(*robots)
    wall = time.perf_counter() - t0
    ms = np.asarray(lat) * 1e3
    return {
        "robots": n,
        "requests": len(lat),
        "wall": wall,
        "rps": len(lat) / wall,
        "p50": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
        "p99": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
        "errors": len(errors),
    }


def start_server(
    run_dir: str, processes: int, source: str | None = None, robots: int = 1024
) -> tuple[subprocess.Popen, PolicyClient]:
    """``qmarl serve`` on a free port for up to ``robots`` robots of this machine; ``source``:
    the qmarl of another checkout (its root)."""
    port = free_port()
    cmd = [sys.executable, "-m", "qmarl", "serve", os.path.abspath(run_dir), "--port", str(port)]
    env = dict(os.environ)
    if source is None:
        cmd += ["--processes", str(processes), "--max-client-connections", str(robots + 16)]
        cmd += ["--max-connections", str(max(4096, robots + 64)), "--header-timeout", "120"]
    else:  # an older server may know neither --processes nor the limits
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [source, env.get("PYTHONPATH")]))
    # (python -m puts the working directory first on the path: run from the source's root)
    server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env=env, cwd=source)
    client = PolicyClient(f"http://127.0.0.1:{port}")
    for _ in range(600):
        try:
            if client.health().get("processes", 1) == processes:
                return server, client
        except Exception:
            if server.poll() is not None:
                raise SystemExit(f"qmarl serve exited with code {server.returncode}") from None
            time.sleep(0.2)
    server.terminate()
    raise SystemExit("qmarl serve did not answer /health within 2 minutes")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--robots", default="6,60,600")
    ap.add_argument("--processes", default="1", help="server processes, e.g. 1,2 (one run each)")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--max-seconds", type=float, default=30.0)
    ap.add_argument(
        "--baseline",
        metavar="SRC",
        help="first measure the server of another checkout (e.g. a git worktree of an older "
        "commit), one process, in the same run",
    )
    args = ap.parse_args()
    gc.freeze()  # this generator's own collector passes are no part of the server's latency
    ncpu = os.cpu_count() or 1
    print(
        f"{ncpu} cores; CPU columns are shares of all {ncpu} cores during the wave "
        "(machine: everything running on it, other work included)"
    )
    print(
        "| server processes | robots | requests | throughput [req/s] | p50 [ms] | p99 [ms] "
        "| errors | mean server batch | server CPU | server CPU per request [us] "
        "| load generator CPU | machine CPU |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    configs = [(1, args.baseline)] if args.baseline else []
    configs += [(int(v), None) for v in args.processes.split(",")]
    most = max(int(v) for v in args.robots.split(","))
    for processes, source in configs:
        server, client = start_server(args.run_dir, processes, source, most)
        label = f"{processes} (baseline)" if source else str(processes)
        port = int(client.url.rsplit(":", 1)[1])
        try:
            for n in (int(v) for v in args.robots.split(",")):
                before = client.health()
                cpu0, me0, (busy0, all0) = tree_cpu(server.pid), time.process_time(), machine_busy()
                r = run(wave(port, n, args.rounds, args.max_seconds))
                cpu1, me1, (busy1, all1) = tree_cpu(server.pid), time.process_time(), machine_busy()
                after = client.health()
                batches = after["batches"] - before["batches"]
                mean_batch = (
                    (after["observations"] - before["observations"]) / batches if batches else 0.0
                )
                share = r["wall"] * ncpu
                print(
                    f"| {label} | {n} | {r['requests']} | {r['rps']:.0f} | {r['p50']:.1f} "
                    f"| {r['p99']:.1f} | {r['errors']} | {mean_batch:.1f} "
                    f"| {100 * (cpu1 - cpu0) / share:.0f} % "
                    f"| {1e6 * (cpu1 - cpu0) / max(r['requests'], 1):.0f} "
                    f"| {100 * (me1 - me0) / share:.0f} % "
                    f"| {100 * (busy1 - busy0) / max(all1 - all0, 1e-9):.0f} % |",
                    flush=True,
                )
        finally:
            server.terminate()
            server.wait(15)


if __name__ == "__main__":
    main()

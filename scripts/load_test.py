"""Load test of the policy server: N concurrent simulated robots on loopback.

Starts ``qmarl serve RUN_DIR`` on a free loopback port, then N robots (asyncio, keep-alive
HTTP/1.1) each send one observation per decision round to ``POST /act`` for a bounded number
of rounds and seconds. Reports throughput, p50/p99 latency, errors and the mean batch size the
server formed (from ``GET /health``).

    python scripts/load_test.py RUN_DIR [--robots 6,60,600] [--rounds 20] [--max-seconds 30]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time

import numpy as np

from qmarl.client import PolicyClient, free_port


async def robot(
    host: str, port: int, obs: list[float], rounds: int, deadline: float, lat: list, errors: list
) -> None:
    body = json.dumps({"observation": obs}).encode()
    head = f"POST /act HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode()
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError:
        errors.append("connect")
        return
    try:
        for _ in range(rounds):
            if time.perf_counter() > deadline:
                break
            t0 = time.perf_counter()
            writer.write(head + body)
            await writer.drain()
            status = await reader.readline()
            length = 0
            while True:
                line = await reader.readline()
                if line in (b"\r\n", b""):
                    break
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":")[1])
            await reader.readexactly(length)
            if b" 200 " not in status:
                errors.append(status.decode().strip())
            lat.append(time.perf_counter() - t0)
    except (OSError, asyncio.IncompleteReadError) as exc:
        errors.append(type(exc).__name__)
    finally:
        writer.close()


async def wave(port: int, n: int, rounds: int, seconds: float) -> dict:
    rng = np.random.default_rng(n)
    lat: list[float] = []
    errors: list[str] = []
    deadline = time.perf_counter() + seconds
    t0 = time.perf_counter()
    await asyncio.gather(
        *(
            robot("127.0.0.1", port, rng.random(8).round(4).tolist(), rounds, deadline, lat, errors)
            for _ in range(n)
        )
    )
    wall = time.perf_counter() - t0
    ms = np.asarray(lat) * 1e3
    return {
        "robots": n,
        "requests": len(lat),
        "rps": len(lat) / wall,
        "p50": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
        "p99": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
        "errors": len(errors),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--robots", default="6,60,600")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--max-seconds", type=float, default=30.0)
    args = ap.parse_args()
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "qmarl", "serve", args.run_dir, "--port", str(port)],
        stdout=subprocess.DEVNULL,
    )
    client = PolicyClient(f"http://127.0.0.1:{port}")
    try:
        for _ in range(100):
            try:
                client.health()
                break
            except Exception:
                time.sleep(0.2)
        print(
            "| robots | requests | throughput [req/s] | p50 [ms] | p99 [ms] | errors | mean server batch |"
        )
        print("|---|---|---|---|---|---|---|")
        for n in (int(v) for v in args.robots.split(",")):
            before = client.health()
            r = asyncio.run(wave(port, n, args.rounds, args.max_seconds))
            after = client.health()
            batches = after["batches"] - before["batches"]
            mean_batch = (
                (after["observations"] - before["observations"]) / batches if batches else 0.0
            )
            print(
                f"| {n} | {r['requests']} | {r['rps']:.0f} | {r['p50']:.1f} | {r['p99']:.1f} | {r['errors']} | {mean_batch:.1f} |",
                flush=True,
            )
    finally:
        server.terminate()
        server.wait(10)


if __name__ == "__main__":
    main()

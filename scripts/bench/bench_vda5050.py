"""VDA 5050 over MQTT: the network study and the master control at scale.

``study`` plays each trained run's evaluation episodes with its policy as a VDA 5050 master
control (server execution) through the seeded link model (``factory3d.Link``), sweeping the
one-way latency (jitter 20 ms, no loss) and the message loss (latency 50 ms, jitter 20 ms), the
vehicles' default fallback (repeat the last order) and, for comparison, the on-board actor as
fallback; beside it, on-board execution (every AMR runs the shared actor itself: the network
carries no decisions, so its score is the in-process evaluation's at any latency). The
messages go through the in-memory bus (the same messages and validation as through a broker;
tests/test_vda5050.py shows both give the in-process numbers on a perfect link), so the sweep
is not slowed by a broker. Prints a table, writes the JSON and a PNG plot.

    python scripts/bench/bench_vda5050.py study --runs runs/proposed runs/comp1 ... \\
        --episodes 10 --out docs/network_study.png

``scale`` runs F factories of N AMRs (every AMR its own MQTT client) and one master control
through one broker on this machine (the embedded amqtt broker, or mosquitto with
``--broker mqtt://HOST:PORT``): messages per second, the p50/p99 wall time from a vehicle's
``state`` to its ``order`` arriving, and the CPU time of this process (vehicles, master and
the embedded broker share its one event loop) and of a mosquitto process (``--broker-pid``).

    python scripts/bench/bench_vda5050.py scale --run runs/proposed --factories 100 --rounds 5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

LATENCIES_MS = (0, 50, 80, 90, 100, 110, 150)
LOSSES = (0.0, 0.01, 0.05, 0.1, 0.2, 0.5)
# the study's evaluations trust the messages (validate=False): the same numbers (the tests
# check validation on both ends), five times faster


def _score(result: dict) -> tuple[float, float]:
    r = result["by_mode"]["greedy"]["total_reward"]
    return r["mean"], r["std"]


def study(args) -> None:
    from qmarl.cli.evaluate import evaluate_run
    from qmarl.cli.vda5050 import evaluate_vda5050

    rows, out = [], {"episodes": args.episodes, "seed": args.seed, "runs": {}}
    for run in args.runs:
        onboard = evaluate_run(run, args.episodes, args.seed, progress=False, modes=("greedy",))
        scheme = onboard["scheme"]
        entry = {"onboard": _score(onboard), "latency": {}, "loss": {}}
        fallbacks = ["repeat"] + (["onboard"] if scheme in args.onboard_fallback else [])
        for fb in fallbacks:
            for lat in LATENCIES_MS:
                link = f"latency={lat}ms,jitter={20 if lat else 0}ms,fallback={fb}"
                res = evaluate_vda5050(
                    run,
                    args.episodes,
                    args.seed,
                    link=link,
                    bus="memory",
                    modes=("greedy",),
                    validate=False,
                )
                c = res["vda5050"]["counts"]["greedy"]
                late = c["late_or_lost"] / max(1, c["late_or_lost"] + c["orders"])
                entry["latency"].setdefault(fb, []).append((lat, *_score(res), late))
                rows.append((scheme, fb, f"latency {lat} ms", *_score(res), late))
            for loss in LOSSES:
                link = f"latency=50ms,jitter=20ms,loss={loss},fallback={fb}"
                res = evaluate_vda5050(
                    run,
                    args.episodes,
                    args.seed,
                    link=link,
                    bus="memory",
                    modes=("greedy",),
                    validate=False,
                )
                c = res["vda5050"]["counts"]["greedy"]
                late = c["late_or_lost"] / max(1, c["late_or_lost"] + c["orders"])
                entry["loss"].setdefault(fb, []).append((loss, *_score(res), late))
                rows.append((scheme, fb, f"loss {loss:g} @50 ms", *_score(res), late))
        out["runs"][scheme] = entry
        print(f"{scheme}: on-board {entry['onboard'][0]:.2f}", flush=True)
    print(
        f"\n{'scheme':9s} {'fallback':9s} {'link':18s} {'score':>8s} {'std':>6s} {'late/lost':>9s}"
    )
    for scheme, fb, link, mean, std, late in rows:
        print(f"{scheme:9s} {fb:9s} {link:18s} {mean:8.2f} {std:6.2f} {100 * late:8.1f}%")
    Path(args.json).write_text(json.dumps(out, indent=1))
    plot(out, args.out)
    print(f"wrote {args.json} and {args.out}")


def plot(out: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (scheme, entry) in enumerate(out["runs"].items()):
        c = colors[j % len(colors)]
        for ax, key in zip(axes, ("latency", "loss"), strict=True):
            for fb, pts in entry[key].items():
                x, y = [p[0] for p in pts], [p[1] for p in pts]
                style = "-o" if fb == "repeat" else ":s"
                label = f"{scheme}: server" + ("" if fb == "repeat" else ", on-board fallback")
                ax.plot(x, y, style, color=c, ms=3, label=label)
            ax.axhline(entry["onboard"][0], color=c, ls="--", lw=0.8)
    axes[0].set_xlabel("one-way latency, ms (jitter 20 ms, no loss; dispatch window 200 ms)")
    axes[1].set_xlabel("message loss (latency 50 ms, jitter 20 ms)")
    axes[0].set_ylabel(f"total reward per episode (mean of {out['episodes']} greedy episodes)")
    axes[1].set_xscale("symlog", linthresh=0.01)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(
        "Server execution over VDA 5050 with a late order's fallback 'repeat the last order'; "
        "dashed: on-board execution (the same actor on the AMR)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def scale(args) -> None:
    import torch

    import factory3d
    from qmarl.cli.common import env_factory
    from qmarl.cli.vda5050 import play_mqtt
    from qmarl.run.evaluate import load_policy
    from qmarl.run.rollout import Policy
    from qmarl.vda5050 import MasterControl

    cfg, actor = load_policy(args.run)
    env_fn = env_factory(cfg, episode_rounds=args.rounds)
    twins = [
        factory3d.FleetTwin(
            env_fn(), manufacturer=f"factory{j:03d}", validate_incoming=not args.trust
        )
        for j in range(args.factories)
    ]
    policy = Policy(actor, "cpu", torch.Generator().manual_seed(1))
    decide = []
    master = MasterControl(
        {t.manufacturer: t.serials for t in twins},
        lambda obs: policy.act(obs, greedy=True),
        factory3d.MasterCodec.of_env(twins[0].env, validate_incoming=not args.trust),
        on_decision=lambda m, e, r, s: decide.append(s),
        batch=args.batch,
    )
    timings: dict = {}
    cpu0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    broker_cpu0 = _proc_cpu(args.broker_pid)
    records, counts = asyncio.run(
        play_mqtt(twins, master, [7_000_003], args.broker, timings=timings)
    )
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
    connect_s, play_s = timings["connect_s"], timings["play_s"]
    n = sum(t.n for t in twins)
    msgs = counts["vehicle_messages"] + counts["master_messages"]
    lat = np.array(timings["state_to_order_s"])
    print(
        f"{args.factories} factories x {twins[0].n} AMRs = {n} vehicles, {args.rounds} rounds, "
        f"broker {args.broker or 'embedded amqtt'}, received messages "
        + ("trusted" if args.trust else "validated")
        + (", fleets batched" if args.batch else ", one policy call per fleet")
    )
    print(f"  {'connect (all clients)':36s} {connect_s:9.2f} s")
    print(f"  {'episode wall time':36s} {play_s:9.2f} s")
    print(f"  {'messages published':36s} {msgs:9d}")
    print(f"  {'messages per second (episode)':36s} {msgs / play_s:9.0f}")
    print(f"  {'state -> order p50':36s} {1e3 * np.percentile(lat, 50):9.1f} ms")
    print(f"  {'state -> order p99':36s} {1e3 * np.percentile(lat, 99):9.1f} ms")
    print(
        f"  {'first state of a fleet -> its orders p99':36s} {1e3 * np.percentile(decide, 99):9.1f} ms"
    )
    print(f"  {'CPU of this process / wall':36s} {cpu / wall:9.2f} cores ({cpu:.1f} s)")
    if args.broker_pid:
        print(
            f"  {'CPU of the broker process':36s} {_proc_cpu(args.broker_pid) - broker_cpu0:9.1f} s"
        )
    rewards = [r["total_reward"] for fleet in records for r in fleet]
    print(f"  {'mean total reward over the factories':36s} {np.mean(rewards):9.2f}")


def _proc_cpu(pid: int | None) -> float:
    if not pid:
        return 0.0
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("study")
    s.add_argument("--runs", nargs="+", required=True)
    s.add_argument("--episodes", type=int, default=10)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--onboard-fallback", nargs="*", default=["proposed"])
    s.add_argument("--out", default="network_study.png")
    s.add_argument("--json", default="network_study.json")
    c = sub.add_parser("scale")
    c.add_argument("--run", required=True)
    c.add_argument("--factories", type=int, default=100)
    c.add_argument("--rounds", type=int, default=5)
    c.add_argument("--broker", default=None, help="mqtt://HOST:PORT (default: embedded amqtt)")
    c.add_argument("--broker-pid", type=int, default=None)
    c.add_argument(
        "--trust", action="store_true", help="skip the schema validation of received messages"
    )
    c.add_argument(
        "--batch", action="store_true", help="decide every complete fleet in one policy call"
    )
    args = p.parse_args()
    os.environ.setdefault("QMARL_PHYSICS_CACHE", "off")
    study(args) if args.what == "study" else scale(args)


if __name__ == "__main__":
    main()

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
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(
        "Server execution over VDA 5050, a late order's fallback: repeat the last order (solid) "
        "or the on-board actor (dotted); dashed: on-board execution (the same actor on the AMR)",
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


def vehicles(args) -> None:
    """The vehicles side of ``scale --split``: F factories' twins on the broker, one episode;
    prints a JSON line of what they measured."""
    import factory3d

    os.environ.setdefault("QMARL_PHYSICS_CACHE", "off")

    async def run():
        twins = [
            factory3d.FleetTwin(
                factory3d.make_env(
                    "lcd_factory", drive="abstract", n_amrs=args.n_amrs, episode_rounds=args.rounds
                ),
                manufacturer=f"factory{j:03d}",
                validate_incoming=not args.trust,
            )
            for j in range(args.factories)
        ]
        fleet = [factory3d.MqttVehicles(t, args.broker) for t in twins]
        t0 = time.perf_counter()
        for v in fleet:
            await v.connect()
        t1 = time.perf_counter()
        await asyncio.gather(*(v.episode(7_000_003) for v in fleet))
        t2 = time.perf_counter()
        lat = [x for v in fleet for x in v.latencies]
        sent = sum(v.sent for v in fleet)
        received = sum(v.received for v in fleet)
        for v in fleet:
            await v.close()
        return {
            "connect_s": t1 - t0,
            "play_s": t2 - t1,
            "latencies": lat,
            "sent": sent,
            "received": received,
            "rewards": [sum(t.rewards) for t in twins],
        }

    r0 = resource.getrusage(resource.RUSAGE_SELF)
    out = asyncio.run(run())
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    out["cpu_s"] = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
    print(json.dumps(out))


def scale_split(args) -> None:
    """``scale --split``: the master control here, the vehicles in a second process."""
    import subprocess
    import sys

    import torch

    import factory3d
    from qmarl.cli.common import env_factory
    from qmarl.run.evaluate import load_policy
    from qmarl.run.rollout import Policy
    from qmarl.vda5050 import MasterControl, MqttMaster

    cfg, actor = load_policy(args.run)
    env = env_factory(cfg, episode_rounds=args.rounds)()
    policy = Policy(actor, "cpu", torch.Generator().manual_seed(1))
    serials = [f"amr{k}" for k in range(env.n)]
    master = MasterControl(
        {f"factory{j:03d}": serials for j in range(args.factories)},
        lambda obs: policy.act(obs, greedy=True),
        factory3d.MasterCodec.of_env(env, validate_incoming=not args.trust),
        batch=args.batch,
    )

    async def run():
        client = MqttMaster(master, args.broker)
        await client.connect()
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        cmd = [sys.executable, __file__, "vehicles", "--broker", args.broker]
        cmd += ["--factories", str(args.factories), "--rounds", str(args.rounds)]
        cmd += ["--n-amrs", str(env.n)] + (["--trust"] if args.trust else [])
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=subprocess.PIPE)
        stdout, _ = await proc.communicate()
        r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0
        received, sent = client.received, client.sent
        await client.close()
        cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
        return json.loads(stdout.decode().strip().splitlines()[-1]), cpu, wall, received, sent

    broker_cpu0 = _proc_cpu(args.broker_pid)
    v, cpu, wall, received, sent = asyncio.run(run())
    lat = np.array(v["latencies"])
    n = args.factories * env.n
    msgs = v["sent"] + sent
    print(
        f"{args.factories} factories x {env.n} AMRs = {n} vehicles (a second process), "
        f"{args.rounds} rounds, broker {args.broker}, received messages "
        + ("trusted" if args.trust else "validated")
        + (", fleets batched" if args.batch else ", one policy call per fleet")
    )
    print(f"  {'vehicles connect':36s} {v['connect_s']:9.2f} s")
    print(f"  {'episode wall time':36s} {v['play_s']:9.2f} s")
    print(f"  {'messages published (both sides)':36s} {msgs:9d}")
    print(f"  {'messages per second (episode)':36s} {msgs / v['play_s']:9.0f}")
    print(f"  {'master: messages in / out':36s} {received:9d} / {sent}")
    print(f"  {'state -> order p50':36s} {1e3 * np.percentile(lat, 50):9.1f} ms")
    print(f"  {'state -> order p99':36s} {1e3 * np.percentile(lat, 99):9.1f} ms")
    print(f"  {'CPU of the master control':36s} {cpu:9.1f} s ({cpu / wall:.2f} cores)")
    print(f"  {'CPU of the vehicles process':36s} {v['cpu_s']:9.1f} s")
    if args.broker_pid:
        print(
            f"  {'CPU of the broker process':36s} {_proc_cpu(args.broker_pid) - broker_cpu0:9.1f} s"
        )
    print(f"  {'master CPU per order':36s} {1e3 * cpu / max(1, master.orders):9.2f} ms")
    print(f"  {'mean total reward over the factories':36s} {np.mean(v['rewards']):9.2f}")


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
    s.add_argument("--replot", action="store_true", help="only redraw --out from --json")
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
    c.add_argument(
        "--split", action="store_true", help="the vehicles in a second process (needs --broker)"
    )
    v = sub.add_parser("vehicles", help="(the second process of scale --split)")
    v.add_argument("--broker", required=True)
    v.add_argument("--factories", type=int, default=100)
    v.add_argument("--rounds", type=int, default=5)
    v.add_argument("--n-amrs", type=int, default=6)
    v.add_argument("--trust", action="store_true")
    args = p.parse_args()
    os.environ.setdefault("QMARL_PHYSICS_CACHE", "off")
    if args.what == "study":
        plot(json.loads(Path(args.json).read_text()), args.out) if args.replot else study(args)
    elif args.what == "vehicles":
        vehicles(args)
    elif args.split:
        if not args.broker:
            p.error("--split needs --broker mqtt://HOST:PORT (a broker of its own process)")
        scale_split(args)
    else:
        scale(args)


if __name__ == "__main__":
    main()

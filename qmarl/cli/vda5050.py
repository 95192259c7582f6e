"""``qmarl evaluate RUN --vda5050 [mqtt://HOST:PORT]``: the evaluation episodes played over
VDA 5050 (the wiring of the factory's vehicles and the learner's master control).

The factory's AMRs are the vehicles of a ``factory3d.FleetTwin`` (one MQTT client each); the
run's policy is a ``qmarl.vda5050.MasterControl`` that sees only their messages. Both talk
through a broker: one started in-process (``amqtt``) when no URL is given, else the broker at
the URL (``mqtt://[user:password@]host:port``, ``mqtts://`` with ``--tls-ca``). ``--link``
impairs the messages in the twin's time (``factory3d.Link``); with a perfect link the numbers
equal the in-process evaluation's for the same run and seed. ``bus="memory"`` plays the same
messages through an in-memory queue instead of a broker (the network study's fast path).

Each side also runs on its own (``qmarl vda5050 vehicles|master``), for a real
fleet manager driving the simulated vehicles, or a trained policy driving real vehicles.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque

from qmarl.errors import QmarlError

__all__ = ["add_vda5050_flags", "evaluate_vda5050", "play_memory", "play_mqtt", "run_vda5050"]

log = logging.getLogger("qmarl.vda5050")
EMBEDDED = "embedded"


def _episode_record(twin) -> dict:
    """What ``qmarl.run.evaluate.evaluate_policy`` records of an episode, from the twin."""
    from qmarl.metrics import TABLE4_KEYS

    ep = twin.episode_info
    return (
        {"total_reward": sum(twin.rewards)}
        | {k: float(ep[k]) for k in TABLE4_KEYS}
        | {"timeouts": ep["timeouts"]}
    )


def play_memory(twins: list, master, seeds: list[int]) -> list[list[dict]]:
    """Play one episode per seed on every twin, their messages (JSON bytes) going through an
    in-memory queue to ``master`` and back, in the order they were sent."""
    by_maker = {t.manufacturer: t for t in twins}
    encode = master.codec.encode
    records: list[list[dict]] = [[] for _ in twins]
    queue = deque(o for t in twins for k in range(t.n) for o in t.connect_messages(k))
    for seed in seeds:
        for twin in twins:
            queue.extend(twin.reset(seed))
        while queue:
            out = queue.popleft()
            answers = master.handle(out.topic, encode(out.message))
            if not queue:  # a batching master control decides once the bus is quiet
                answers += master.flush()
            for topic, order in answers:
                twin = by_maker[topic.split("/")[2]]
                queue.extend(twin.handle(topic, encode(order)))
        for j, twin in enumerate(twins):
            if not twin.done:
                raise QmarlError(f"vda5050: {twin.manufacturer}'s episode stalled (no orders)")
            records[j].append(_episode_record(twin))
    return records


async def play_mqtt(
    twins: list,
    master,
    seeds: list[int],
    url: str | None,
    qos: int = 0,
    cafile=None,
    timings: dict | None = None,
) -> tuple[list[list[dict]], dict]:
    """As :func:`play_memory`, through an MQTT broker (``url``; None: an embedded one).
    Returns the records and message counts. ``timings`` (how, not what: never part of a
    result) gets ``connect_s`` and ``play_s`` (wall seconds connecting every client, playing
    the episodes) and ``state_to_order_s``: every vehicle's wall seconds from its ``state``
    to its ``order``."""
    import factory3d
    from qmarl.vda5050 import EmbeddedBroker, MqttMaster

    async def play(broker_url: str):
        mqtt_master = MqttMaster(master, broker_url, qos, cafile)
        vehicles = [
            factory3d.MqttVehicles(t, broker_url, qos, cafile, round_timeout=120.0) for t in twins
        ]
        try:
            t0 = time.perf_counter()
            await mqtt_master.connect()
            for v in vehicles:
                await v.connect()
            t1 = time.perf_counter()
            records: list[list[dict]] = [[] for _ in twins]
            for seed in seeds:
                await asyncio.gather(*(v.episode(seed) for v in vehicles))
                for j, twin in enumerate(twins):
                    records[j].append(_episode_record(twin))
            counts = {
                "vehicle_messages": sum(v.sent for v in vehicles),
                "master_messages": mqtt_master.sent,
            }
            if timings is not None:
                timings["connect_s"], timings["play_s"] = t1 - t0, time.perf_counter() - t1
                timings["state_to_order_s"] = [x for v in vehicles for x in v.latencies]
            return records, counts
        finally:
            for v in vehicles:
                await v.close()
            await mqtt_master.close()

    if url is None:
        async with EmbeddedBroker() as embedded:
            return await play(embedded)
    return await play(url)


def _check_url(url: str, flag: str = "--vda5050") -> str:
    if not url.startswith(("mqtt://", "mqtts://")):
        raise QmarlError(f"{flag} {redact(url)!r}: give mqtt://HOST:PORT (mqtts:// for TLS)")
    return url


def redact(url: str) -> str:
    """``url`` with its password (``mqtt://user:password@host``) replaced by ``***``."""
    scheme, sep, rest = url.partition("://")
    creds, at, host = rest.rpartition("@")
    if not sep or not at or ":" not in creds:
        return url
    return f"{scheme}://{creds.split(':', 1)[0]}:***@{host}"


def evaluate_vda5050(
    run_dir: str,
    episodes: int,
    seed: int,
    broker: str | None = EMBEDDED,
    link: str | None = None,
    device: str = "cpu",
    modes: tuple[str, ...] = ("greedy", "sampled"),
    tls_ca: str | None = None,
    qos: int = 0,
    bus: str = "mqtt",
    policy_url: str | None = None,
    token: str | None = None,
    policy_ca: str | None = None,
    validate: bool = True,
    **env_kwargs,
) -> dict:
    """``qmarl evaluate``'s result for ``run_dir`` with every episode played over VDA 5050.

    ``broker``: ``"embedded"`` (an in-process amqtt broker) or an ``mqtt://`` URL; ``link``
    a ``factory3d.Link`` text (``"latency=50ms,jitter=20ms,loss=0.05"``); ``bus="memory"``
    skips the broker. The result has the keys of the in-process evaluation (same numbers for
    a perfect link) plus ``vda5050``: the broker, the link and what the vehicles counted.
    ``policy_url`` (a ``qmarl serve`` server, bearer ``token``, CA ``policy_ca``) makes the
    master control ask that server for its decisions (greedy, as the server answers).
    ``validate=False`` trusts the messages instead of checking them against the schemas (the
    same numbers, faster: for sweeps over messages this toolkit built itself).
    """
    import torch

    import factory3d
    from qmarl.cli.common import env_factory, sizes_of_env
    from qmarl.run.evaluate import EVAL_SEED_OFFSET, load_policy, summarize
    from qmarl.run.rollout import Policy
    from qmarl.vda5050 import MasterControl

    try:
        link_model = factory3d.Link.parse(link)
    except factory3d.LinkError as exc:
        raise QmarlError(str(exc)) from None
    url = None if broker in (None, EMBEDDED) else _check_url(broker)

    sizes_of = sizes_of_env(**env_kwargs)

    cfg, actor = load_policy(run_dir, sizes_of=sizes_of, device=device)
    if getattr(actor, "plans", False):
        raise QmarlError(
            f"--vda5050: {cfg.scheme} plans by looking ahead in the simulator, which a master "
            "control cannot do"
        )
    env = env_factory(cfg, **env_kwargs)()
    remote = None
    if policy_url:
        from qmarl.serve.client import PolicyClient

        client = PolicyClient(policy_url, token, cafile=policy_ca)
        meta = client.policy()  # QmarlError when it cannot be reached or refuses the token
        agent = env.possible_agents[0]
        need = (env.observation_space(agent).shape[0], env.action_space(agent).n)
        if (meta.get("observation_dim"), meta.get("actions")) != need:
            env.close()
            raise QmarlError(f"{policy_url}: the served policy does not fit this factory {need}")
        remote, modes = client.actions, ("greedy",)
    onboard_policy = Policy(actor, device, torch.Generator().manual_seed(seed + 2))
    seeds = [EVAL_SEED_OFFSET + seed * 1009 + e for e in range(episodes)]
    by_mode, stats = {}, {}
    try:
        for mode in modes:
            greedy = mode == "greedy"
            twin = factory3d.FleetTwin(
                env,
                link_model,
                onboard=lambda obs: onboard_policy.act(obs, greedy=True),
                validate_incoming=validate,
            )
            policy = Policy(actor, device, torch.Generator().manual_seed(seed + 1))
            master = MasterControl(
                {twin.manufacturer: twin.serials},
                remote
                or (lambda obs, policy=policy, greedy=greedy: policy.act(obs, greedy=greedy)),
                factory3d.MasterCodec.of_env(env, validate_incoming=validate),
                paper=cfg.env.get("observation") == "paper",
            )
            if bus == "memory":
                records, counts = play_memory([twin], master, seeds), {}
            else:
                try:
                    records, counts = asyncio.run(
                        play_mqtt([twin], master, seeds, url, qos, tls_ca)
                    )
                except (OSError, ConnectionError) as exc:
                    raise QmarlError(f"--vda5050: cannot reach the broker: {exc}") from None
                except Exception as exc:
                    if type(exc).__name__ in ("ConnectError", "ClientError"):
                        raise QmarlError(f"--vda5050 {redact(broker)}: {exc}") from None
                    raise
            by_mode[mode] = summarize(records[0])
            s = twin.stats
            stats[mode] = {
                "orders": s.orders,
                "late_or_lost": s.late,
                "rejected": s.rejected,
                "fallbacks": s.fallbacks,
                "rounds": s.rounds,
                "master_rejected": master.rejected,
            } | counts
    finally:
        env.close()
    return {
        "run": str(run_dir),
        "policy": policy_url or "in-process",
        "scheme": cfg.scheme,
        "scenario": cfg.scenario,
        "episodes": episodes,
        "modes": list(modes),
        "device": {"noise": None, "shots": None},
        "metrics": by_mode[modes[0]],
        "by_mode": by_mode,
        "vda5050": {
            "broker": "memory" if bus == "memory" else redact(url or EMBEDDED),
            "link": link_model.describe(),
            "counts": stats,
        },
    }


def link_summary(result: dict) -> str:
    """One line: what went over the link."""
    v = result["vda5050"]
    counts = next(iter(v["counts"].values()))
    lk = v["link"]
    return (
        f"VDA 5050 via {v['broker']}: link latency {lk['latency_ms']:g} ms, jitter "
        f"{lk['jitter_ms']:g} ms, loss {lk['loss']:g}, deadline {lk['deadline_ms']:g} ms, "
        f"fallback {lk['fallback']}; {counts['orders']} orders on time, "
        f"{counts['late_or_lost']} late or lost, {counts['rejected']} rejected"
    )


def add_vda5050_flags(p) -> None:
    """``--vda5050 [URL]``, ``--link``, ``--mqtt-ca`` and ``--qos`` on ``qmarl evaluate``."""
    p.add_argument(
        "--vda5050",
        nargs="?",
        const=EMBEDDED,
        default=None,
        metavar="mqtt://HOST:PORT",
        help="play the episodes over VDA 5050: the AMRs as vehicles, the policy as master "
        "control, through the broker at the URL (mqtt://[user:password@]host:port, mqtts:// "
        "for TLS) or, without one, a broker started in-process",
    )
    p.add_argument(
        "--link",
        default=None,
        help="impair the messages between vehicles and master control, seeded, in the twin's "
        "time: latency=50ms,jitter=20ms,loss=0.05[,deadline=200ms][,fallback=repeat|rule|onboard]"
        "[,seed=0] (implies --vda5050; docs/network.md)",
    )
    p.add_argument(
        "--mqtt-ca", default=None, help="CA certificates (PEM) of an mqtts:// broker's certificate"
    )
    p.add_argument(
        "--qos",
        type=int,
        choices=[0, 1],
        default=0,
        help="MQTT QoS of orders and states (default 0)",
    )


def run_vda5050(args, print_table) -> int:
    """``qmarl evaluate --vda5050``: print the table (``print_table(result)``) or the JSON of
    :func:`evaluate_vda5050`."""
    import json

    from qmarl.cli.common import physics_cache_kwargs
    from qmarl.cli.serve import read_token

    logging.getLogger("amqtt").setLevel(logging.ERROR)  # its per-client chatter; errors are ours

    for flag in ("noise", "shots", "scenario"):
        if getattr(args, flag, None) is not None:
            raise QmarlError(f"--vda5050 does not combine with --{flag}")
    result = evaluate_vda5050(
        args.run_dir,
        args.episodes,
        args.seed,
        broker=args.vda5050 or EMBEDDED,
        link=args.link,
        device=args.device,
        modes=("greedy", "sampled") if args.mode == "both" else (args.mode,),
        tls_ca=args.mqtt_ca,
        qos=args.qos,
        policy_url=args.policy_url,
        token=read_token(args.token_file),
        policy_ca=args.tls_ca,
        **physics_cache_kwargs(args),
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
        print(link_summary(result))
    return 0


# -- the two sides on their own: a real fleet manager, or real vehicles -------------------------------
async def run_vehicles(
    scenario: str,
    broker: str,
    episodes: int,
    seed: int,
    drive: str = "abstract",
    n_amrs: int | None = None,
    manufacturer: str = "qmarl-factory",
    link: str | None = None,
    round_timeout: float = 3600.0,
    cafile: str | None = None,
) -> list[dict]:
    """The factory's AMRs as VDA 5050 vehicles on ``broker`` for an outside master control:
    ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...), each round driven when the
    orders come. Returns each episode's totals."""
    import factory3d

    kw = {"n_amrs": n_amrs} if n_amrs else {}
    env = factory3d.make_env(scenario, drive=drive, **kw)
    twin = factory3d.FleetTwin(env, factory3d.Link.parse(link), manufacturer=manufacturer)
    vehicles = factory3d.MqttVehicles(twin, broker, cafile=cafile, round_timeout=round_timeout)
    out = []
    try:
        await vehicles.connect()
        for e in range(episodes):
            await vehicles.episode(seed + e)
            out.append(_episode_record(twin))
            print(f"episode {e} (seed {seed + e}): total reward {out[-1]['total_reward']:.3f}")
    finally:
        await vehicles.close()
        env.close()
    return out


async def run_master(
    run_dir: str,
    broker: str,
    manufacturer: str = "qmarl-factory",
    serials: list[str] | None = None,
    cafile: str | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """``run_dir``'s policy as the master control of the vehicles ``serials`` (default
    ``amr0``...) of ``manufacturer`` on ``broker``, until ``stop`` is set (or for ever)."""
    import torch

    import factory3d
    from qmarl.cli.common import env_factory
    from qmarl.run.evaluate import load_policy
    from qmarl.run.rollout import Policy
    from qmarl.vda5050 import MasterControl, MqttMaster

    cfg, actor = load_policy(run_dir)
    env = env_factory(cfg)()
    serials = serials or [f"amr{k}" for k in range(env.n)]
    policy = Policy(actor, "cpu", torch.Generator().manual_seed(1))
    master = MasterControl(
        {manufacturer: serials},
        lambda obs: policy.act(obs, greedy=True),
        factory3d.MasterCodec.of_env(env),
        paper=cfg.env.get("observation") == "paper",
    )
    env.close()
    client = MqttMaster(master, broker, cafile=cafile)
    await client.connect()
    try:
        await (stop or asyncio.Event()).wait()
    finally:
        await client.close()


def _add_sides(sub) -> None:
    """The ``vehicles`` and ``master`` subcommands (one side only) on ``sub``."""
    v = sub.add_parser("vehicles", help="the factory's AMRs as VDA 5050 vehicles")
    v.add_argument("--broker", required=True, metavar="mqtt://HOST:PORT")
    v.add_argument("--scenario", default="lcd_factory")
    v.add_argument("--drive", default="abstract", help="abstract, planar or wheels")
    v.add_argument("--n-amrs", type=int, default=None)
    v.add_argument("--episodes", type=int, default=1)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--link", default=None)
    v.add_argument(
        "--round-timeout", type=float, default=3600.0, help="wall seconds (default 3600)"
    )
    m = sub.add_parser("master", help="a trained run's policy as master control")
    m.add_argument("run_dir")
    m.add_argument("--broker", required=True, metavar="mqtt://HOST:PORT")
    m.add_argument("--serials", default=None, help="the vehicles, comma-separated (default amr0..)")
    for q in (v, m):
        q.add_argument("--manufacturer", default="qmarl-factory")
        q.add_argument("--mqtt-ca", default=None, help="CA certificates of an mqtts:// broker")
        q.set_defaults(run=run_side)


def register(sub) -> None:
    """``qmarl vda5050 vehicles|master``: one side of VDA 5050 on a broker of your own."""
    p = sub.add_parser(
        "vda5050",
        help="one side of VDA 5050 on your broker: the simulated vehicles, or the policy",
        description="One side only, on a broker of your own: `vehicles` (the factory's AMRs, for "
        "a real fleet manager) or `master` (a trained run's policy, for real vehicles).",
    )
    _add_sides(p.add_subparsers(dest="side", metavar="SIDE", required=True))


def run_side(args) -> int:
    """Run the side ``args.side`` until its episodes end (vehicles) or it is stopped."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        if args.side == "vehicles":
            asyncio.run(
                run_vehicles(
                    args.scenario,
                    _check_url(args.broker, "--broker"),
                    args.episodes,
                    args.seed,
                    args.drive,
                    args.n_amrs,
                    args.manufacturer,
                    args.link,
                    args.round_timeout,
                    args.mqtt_ca,
                )
            )
        else:
            serials = args.serials.split(",") if args.serials else None
            asyncio.run(
                run_master(
                    args.run_dir,
                    _check_url(args.broker, "--broker"),
                    args.manufacturer,
                    serials,
                    args.mqtt_ca,
                )
            )
    except KeyboardInterrupt:
        return 130
    return 0

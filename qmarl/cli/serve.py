"""``qmarl serve``: serve a trained run's actor over HTTP (FastAPI + uvicorn, extra ``serve``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from qmarl.errors import QmarlError

MAX_PROCESSES = 64
MAX_RESTARTS = 10  # per server process, before qmarl serve gives up


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a trained policy over HTTP to the AMRs")
    p.add_argument("run_dir", help="a run directory written by qmarl train")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--token-file", default=None, help="require 'Authorization: Bearer <token>' from this file"
    )
    p.add_argument(
        "--max-batch", type=int, default=1024, help="largest batch of observations per forward"
    )
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait to fill a batch")
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help=f"server processes behind the one port (SO_REUSEPORT), each batching the requests "
        f"of its connections; 1..{MAX_PROCESSES} (default 1)",
    )
    p.set_defaults(run=run)


def read_token(path: str | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise QmarlError(f"{path}: token file not found")
    token = p.read_text().strip()
    if not token or any(c.isspace() for c in token):
        raise QmarlError(f"{path}: the token must be one non-empty word")
    return token


def load_served(run_dir: str, device: str = "cpu"):
    """``(actor, meta, decode, agents)`` of a run directory: what :func:`create_app` serves."""
    from qmarl import __version__
    from qmarl.cli.common import env_factory
    from qmarl.evaluate import load_policy
    from qmarl.nets import count_parameters
    from qmarl.runlog import checkpoint_updates, load_checkpoint

    cfg, actor = load_policy(run_dir, device=device)
    env = env_factory(cfg)()
    agent0 = env.possible_agents[0]
    space = env.observation_space(agent0)
    names = [w.name for w in env.scenario.warehouses]

    def decode(a: int) -> dict:
        i, qty, q = env.decode_action(a)
        return {"warehouse": names[i], "quantity_kg": qty, "quality_control": bool(q)}

    state = load_checkpoint(Path(run_dir) / "checkpoint.pt")
    meta = {
        "version": __version__,
        "run_id": f"{Path(run_dir).resolve().name}@update{checkpoint_updates(state)}",
        "scheme": cfg.scheme,
        "scenario": cfg.scenario,
        "agents": list(env.possible_agents),
        "observation_dim": int(space.shape[0]),
        "observation_low": float(space.low.min()),
        "observation_high": float(space.high.max()),
        "actions": int(env.action_space(agent0).n),
        "parameters": count_parameters(actor),
        "circuit": actor.vqc.summary() if hasattr(actor, "vqc") else None,
    }
    return actor, meta, decode, list(env.possible_agents)


def listen(host: str, port: int, reuse_port: bool):
    """A listening TCP socket on ``host:port`` (SO_REUSEPORT: several may share the port)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise QmarlError(f"--host {host!r}: cannot resolve it ({exc.strerror})") from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind(addr)
        sock.listen(4096)
    except OSError as exc:
        sock.close()
        raise QmarlError(f"cannot listen on {host}:{port} ({exc.strerror})") from None
    sock.set_inheritable(True)
    return sock


def _serve(app, sock) -> None:
    import gc

    import uvicorn

    from qmarl.serve import fast_protocol

    config = uvicorn.Config(
        app.state.asgi,
        log_level="warning",
        limit_concurrency=2048,
        access_log=False,
        server_header=False,
        proxy_headers=False,
        http=fast_protocol(app),
    )
    # the objects built so far (torch, the factory, the app) live as long as the server: keep
    # them out of the cyclic collector, whose full passes over them were the latency tail
    gc.collect()
    gc.freeze()
    uvicorn.Server(config).run(sockets=[sock])


def _serve_child(served, args, token, stats, slot, sock) -> None:
    import signal

    from qmarl.serve import create_app

    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the supervisor's handlers
    signal.signal(signal.SIGINT, signal.default_int_handler)

    actor, meta, decode, agents = served
    app = create_app(
        actor,
        meta,
        decode,
        agents,
        token,
        args.device,
        args.max_batch,
        args.max_wait_ms,
        stats=stats,
        slot=slot,
    )
    _serve(app, sock)


def _supervise(served, args, token, socks) -> None:
    """Fork one server process per socket; restart one that dies (killed, crashed), stop all on
    SIGTERM or SIGINT, or when one exits cleanly (it was asked to stop)."""
    import multiprocessing as mp
    import signal
    import sys
    from multiprocessing.connection import wait

    from qmarl.serve import shared_stats

    ctx = mp.get_context("fork")
    stats = shared_stats(len(socks))

    def start(k: int):
        p = ctx.Process(target=_serve_child, args=(served, args, token, stats, k, socks[k]))
        p.start()
        return p

    procs = {k: start(k) for k in range(len(socks))}
    restarts = dict.fromkeys(procs, 0)
    stopping = False

    def stop(*_):
        nonlocal stopping
        stopping = True
        for p in procs.values():
            if p.is_alive():
                p.terminate()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        while not stopping:
            wait([p.sentinel for p in procs.values()], timeout=1.0)
            for k, p in list(procs.items()):
                if stopping or p.is_alive():
                    continue
                if p.exitcode == 0:  # a clean exit: the process was asked to stop (Ctrl-C)
                    stop()
                    break
                if restarts[k] >= MAX_RESTARTS:
                    stop()
                    raise QmarlError(
                        f"server process {k} exited with code {p.exitcode} after "
                        f"{MAX_RESTARTS} restarts; stopped"
                    )
                restarts[k] += 1
                print(f"server process {k} exited (code {p.exitcode}); restarted", file=sys.stderr)
                procs[k] = start(k)
    except KeyboardInterrupt:
        stop()
    finally:
        for p in procs.values():
            p.join(10)
            if p.is_alive():
                p.kill()


def run(args: argparse.Namespace) -> int:
    from importlib.util import find_spec

    if find_spec("uvicorn") is None or find_spec("fastapi") is None:
        raise QmarlError(
            "qmarl serve needs FastAPI and uvicorn: pip install 'qmarl-factory[serve]'"
        )
    if not 0 < args.port < 65536:
        raise QmarlError(f"--port must be in 1..65535, got {args.port}")
    if not 1 <= args.processes <= MAX_PROCESSES:
        raise QmarlError(f"--processes must be in 1..{MAX_PROCESSES}, got {args.processes}")
    token = read_token(args.token_file)
    served = load_served(args.run_dir, args.device)
    if args.processes > 1:  # the port must be free, not another server's SO_REUSEPORT group
        listen(args.host, args.port, False).close()
    socks = [listen(args.host, args.port, args.processes > 1) for _ in range(args.processes)]
    print(
        f"serving {args.run_dir} on http://{args.host}:{args.port} with {args.processes} "
        "process(es) (POST /act, /act_batch; GET /policy, /health)",
        flush=True,
    )
    if args.processes == 1:
        from qmarl.serve import create_app

        actor, meta, decode, agents = served
        app = create_app(
            actor, meta, decode, agents, token, args.device, args.max_batch, args.max_wait_ms
        )
        _serve(app, socks[0])
    else:
        _supervise(served, args, token, socks)
    return 0

"""``qmarl serve``: serve a trained run's actor over HTTP(S) (FastAPI + httptools, extra ``serve``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qmarl import __version__
from qmarl.cli.common import env_factory
from qmarl.errors import QmarlError
from qmarl.serve.limits import Limits  # a dataclass (qmarl.serve loads its modules on first use)

MAX_PROCESSES = 64
MAX_RESTARTS = 10  # per server process, before qmarl serve gives up
MIN_TOKEN_LENGTH = 16


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a trained policy over HTTP to the AMRs")
    p.add_argument("run_dir", help="a run directory written by qmarl train")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--token-file",
        default=None,
        help=f"require 'Authorization: Bearer <token>' on every path (the docs too), the token "
        f"from this file: one word of at least {MIN_TOKEN_LENGTH} printable ASCII characters",
    )
    p.add_argument("--tls-cert", default=None, help="serve HTTPS: this PEM certificate (chain)")
    p.add_argument("--tls-key", default=None, help="the PEM private key of --tls-cert")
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
    d = Limits()
    p.add_argument(
        "--header-timeout",
        type=float,
        default=d.header_timeout,
        help="seconds a connection has to send a request's headers (from opening, or from its "
        f"previous answer), and then its body; then it is closed (default {d.header_timeout:g})",
    )
    p.add_argument(
        "--max-body-bytes",
        type=int,
        default=d.max_body_bytes,
        help=f"largest request body, counted as it arrives; 413 past it (default {d.max_body_bytes})",
    )
    p.add_argument(
        "--max-connections",
        type=int,
        default=d.max_connections,
        help=f"open connections per server process (default {d.max_connections})",
    )
    p.add_argument(
        "--max-client-connections",
        type=int,
        default=d.max_client_connections,
        help="open connections from one client address per server process "
        f"(default {d.max_client_connections})",
    )
    p.add_argument(
        "--shutdown-timeout",
        type=float,
        default=d.shutdown_timeout,
        help="seconds answers in progress get on SIGTERM before the connections close "
        f"(default {d.shutdown_timeout:g})",
    )
    p.set_defaults(run=run)


def read_token(path: str | None, min_length: int = 1) -> str | None:
    """The bearer token in file ``path`` (one word of printable ASCII), or None without one."""
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise QmarlError(f"{path}: token file not found")
    token = p.read_text().strip()
    if not token or any(c.isspace() for c in token):
        raise QmarlError(f"{path}: the token must be one non-empty word")
    if not (token.isascii() and token.isprintable()):
        raise QmarlError(f"{path}: the token must be printable ASCII (it goes in an HTTP header)")
    if len(token) < min_length:
        raise QmarlError(
            f"{path}: the token has {len(token)} characters, it needs at least {min_length} "
            "characters (e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')"
        )
    return token


def tls_context(cert: str | None, key: str | None):
    """The server's TLS context of a PEM certificate and key, or None for plain HTTP."""
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise QmarlError("--tls-cert and --tls-key go together")
    import ssl

    for path in (cert, key):
        if not Path(path).is_file():
            raise QmarlError(f"{path}: not found")
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        reason = getattr(exc, "reason", None) or exc.strerror or str(exc)
        raise QmarlError(
            f"{cert}, {key}: cannot load them as a TLS certificate and its key ({reason})"
        ) from None
    return ctx


def exposure_warnings(host: str, token: str | None, tls) -> list[str]:
    """What to warn of when ``host`` is reachable from beyond this machine."""
    import ipaddress
    import socket

    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        loopback = all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)
    except (socket.gaierror, ValueError):
        return []  # listen() says what is wrong with it
    if loopback:
        return []
    if token is None:
        return [
            f"--host {host} is not loopback and there is no --token-file: anyone who can reach "
            "the port can ask the policy"
        ]
    if tls is None:
        return [
            f"--host {host} is not loopback and there is no --tls-cert: the bearer token "
            "crosses the network in clear text"
        ]
    return []


def server_limits(args: argparse.Namespace):
    """The server's :class:`~qmarl.serve.limits.Limits` of the command line, each checked."""
    for flag, value, low in [
        ("--header-timeout", args.header_timeout, 0.0),
        ("--max-body-bytes", args.max_body_bytes, 0),
        ("--max-connections", args.max_connections, 0),
        ("--max-client-connections", args.max_client_connections, 0),
    ]:
        if not value > low:  # NaN too
            raise QmarlError(f"{flag} must be > {low:g}, got {value}")
    if not args.shutdown_timeout >= 0:
        raise QmarlError(f"--shutdown-timeout must be >= 0, got {args.shutdown_timeout}")
    return Limits(
        max_body_bytes=args.max_body_bytes,
        header_timeout=args.header_timeout,
        max_connections=args.max_connections,
        max_client_connections=args.max_client_connections,
        shutdown_timeout=args.shutdown_timeout,
    )


def load_served(run_dir: str, device: str = "cpu"):
    """``(actor, meta, decode, agents)`` of a run directory: what :func:`create_app` serves."""
    # torch: loaded when a run is served, not for qmarl --help
    from qmarl.models.nets import count_parameters
    from qmarl.run.evaluate import load_policy
    from qmarl.run.rundir import checkpoint_updates, load_checkpoint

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


def _serve(app, sock, limits, tls) -> None:
    import gc

    from qmarl.serve.server import serve  # asyncio, ssl, httptools (serve extra): not for --help

    # the objects built so far (torch, the factory, the app) live as long as the server: keep
    # them out of the cyclic collector, whose full passes over them were the latency tail
    gc.collect()
    gc.freeze()
    serve(app.state.asgi, sock, limits, tls)


def _app(served, args, token, stats=None, slot: int = 0):
    from qmarl.serve.app import create_app  # FastAPI (serve extra), torch: not for --help

    actor, meta, decode, agents = served
    return create_app(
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
        max_body_bytes=args.max_body_bytes,
    )


def _serve_child(served, args, token, limits, tls, stats, slot, sock) -> None:
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the supervisor's (the server sets its own)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _serve(_app(served, args, token, stats, slot), sock, limits, tls)


def _supervise(served, args, token, limits, tls, socks) -> None:
    """Fork one server process per socket; restart one that dies (killed, crashed), stop all on
    SIGTERM or SIGINT, or when one exits cleanly (it was asked to stop)."""
    import multiprocessing as mp
    import signal
    from multiprocessing.connection import wait

    from qmarl.serve.batcher import shared_stats  # torch: not for --help

    ctx = mp.get_context("fork")
    stats = shared_stats(len(socks))

    def start(k: int):
        p = ctx.Process(
            target=_serve_child, args=(served, args, token, limits, tls, stats, k, socks[k])
        )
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
        for p in procs.values():  # each has limits.shutdown_timeout to finish its answers
            p.join(limits.shutdown_timeout + 5)
            if p.is_alive():
                p.kill()


def _file_limit(limits) -> None:
    """Raise this process's open-file limit to what ``limits`` may hold, or say it cannot."""
    import resource

    want = limits.max_connections + 256  # the connections, and torch's and the logs' files
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        if new < want:
            _warn(
                f"the open-file limit ({hard}) holds fewer than --max-connections "
                f"{limits.max_connections}: connections beyond it wait to be accepted"
            )


def _warn(message: str) -> None:
    print(f"qmarl serve: warning: {message}", file=sys.stderr, flush=True)


def _log_to_stderr() -> None:
    """The server's own log lines (refused connections, internal errors) as one-liners."""
    import logging

    class OneLine(logging.Formatter):
        def format(self, record: logging.LogRecord) -> str:
            return f"qmarl serve: {record.levelname.lower()}: {record.getMessage()}"

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(OneLine())
    log = logging.getLogger("qmarl.serve")
    log.addHandler(handler)
    log.setLevel(logging.WARNING)
    log.propagate = False


def run(args: argparse.Namespace) -> int:
    from importlib.util import find_spec

    if find_spec("httptools") is None or find_spec("fastapi") is None:
        raise QmarlError(
            "qmarl serve needs FastAPI and httptools: pip install 'qmarl-factory[serve]'"
        )
    if not 0 < args.port < 65536:
        raise QmarlError(f"--port must be in 1..65535, got {args.port}")
    if not 1 <= args.processes <= MAX_PROCESSES:
        raise QmarlError(f"--processes must be in 1..{MAX_PROCESSES}, got {args.processes}")
    limits = server_limits(args)
    token = read_token(args.token_file, MIN_TOKEN_LENGTH)
    tls = tls_context(args.tls_cert, args.tls_key)
    for warning in exposure_warnings(args.host, token, tls):
        _warn(warning)
    served = load_served(args.run_dir, args.device)
    if args.processes > 1:  # the port must be free, not another server's SO_REUSEPORT group
        listen(args.host, args.port, False).close()
    socks = [listen(args.host, args.port, args.processes > 1) for _ in range(args.processes)]
    _file_limit(limits)
    _log_to_stderr()
    scheme = "http" if tls is None else "https"
    print(
        f"serving {args.run_dir} on {scheme}://{args.host}:{args.port} with {args.processes} "
        "process(es) (POST /act, /act_batch; GET /policy, /health)",
        flush=True,
    )
    if args.processes == 1:
        _serve(_app(served, args, token), socks[0], limits, tls)
    else:
        _supervise(served, args, token, limits, tls, socks)
    return 0

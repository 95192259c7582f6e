"""A small HTTP/1.1 server for an ASGI app, with the limits a plant network needs.

It parses with httptools (llhttp, through its public parser API) and runs on asyncio (uvloop
where installed); every limit holds on what arrives, whether a request is well-formed or not:

* a connection must send a request's headers within ``header_timeout`` seconds of opening (or
  of its previous answer), then its body within as long again; else it is closed, with a 408
  if a request had begun. Idle, trickling and half-sent connections do not pile up;
* at most ``max_connections`` connections, ``max_client_connections`` of them from one
  address; one beyond either is closed as it is accepted, before any TLS handshake;
* a body is counted as it arrives, whatever its framing (``Content-Length`` or chunked), and
  refused with a 413 past ``max_body_bytes``; a request line and headers past
  ``max_header_bytes`` get a 431;
* one request of a connection at a time: a pipelined one waits with the reading paused, and so
  does a connection whose answers the client does not read;
* SIGTERM or SIGINT: stop accepting, close every connection that is not being answered, give
  those that are ``shutdown_timeout`` seconds to finish, close the rest, return.

The app gets the whole body in its first ``receive``; an answer sent as one body goes out in
one write with its status line and headers. No lifespan events, WebSockets or HTTP/2.

Here is the server's life: accepting, counting and refusing connections, and the shutdown. One
connection's parsing, its time and size limits and its answers are :mod:`qmarl.serve.connection`.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import socket
import ssl
import time

from qmarl.serve.connection import Connection, httptools  # httptools: None without the extra
from qmarl.serve.limits import Limits

__all__ = ["Limits", "serve"]

log = logging.getLogger("qmarl.serve")

LOG_EVERY = 10.0  # seconds between two warnings about refused connections


def serve(
    app, sock: socket.socket, limits: Limits | None = None, tls: ssl.SSLContext | None = None
) -> None:
    """Serve the ASGI ``app`` on the listening ``sock`` (over TLS with ``tls``) until SIGTERM
    or SIGINT, within ``limits`` (default :class:`Limits`)."""
    if httptools is None:  # pragma: no cover
        raise RuntimeError("the policy server needs httptools (the serve extra)")
    try:
        import uvloop

        runner = asyncio.Runner(loop_factory=uvloop.new_event_loop)
    except ImportError:  # pragma: no cover - uvloop is in the serve extra
        runner = asyncio.Runner()
    with runner:
        runner.run(_serve(app, sock, limits or Limits(), tls))


async def _serve(app, sock: socket.socket, limits: Limits, tls: ssl.SSLContext | None) -> None:
    loop = asyncio.get_running_loop()
    server = _Server(app, limits, tls)
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    sock.setblocking(False)
    accepting = loop.create_task(server.accept(sock))
    try:
        await stop.wait()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        server.stopping = True
        accepting.cancel()
        sock.close()
        for conn in list(server.connections):
            conn.shutdown()
        deadline = loop.time() + limits.shutdown_timeout
        while server.connections and loop.time() < deadline:
            await asyncio.sleep(0.05)
        for conn in list(server.connections):
            conn.abort()
        for task in list(server.tasks):
            task.cancel()
        await asyncio.sleep(0)


class _Server:
    """The connections of one listening socket: counted, limited, opened, refused."""

    def __init__(self, app, limits: Limits, tls: ssl.SSLContext | None):
        self.app, self.limits, self.tls = app, limits, tls
        self.scheme = "http" if tls is None else "https"
        self.connections: set[Connection] = set()
        self.tasks: set[asyncio.Task] = set()  # the TLS handshakes under way
        self.open = 0  # accepted and not yet closed, TLS handshakes included
        self.per_client: dict[str, int] = {}
        self.stopping = False
        self._refused, self._logged = 0, -LOG_EVERY

    async def accept(self, sock: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, addr = await loop.sock_accept(sock)
            except OSError as exc:  # out of file descriptors: the client waits in the backlog
                self._warn(f"cannot accept a connection ({exc.strerror})")
                await asyncio.sleep(0.1)
                continue
            client = addr[0] if isinstance(addr, tuple) else "local"
            why = self.admit(client)
            if why is not None:
                conn.close()
                self._refused += 1
                self._warn(f"refused {self._refused} connection(s), the last from {client}: {why}")
                continue
            if conn.family in (socket.AF_INET, socket.AF_INET6):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            slot = _Slot(self, client)
            if self.tls is None:
                await self._open(conn, slot)
            else:  # the handshake goes on beside the other connections
                self._spawn(self._open(conn, slot))

    def admit(self, client: str) -> str | None:
        """Count a new connection from ``client``; or why it is refused."""
        if self.stopping:
            return "shutting down"
        if self.open >= self.limits.max_connections:
            return f"{self.open} connections open (--max-connections)"
        held = self.per_client.get(client, 0)
        if held >= self.limits.max_client_connections:
            return f"{held} connections open from it (--max-client-connections)"
        self.open += 1
        self.per_client[client] = held + 1
        return None

    def release(self, client: str) -> None:
        self.open -= 1
        held = self.per_client[client] - 1
        if held:
            self.per_client[client] = held
        else:
            del self.per_client[client]

    async def _open(self, conn: socket.socket, slot: _Slot) -> None:
        loop = asyncio.get_running_loop()
        try:
            await loop.connect_accepted_socket(
                lambda: Connection(self, slot),
                conn,
                ssl=self.tls,
                ssl_handshake_timeout=None if self.tls is None else self.limits.header_timeout,
            )
        except Exception:  # a failed or timed-out TLS handshake
            slot.release()
            conn.close()

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)
        return task

    def _warn(self, message: str) -> None:
        now = time.monotonic()
        if now - self._logged >= LOG_EVERY:
            self._logged, self._refused = now, 0
            log.warning(message)


class _Slot:
    """A counted connection of one client, given back once."""

    __slots__ = ("server", "client", "held")

    def __init__(self, server: _Server, client: str):
        self.server, self.client, self.held = server, client, True

    def release(self) -> None:
        if self.held:
            self.held = False
            self.server.release(self.client)

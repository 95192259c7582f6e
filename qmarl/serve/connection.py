"""One HTTP/1.1 connection of the policy server (:mod:`qmarl.serve.server`): parsed by
httptools (llhttp, through its public parser API), its limits held on what arrives.

* the request's headers must come within ``header_timeout`` seconds of the connection's opening
  (or of its previous answer), then its body within as long again; else a 408 if a request had
  begun, or a plain close;
* a body is counted as it arrives, whatever its framing, and refused with a 413 past
  ``max_body_bytes``; a request line and headers past ``max_header_bytes`` get a 431;
* one request at a time: a pipelined one waits with the reading paused, and so does a
  connection whose answers the client does not read (given up after ``header_timeout``).

Each request is one :class:`_Exchange`, the ``receive`` and ``send`` of one call of the ASGI
app; an answer sent as one body goes out in one write with its status line and headers.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import deque
from email.utils import formatdate
from http import HTTPStatus

try:
    import httptools
except ImportError:  # pragma: no cover - httptools is in the serve extra
    httptools = None

__all__ = ["Connection"]

log = logging.getLogger("qmarl.serve")

LINGER = 1.0  # seconds a refused connection is still read (and dropped), so its client hears why
ASGI = {"version": "3.0", "spec_version": "2.3"}


class Connection(asyncio.Protocol):
    """One client connection: httptools parses, the limits hold, the app answers in order.

    ``server`` is the listening socket's (:mod:`qmarl.serve.server`): its ``app``, ``limits``,
    ``tls``, ``scheme``, ``stopping`` and the set of open ``connections``; ``slot`` is this
    connection's count there, released once when it is gone."""

    def __init__(self, server, slot):
        self.server, self.slot, self.limits = server, slot, server.limits
        self.loop = asyncio.get_running_loop()
        self.parser = httptools.HttpRequestParser(self)
        self.transport: asyncio.Transport | None = None
        self.lost = self.loop.create_future()  # resolved when the connection is gone
        self.deadline: float | None = None  # when the client's time to send runs out
        self.timer: asyncio.TimerHandle | None = None  # fires at or before the deadline
        self.closing = False  # refused or closed: what arrives is dropped
        self.exchange: _Exchange | None = None  # the request being answered
        self.waiting: deque[_Exchange] = deque()  # pipelined requests after it
        self.drained: asyncio.Future | None = None  # while the client does not read
        self.paused = False
        self.ended = False  # no more requests on this connection: close after the answers
        self.begun = False  # a request is being read
        self.url, self.headers, self.body, self.size, self.head = b"", [], [], 0, 0

    # asyncio.Protocol

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.server.connections.add(self)
        peer = transport.get_extra_info("peername")
        here = transport.get_extra_info("sockname")
        self.client = tuple(peer[:2]) if isinstance(peer, tuple) else None
        self.here = tuple(here[:2]) if isinstance(here, tuple) else None
        self._arm()

    def connection_lost(self, exc) -> None:
        self.closing = True
        self.server.connections.discard(self)
        self.slot.release()
        self._disarm()
        if self.timer is not None:
            self.timer.cancel()
        self.waiting.clear()
        if not self.lost.done():
            self.lost.set_result(None)
        if self.drained is not None and not self.drained.done():
            self.drained.set_result(None)

    def data_received(self, data: bytes) -> None:
        if self.closing or self.ended:
            return
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserUpgrade:  # not taken (h2c, WebSocket): HTTP/1.1 it is
            if self.exchange is None:
                self.refuse(400, "protocol upgrades are not supported")
            else:  # the request came whole: it is answered, then the connection closes
                self.ended = True
        except httptools.HttpParserError:
            self.refuse(400, "malformed HTTP request")

    def eof_received(self) -> bool | None:
        """The client sent all it will: answer what came whole, then close."""
        if self.exchange is None:
            self._close()
            return None
        self.ended = True
        return True if self.server.tls is None else None  # TLS cannot stay half-open

    def pause_writing(self) -> None:
        """The client does not read its answers: read no more from it, and give it up if it
        takes none of them for ``header_timeout`` seconds."""
        drained = self.drained = self.loop.create_future()
        self._pause()
        self.loop.call_later(self.limits.header_timeout, self._abort_if_stuck, drained)

    def resume_writing(self) -> None:
        drained, self.drained = self.drained, None
        if drained is not None and not drained.done():
            drained.set_result(None)
        self._resume()

    # httptools callbacks

    def on_message_begin(self) -> None:
        self.begun = True
        self.url, self.headers, self.body, self.size, self.head = b"", [], [], 0, 0

    def on_url(self, url: bytes) -> None:
        self.url += url
        self._count_head(len(url))

    def on_header(self, name: bytes, value: bytes) -> None:
        # llhttp keeps trailing whitespace, which RFC 9110 section 5.5 excludes from the value
        self.headers.append((name.lower(), value.rstrip(b" \t")))
        self.head += len(name) + len(value) + 4
        if self.head > self.limits.max_header_bytes:
            self._count_head(0)

    def on_headers_complete(self) -> None:
        if self.closing:
            return
        expect = False
        for name, value in self.headers:
            if name == b"content-length" and int(value) > self.limits.max_body_bytes:
                limit = self.limits.max_body_bytes
                return self.refuse(413, f"request body of {int(value)} bytes exceeds {limit}")
            if name == b"expect" and value.lower() == b"100-continue":
                expect = True
        self._arm()  # now the body's time
        if expect and self.exchange is None:
            self.transport.write(b"HTTP/1.1 100 Continue\r\n\r\n")

    def on_body(self, chunk: bytes) -> None:
        if self.closing:
            return
        self.size += len(chunk)
        if self.size > self.limits.max_body_bytes:
            return self.refuse(413, f"request body exceeds {self.limits.max_body_bytes} bytes")
        self.body.append(chunk)

    def on_message_complete(self) -> None:
        if self.closing:
            return
        self.begun = False
        self._disarm()
        exchange = self._exchange()
        if exchange is None:
            return
        if self.exchange is None:
            self._start(exchange)
        else:  # pipelined: after the one being answered, reading paused meanwhile
            self.waiting.append(exchange)
            self._pause()

    # the requests

    def _exchange(self) -> _Exchange | None:
        p, raw, query = self.parser, self.url, b""
        if raw[:1] != b"/" or b"?" in raw or b"%" in raw or b"#" in raw:  # else a plain path
            try:
                url = httptools.parse_url(raw)
            except httptools.HttpParserInvalidURLError:
                self.refuse(400, "malformed URL")
                return None
            raw, query = url.path or b"/", url.query or b""
        path = raw.decode("utf-8", "replace")
        if "%" in path:
            from urllib.parse import unquote_to_bytes

            path = unquote_to_bytes(raw).decode("utf-8", "replace")
        scope = {
            "type": "http",
            "asgi": ASGI,
            "http_version": p.get_http_version(),
            "method": p.get_method().decode("ascii"),
            "scheme": self.server.scheme,
            "path": path,
            "raw_path": raw,
            "query_string": query,
            "root_path": "",
            "headers": self.headers,
            "client": self.client,
            "server": self.here,
        }
        body = self.body[0] if len(self.body) == 1 else b"".join(self.body)
        return _Exchange(self, scope, body, p.should_keep_alive())

    def _start(self, exchange: _Exchange) -> None:
        self.exchange = exchange
        self.loop.create_task(exchange.run())

    def finished(self, exchange: _Exchange) -> None:
        """The app is done with ``exchange``: the next request, or wait for one."""
        self.exchange = None
        if self.closing:
            return
        if not exchange.keep_alive or self.ended or self.server.stopping:
            return self._close()
        if self.waiting:
            self._start(self.waiting.popleft())
        if not self.waiting:
            self._resume()
        if self.exchange is None:
            self._arm()

    def refuse(self, status: int, detail: str) -> None:
        """Answer ``status`` and close: the rest of what the client sends is read and dropped
        for a moment (so it hears why, instead of a reset), then the connection closes."""
        if self.closing:
            return
        self.closing = True
        self._disarm()
        if self.exchange is not None:  # an answer in progress on a pipelining client: drop it
            return self._close()
        self.transport.write(_error(status, detail))
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.loop.call_later(LINGER, self._close)

    def shutdown(self) -> None:
        """The server stops: close now unless an answer is in progress (then after it)."""
        self.waiting.clear()
        if self.exchange is None:
            self._close()

    def abort(self) -> None:
        if self.transport is not None:
            self.transport.abort()

    # helpers

    def _count_head(self, n: int) -> None:
        self.head += n
        if self.head > self.limits.max_header_bytes and not self.closing:
            limit = self.limits.max_header_bytes
            self.refuse(431, f"request line and headers exceed {limit} bytes")

    def _arm(self) -> None:
        """The client has ``header_timeout`` seconds from now. One timer per connection, moved
        on lazily: a keep-alive client costs no timer per request."""
        self.deadline = self.loop.time() + self.limits.header_timeout
        if self.timer is None:
            self.timer = self.loop.call_at(self.deadline, self._timeout)

    def _disarm(self) -> None:
        self.deadline = None

    def _timeout(self) -> None:
        self.timer = None
        if self.deadline is None or self.closing or self.exchange is not None:
            return
        if self.loop.time() < self.deadline:  # moved on since: wait for the new one
            self.timer = self.loop.call_at(self.deadline, self._timeout)
            return
        if self.begun:
            self.refuse(408, f"request not received within {self.limits.header_timeout:g} s")
        else:
            self._close()

    def _pause(self) -> None:
        if not self.paused and not self.transport.is_closing():
            self.paused = True
            self.transport.pause_reading()

    def _resume(self) -> None:
        if self.paused and not self.waiting and self.drained is None:
            self.paused = False
            if not self.transport.is_closing():
                self.transport.resume_reading()

    def _close(self) -> None:
        """Close (what is written still goes out); abort if the client does not take it."""
        self.closing = True
        self._disarm()
        if self.transport is not None and not self.transport.is_closing():
            self.transport.close()
            if not self.lost.done():
                self.loop.call_later(self.limits.header_timeout, self._abort_if_open)

    def _abort_if_open(self) -> None:
        if not self.lost.done():
            self.transport.abort()

    def _abort_if_stuck(self, drained: asyncio.Future) -> None:
        if self.drained is drained and not self.lost.done():
            self.transport.abort()


class _Exchange:
    """One request and its answer: the ``receive`` and ``send`` of the app's call."""

    __slots__ = ("conn", "scope", "body", "keep_alive", "start", "framing", "done")

    def __init__(self, conn: Connection, scope: dict, body: bytes, keep_alive: bool):
        self.conn, self.scope, self.body, self.keep_alive = conn, scope, body, keep_alive
        self.start = None  # the app's http.response.start, written with the first body
        self.framing = None  # "length", "chunked" or "close" once the head is out
        self.done = False

    async def run(self) -> None:
        conn = self.conn
        try:
            await conn.server.app(self.scope, self.receive, self.send)
            if not self.done:
                raise RuntimeError("the app did not complete its answer")
        except Exception as exc:  # one line in the log; the client gets a 500 if it can
            s = self.scope
            log.error(f"internal error on {s['method']} {s['path']}: {type(exc).__name__}: {exc}")
            self.keep_alive = False
            if self.framing is None and not conn.closing:  # nothing of the answer went out
                conn.transport.write(_error(500, "internal error"))
        finally:
            conn.finished(self)

    async def receive(self) -> dict:
        body = self.body
        if body is not None:
            self.body = None
            return {"type": "http.request", "body": body, "more_body": False}
        if not self.done:
            await asyncio.shield(self.conn.lost)
        return {"type": "http.disconnect"}

    async def send(self, message: dict) -> None:
        kind, conn = message["type"], self.conn
        if self.start is None and self.framing is None:
            if kind != "http.response.start":
                raise RuntimeError(f"expected http.response.start, got {kind}")
            self.start = message
            return
        if kind != "http.response.body" or self.done:
            raise RuntimeError(f"unexpected {kind} after the answer")
        body, more = message.get("body", b""), message.get("more_body", False)
        self.done = not more
        if conn.closing:
            return
        if conn.drained is not None:
            await asyncio.shield(conn.drained)
            if conn.closing:
                return
        head = b"" if self.start is None else self._head(body, more)
        if self.scope["method"] == "HEAD" or self.framing == "none":
            body = b""
        elif self.framing == "chunked":
            body = (b"%x\r\n%s\r\n" % (len(body), body) if body else b"") + (
                b"" if more else b"0\r\n\r\n"
            )
        conn.transport.write(head + body if head else body)
        if self.done and not self.keep_alive:
            conn._close()

    def _head(self, body: bytes, more: bool) -> bytes:
        """The head of the answer, its framing chosen: the app's Content-Length, else one for
        a single body, else chunked (HTTP/1.1) or to the connection's end (HTTP/1.0)."""
        start, self.start = self.start, None
        status, headers = start["status"], start.get("headers", ())
        length = connection = False
        for name, value in headers:
            name = name.lower()
            if name == b"content-length":
                length = True
            elif name == b"connection":
                connection = True
                if b"close" in value.lower():
                    self.keep_alive = False
        extra = []
        if status in (204, 304) or status < 200:
            self.framing = "none"
        elif length:
            self.framing = "length"
        elif not more:
            self.framing = "length"
            extra.append((b"content-length", b"%d" % len(body)))
        elif self.scope["http_version"] == "1.1":
            self.framing = "chunked"
            extra.append((b"transfer-encoding", b"chunked"))
        else:  # an HTTP/1.0 client: the end of the body is the end of the connection
            self.framing, self.keep_alive = "close", False
        if self.conn.server.stopping:
            self.keep_alive = False
        if not self.keep_alive and not connection:
            extra.append((b"connection", b"close"))
        return _head(status, [*headers, *extra] if extra else headers)


_STATUS: dict[int, bytes] = {}
_DATE = [0, b""]


def _head(status: int, headers: list) -> bytes:
    """The status line, a Date header, ``headers`` and the blank line after them."""
    line = _STATUS.get(status)
    if line is None:
        try:
            phrase = HTTPStatus(status).phrase.encode()
        except ValueError:
            phrase = b""
        line = _STATUS[status] = b"HTTP/1.1 %d %s\r\n" % (status, phrase)
    now = int(time.time())
    if _DATE[0] != now:
        _DATE[:] = now, b"date: %s\r\n" % formatdate(now, usegmt=True).encode()
    out = [line, _DATE[1]]
    for name, value in headers:
        if b"\n" in value or b"\r" in value or b"\n" in name or b"\r" in name:
            raise RuntimeError("a line break in a response header")
        out += [name, b": ", value, b"\r\n"]
    out.append(b"\r\n")
    return b"".join(out)


def _error(status: int, detail: str) -> bytes:
    """A whole error answer with a one-line JSON ``detail`` that closes the connection."""
    payload = json.dumps({"detail": detail}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", b"%d" % len(payload)),
        (b"connection", b"close"),
    ]
    return _head(status, headers) + payload

"""The app's front door: a plain ASGI app that reads each request's body itself, at most
``max_body`` bytes counted as they arrive, and answers a well-formed ``POST /act`` or
``/act_batch`` without FastAPI's stack."""

from __future__ import annotations

import hmac

import numpy as np

try:  # several times faster than json for these small bodies; json where it is missing
    from orjson import dumps as _dumps
    from orjson import loads as _loads
except ImportError:  # pragma: no cover - orjson is in the serve extra
    import json

    def _dumps(obj) -> bytes:
        return json.dumps(obj, separators=(",", ":")).encode()

    _loads = json.loads

from qmarl.serve.batcher import MicroBatcher

__all__ = ["FastPath"]

INTERNAL_ERROR = b'{"detail":"internal error"}'


class FastPath:
    """Pure-ASGI front of the FastAPI app: body limit, then a fast path for /act and /act_batch.

    Every request's body is read here first, whatever its framing (``Content-Length`` or
    chunked): a declared length beyond ``max_body`` is a 413 before anything is read, and so is
    a body that grows beyond it as it arrives (nothing more of it is read). A ``POST /act`` or
    ``/act_batch`` with the right token and a body of exactly the documented shape that passes
    the checks is answered here: one body parse, the checks, a list append in the batcher, the
    answer's bytes from a per-action prefix. Any other request (a wrong token, a malformed body,
    a value the checks refuse, another path) goes to the FastAPI app with its body replayed, so
    every error is the one the app gives, and the answers equal the app's routes field by field.
    """

    def __init__(self, app, batcher: MicroBatcher, check, decode, token: str | None, max_body: int):
        self.app, self.batcher, self.check, self.decode = app, batcher, check, decode
        self.auth = None if token is None else f"Bearer {token}".encode()
        self.max_body = max_body
        self._prefix: dict[int, bytes] = {}

    def prefix(self, a: int) -> bytes:
        """``{"action":a,"decoded":{...},"probabilities":`` of action ``a`` (cached)."""
        p = self._prefix.get(a)
        if p is None:
            p = b'{"action":%d,"decoded":%s,"probabilities":' % (a, _dumps(self.decode(a)))
            self._prefix[a] = p
        return p

    def takes(self, scope) -> bool:
        """Whether a request is the fast path's to try: POST /act or /act_batch, the token."""
        if scope["method"] != "POST" or scope["path"] not in ("/act", "/act_batch"):
            return False
        if self.auth is None:
            return True
        auth = next((v for k, v in scope["headers"] if k == b"authorization"), b"")
        return hmac.compare_digest(auth, self.auth)

    def answer(self, actions: np.ndarray, probs: np.ndarray, batch: bool) -> bytes:
        """The response body: the routes' answer, byte-assembled."""
        probs = probs.astype(np.float64)
        parts = [
            self.prefix(int(a)) + _dumps(p.tolist()) + b"}"
            for a, p in zip(actions, probs, strict=True)
        ]
        return b'{"results":[' + b",".join(parts) + b"]}" if batch else parts[0]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        body = await self.read_body(scope, receive, send)
        if body is None:  # refused (413) or the client went away
            return
        if self.takes(scope):
            batch = scope["path"] == "/act_batch"
            obs = self.parse(body, batch)
            if obs is not None:
                try:
                    actions, probs = await self.batcher.submit_nowait(obs)
                except Exception:
                    return await _send(send, 500, INTERNAL_ERROR)
                self.batcher.count_request()
                return await _send(send, 200, self.answer(actions, probs, batch))
        await self.app(scope, _replay(body, receive), send)

    async def read_body(self, scope, receive, send) -> bytes | None:
        """The request's whole body, or None once a 413 is sent or the client is gone."""
        for k, v in scope["headers"]:
            if k == b"content-length" and v.isdigit() and int(v) > self.max_body:
                detail = f"request body of {int(v)} bytes exceeds {self.max_body}"
                await _send(send, 413, _dumps({"detail": detail}))
                return None
        parts, size, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                return None
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_body:
                detail = f"request body exceeds {self.max_body} bytes"
                await _send(send, 413, _dumps({"detail": detail}))
                return None
            parts.append(chunk)
            more = msg.get("more_body", False)
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def parse(self, body: bytes, batch: bool) -> np.ndarray | None:
        """The checked observations of a well-formed body, or None (the app answers it)."""
        try:
            d = _loads(body)
        except ValueError:
            return None
        if not isinstance(d, dict):
            return None
        if batch:
            obs, names = d.get("observations"), d.get("agents")
            if not isinstance(obs, list) or not all(_numbers(o) for o in obs):
                return None
            if names is not None and not (
                isinstance(names, list) and all(type(n) is str for n in names)
            ):
                return None
        else:
            o, name = d.get("observation"), d.get("agent")
            if not _numbers(o) or not (name is None or type(name) is str):
                return None
            obs, names = [o], None if name is None else [name]
        try:
            return self.check(obs, names)
        except Exception:  # ApiError, or a value only pydantic can judge (an int beyond float)
            return None


def _numbers(o) -> bool:
    return isinstance(o, list) and all(type(v) is float or type(v) is int for v in o)


def _replay(body: bytes, receive):
    """An ASGI ``receive`` that yields ``body`` once, then listens to the real one."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def _send(send, status: int, payload: bytes) -> None:
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(payload))]
    if status == 413:  # the rest of the body is not read: the connection cannot go on
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": payload})

"""Decentralised execution over the network: an HTTP policy server with micro-batching.

AMRs send their observations; the server answers each robot's action. Concurrent requests
are gathered for at most ``max_wait_ms`` (or until ``max_batch`` observations) and evaluated
as one batched forward of the actor, so many robots asking at once cost one circuit forward.
Every bad request gets a 4xx with a one-line ``detail``; nothing leaks a traceback.

At factory scale (hundreds of robots) the per-request work is the bound, not the circuit: a
well-formed ``/act`` or ``/act_batch`` takes a fast path (:class:`FastPath`, and in uvicorn's
protocol itself, :func:`fast_protocol`) that answers exactly as the FastAPI routes do, which
still answer everything else; several server processes can share one port and their counters
(:func:`shared_stats`, ``qmarl serve --processes``). docs/distributed.md has the measurements.
"""

from __future__ import annotations

import asyncio
import hmac
import math
from collections.abc import Callable

import numpy as np
import torch

try:  # several times faster than json for these small bodies; json where it is missing
    from orjson import dumps as _dumps
    from orjson import loads as _loads
except ImportError:  # pragma: no cover - orjson is in the serve extra
    import json

    def _dumps(obj) -> bytes:
        return json.dumps(obj, separators=(",", ":")).encode()

    _loads = json.loads
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from qmarl.rollout import Policy

__all__ = ["FastPath", "MicroBatcher", "create_app", "fast_protocol", "shared_stats"]

MAX_BODY_BYTES = 1 << 20
INTERNAL_ERROR = b'{"detail":"internal error"}'


class ActRequest(BaseModel):
    observation: list[float]
    agent: str | None = Field(None, description="PettingZoo agent id", examples=["amr_0"])


class ActBatchRequest(BaseModel):
    observations: list[list[float]]
    agents: list[str] | None = Field(
        None, description="PettingZoo agent ids, one per observation", examples=[["amr_0", "amr_1"]]
    )


class ApiError(Exception):
    def __init__(self, status: int, detail: str):
        self.status, self.detail = status, detail


class MicroBatcher:
    """Collects observations from concurrent requests and runs one forward per batch.

    The first observation waiting starts a timer of ``max_wait_ms``; when it fires (or
    ``max_batch`` observations wait) everything waiting is evaluated as one forward. No task
    or queue per request: a submit is a list append and a future.

    ``stats`` (optional) is a shared int64 array of ``3 x processes`` counters (requests,
    batches, observations per server process, see :func:`shared_stats`), so ``/health`` of
    any process behind one port reports the totals of all of them.
    """

    def __init__(
        self,
        actor: torch.nn.Module,
        device: str,
        max_batch: int,
        max_wait_ms: float,
        stats=None,
        slot: int = 0,
    ):
        self.max_batch, self.max_wait = max_batch, max_wait_ms / 1000.0
        self._pending: list[tuple[np.ndarray, asyncio.Future]] = []
        self._pending_n = 0
        self._timer: asyncio.TimerHandle | None = None
        self._stats = stats if stats is not None else [0, 0, 0]
        self._slot = 3 * slot
        # greedy answers (the random walk samples, seeded; see qmarl.rollout.Policy)
        self.policy = Policy(actor, device, torch.Generator().manual_seed(0))

    def _total(self, k: int) -> int:
        return int(sum(self._stats[k::3]))

    @property
    def requests(self) -> int:
        """Answered /act and /act_batch requests (of every process sharing ``stats``)."""
        return self._total(0)

    @property
    def batches(self) -> int:
        return self._total(1)

    @property
    def observations(self) -> int:
        return self._total(2)

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions and action probabilities pi for a batch of observations."""
        logits = self.policy.logits(obs)
        probs = torch.softmax(logits, dim=-1).cpu()
        actions = self.policy.choose(logits, greedy=True)
        self._stats[self._slot + 1] += 1
        self._stats[self._slot + 2] += len(obs)
        return actions, probs.numpy()

    def submit_nowait(self, obs: np.ndarray) -> asyncio.Future:
        """Queue ``obs`` (B, O); the future resolves to its (actions, probabilities)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._pending.append((obs, fut))
        self._pending_n += len(obs)
        if self._pending_n >= self.max_batch:
            self._flush()
        elif self._timer is None:
            self._timer = loop.call_later(self.max_wait, self._flush)
        return fut

    async def submit(self, obs: np.ndarray):
        result = await self.submit_nowait(obs)
        self.count_request()
        return result

    def count_request(self) -> None:
        """One more request answered (for /health)."""
        self._stats[self._slot] += 1

    def _flush(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        items, self._pending, self._pending_n = self._pending, [], 0
        if not items:
            return
        try:
            obs = items[0][0] if len(items) == 1 else np.concatenate([o for o, _ in items])
            actions, probs = self.forward(obs)
        except Exception as exc:  # answer every waiting request, keep serving
            for _, fut in items:
                if not fut.done():
                    fut.set_exception(exc)
            return
        start = 0
        for o, fut in items:
            if not fut.done():
                fut.set_result((actions[start : start + len(o)], probs[start : start + len(o)]))
            start += len(o)


def shared_stats(processes: int):
    """Counters that server processes forked from this one share (for :class:`MicroBatcher`)."""
    import multiprocessing as mp

    return mp.get_context("fork").RawArray("q", 3 * processes)


def create_app(
    actor: torch.nn.Module,
    meta: dict,
    decode: Callable[[int], dict],
    agents: list[str],
    token: str | None = None,
    device: str = "cpu",
    max_batch: int = 1024,
    max_wait_ms: float = 2.0,
    stats=None,
    slot: int = 0,
) -> FastAPI:
    """The FastAPI app serving ``actor``; ``meta`` is returned by ``GET /policy``.

    Serve ``app.state.asgi``: the app behind a fast path for ``POST /act`` and ``/act_batch``
    (:class:`FastPath`; the FastAPI app alone gives the same answers, slower).
    ``stats``/``slot``: shared counters of several server processes (:func:`shared_stats`)."""
    app = FastAPI(
        title="qmarl policy server",
        version=str(meta.get("version", "0")),
        description="Decentralised execution of a trained qmarl-factory policy: each AMR posts its observation, the server returns its action.",
    )
    batcher = MicroBatcher(actor, device, max_batch, max_wait_ms, stats, slot)
    app.state.batcher = batcher
    _add_guard(app, token)
    _add_error_handlers(app)
    check = _request_checker(meta, agents, max_batch)
    # what to serve: well-formed /act and /act_batch requests never reach FastAPI's stack, the
    # guard (a BaseHTTPMiddleware), the router or pydantic; everything else does
    app.state.asgi = FastPath(app, batcher, check, decode, token)

    def answer(a: int, p: np.ndarray) -> dict:
        return {"action": int(a), "decoded": decode(int(a)), "probabilities": [float(v) for v in p]}

    @app.post("/act")
    async def act(req: ActRequest) -> dict:
        """One agent's observation -> its action, the decoded errand and the action probabilities."""
        obs = check([req.observation], None if req.agent is None else [req.agent])
        actions, probs = await batcher.submit(obs)
        return answer(actions[0], probs[0])

    @app.post("/act_batch")
    async def act_batch(req: ActBatchRequest) -> dict:
        """Many observations in one request, evaluated as one batched forward."""
        obs = check(req.observations, req.agents)
        actions, probs = await batcher.submit(obs)
        return {"results": [answer(a, p) for a, p in zip(actions, probs, strict=True)]}

    @app.get("/policy")
    async def policy() -> dict:
        """Scheme, observation and action spaces, parameter count, circuit summary, run id."""
        return meta

    @app.get("/health")
    async def health() -> dict:
        """Requests answered, batched forwards run, observations served, mean batch size."""
        batches, observations = batcher.batches, batcher.observations
        return {
            "status": "ok",
            "requests": batcher.requests,
            "batches": batches,
            "observations": observations,
            "mean_batch": observations / batches if batches else 0.0,
            "processes": len(batcher._stats) // 3,
            "process_requests": list(batcher._stats[0::3]),
        }

    return app


class FastPath:
    """Pure-ASGI fast path for ``POST /act`` and ``/act_batch`` in front of the FastAPI app.

    A request with a valid token, a ``Content-Length`` within the limit and a body of exactly
    the documented shape that passes the same checks is answered here: one body parse, the
    checks, a list append in the batcher, and the answer's bytes from a per-action prefix. Any
    other request (a wrong token, an oversized or malformed body, a value the checks refuse,
    anything unusual) goes to the FastAPI app unchanged, its body replayed, so every error is
    the one the app gives. The answers are those of the app's own routes, field by field.
    """

    def __init__(self, app, batcher: MicroBatcher, check, decode, token: str | None):
        self.app, self.batcher, self.check, self.decode = app, batcher, check, decode
        self.auth = None if token is None else f"Bearer {token}".encode()
        self._prefix: dict[int, bytes] = {}

    def prefix(self, a: int) -> bytes:
        """``{"action":a,"decoded":{...},"probabilities":`` of action ``a`` (cached)."""
        p = self._prefix.get(a)
        if p is None:
            p = b'{"action":%d,"decoded":%s,"probabilities":' % (a, _dumps(self.decode(a)))
            self._prefix[a] = p
        return p

    def takes(self, scope) -> bool:
        """Whether a request is the fast path's to try, from its method, path and headers:
        POST /act or /act_batch, a Content-Length within the limit, the right token."""
        if scope["method"] != "POST" or scope["path"] not in ("/act", "/act_batch"):
            return False
        length, auth = None, b""
        for k, v in scope["headers"]:
            if k == b"content-length":
                length = v
            elif k == b"authorization":
                auth = v
        return (
            length is not None
            and length.isdigit()
            and int(length) <= MAX_BODY_BYTES
            and (self.auth is None or hmac.compare_digest(auth, self.auth))
        )

    def answer(self, actions: np.ndarray, probs: np.ndarray, batch: bool) -> bytes:
        """The response body: the routes' answer, byte-assembled."""
        probs = probs.astype(np.float64)
        parts = [
            self.prefix(int(a)) + _dumps(p.tolist()) + b"}"
            for a, p in zip(actions, probs, strict=True)
        ]
        return b'{"results":[' + b",".join(parts) + b"]}" if batch else parts[0]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not self.takes(scope):
            return await self.app(scope, receive, send)
        body, more = b"", True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                return  # the client went away
            body += msg.get("body", b"")
            more = msg.get("more_body", False)
        batch = scope["path"] == "/act_batch"
        obs = self.parse(body, batch)
        if obs is None:
            return await self.app(scope, _replay(body, receive), send)
        try:
            actions, probs = await self.batcher.submit(obs)
        except Exception:
            return await _send(send, 500, INTERNAL_ERROR)
        await _send(send, 200, self.answer(actions, probs, batch))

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
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": payload})


class _Corked:
    """A transport whose writes of one event-loop pass go out as one ``write``: uvicorn writes
    a response's status line and headers, then its body; one segment instead of two halves the
    send calls of the server and the reads of the client."""

    __slots__ = ("_transport", "_loop", "_buffer")

    def __init__(self, transport, loop):
        self._transport, self._loop, self._buffer = transport, loop, []

    def write(self, data) -> None:
        if not self._buffer:
            self._loop.call_soon(self.flush)
        self._buffer.append(data)

    def flush(self) -> None:
        buffer, self._buffer = self._buffer, []
        if buffer and not self._transport.is_closing():
            self._transport.write(b"".join(buffer))

    def close(self) -> None:
        self.flush()
        self._transport.close()

    def __getattr__(self, name):
        return getattr(self._transport, name)


def fast_protocol(app):
    """uvicorn's HTTP protocol class (httptools where installed, else h11) for serving ``app``
    (a :func:`create_app`): its transport coalesces each response into one write
    (:class:`_Corked`) and, with httptools, a request :meth:`FastPath.takes` is answered in
    the protocol itself once its body is in: no task, no ASGI round trip; a body the fast path
    does not take (or any other request) starts the ASGI app as uvicorn does."""
    fast: FastPath = app.state.asgi
    try:
        from uvicorn.protocols.http.httptools_impl import STATUS_LINE
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as base
    except ImportError:  # pragma: no cover - httptools is in the serve extra
        from uvicorn.protocols.http.h11_impl import H11Protocol

        class Corked(H11Protocol):
            def connection_made(self, transport) -> None:
                super().connection_made(_Corked(transport, asyncio.get_running_loop()))

        return Corked

    class Fast(base):
        def connection_made(self, transport) -> None:
            super().connection_made(_Corked(transport, asyncio.get_running_loop()))
            self._waiting = None  # (cycle, app) of a fast request whose body is still coming

        def _start_asgi_task(self, cycle, app) -> None:
            if app is not self.app or cycle.waiting_for_100_continue or not fast.takes(cycle.scope):
                return super()._start_asgi_task(cycle, app)
            if cycle.more_body:
                self._waiting = (cycle, app)  # on_message_complete goes on
            else:  # a pipelined request, already read
                self._fast(cycle, app)

        def on_message_complete(self) -> None:
            super().on_message_complete()
            waiting, self._waiting = self._waiting, None
            if waiting is not None and waiting[0] is self.cycle:
                self._fast(*waiting)

        def _fast(self, cycle, app) -> None:
            batch = cycle.scope["path"] == "/act_batch"
            obs = fast.parse(bytes(cycle.body), batch)
            if obs is None:  # the app answers it (and every error) from the same body
                return super()._start_asgi_task(cycle, app)
            future = fast.batcher.submit_nowait(obs)
            future.add_done_callback(lambda f: self._reply(cycle, f, batch))

        def _reply(self, cycle, future, batch: bool) -> None:
            """Write the answer and close the cycle as uvicorn's own ``send`` does."""
            if cycle.disconnected or cycle.response_complete:
                return
            try:
                status, payload = 200, fast.answer(*future.result(), batch)
                fast.batcher.count_request()
            except Exception:
                status, payload = 500, INTERNAL_ERROR
            head = [STATUS_LINE[status]]
            for name, value in cycle.default_headers:
                head += [name, b": ", value, b"\r\n"]
            head.append(b"content-type: application/json\r\ncontent-length: %d\r\n" % len(payload))
            if not cycle.keep_alive:
                head.append(b"connection: close\r\n")
            head += [b"\r\n", payload]
            cycle.response_started = cycle.response_complete = True
            self.transport.write(b"".join(head))
            cycle.message_event.set()
            if not cycle.keep_alive:
                self.transport.close()
            cycle.on_response()

    return Fast


def _add_guard(app: FastAPI, token: str | None) -> None:
    """Refuse oversized bodies (413) and a missing or wrong bearer token (401); an unexpected
    error is a 500 with a one-line detail, never a traceback."""

    @app.middleware("http")
    async def guard(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > MAX_BODY_BYTES:
            return JSONResponse(
                {"detail": f"request body of {length} bytes exceeds {MAX_BODY_BYTES}"}, 413
            )
        if token is not None and request.url.path not in ("/docs", "/openapi.json"):
            got = request.headers.get("authorization", "")
            if not hmac.compare_digest(got, f"Bearer {token}"):
                return JSONResponse({"detail": "missing or wrong bearer token"}, 401)
        try:
            return await call_next(request)
        except Exception:
            return JSONResponse({"detail": "internal error"}, 500)


def _add_error_handlers(app: FastAPI) -> None:
    """Malformed JSON is a 400, a request of the wrong shape a 422 naming the field, an
    :class:`ApiError` its own status; each with a one-line ``detail``."""

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        kind = (
            "malformed JSON"
            if first.get("type") == "json_invalid"
            else first.get("msg", "invalid request")
        )
        return JSONResponse(
            {
                "detail": f"{kind}"
                + (f" at '{where}'" if where and first.get("type") != "json_invalid" else "")
            },
            400 if first.get("type") == "json_invalid" else 422,
        )

    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError):
        return JSONResponse({"detail": exc.detail}, exc.status)


def _request_checker(meta: dict, agents: list[str], max_batch: int):
    """``check(observations, agent ids or None) -> (B, O) float32``, raising :class:`ApiError`
    for an empty or oversized batch, a wrong length, NaN or infinity, a value outside the
    observation space, or an unknown agent id."""
    obs_dim, low, high = meta["observation_dim"], meta["observation_low"], meta["observation_high"]
    lo, hi = low - 1e-6, high + 1e-6
    known = set(agents)

    def check(obs: list[list[float]], names: list[str] | None) -> np.ndarray:
        if not obs:
            raise ApiError(422, "no observations")
        if len(obs) > max_batch:
            raise ApiError(
                413, f"batch of {len(obs)} observations exceeds the limit of {max_batch}"
            )
        for k, o in enumerate(obs):
            if len(o) != obs_dim:
                raise ApiError(
                    422, f"observation {k} has {len(o)} entries, the policy takes {obs_dim}"
                )
            if not all(lo <= v <= hi for v in o):  # false for NaN too: then say which
                if not all(math.isfinite(v) for v in o):
                    raise ApiError(422, f"observation {k} contains NaN or infinity")
                raise ApiError(422, f"observation {k} has values outside [{low:g}, {high:g}]")
        if names is not None:
            if len(names) != len(obs):
                raise ApiError(422, f"{len(names)} agent ids for {len(obs)} observations")
            for name in names:
                if name not in known:
                    raise ApiError(404, f"unknown agent id {name!r}")
        return np.asarray(obs, np.float32)

    return check

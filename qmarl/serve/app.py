"""The policy app: FastAPI routes, the token guard, one-line errors, the request checks."""

from __future__ import annotations

import hmac
import math
from collections.abc import Callable

import numpy as np
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from qmarl.serve.batcher import MicroBatcher
from qmarl.serve.fastpath import FastPath
from qmarl.serve.limits import Limits
from qmarl.serve.schemas import ActBatchRequest, ActRequest

__all__ = ["ApiError", "create_app"]


class ApiError(Exception):
    def __init__(self, status: int, detail: str):
        self.status, self.detail = status, detail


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
    max_body_bytes: int = Limits.max_body_bytes,
) -> FastAPI:
    """The FastAPI app serving ``actor``; ``meta`` is returned by ``GET /policy``.

    Serve ``app.state.asgi``: a plain ASGI app (:class:`FastPath`) that reads every body
    itself (at most ``max_body_bytes``, else 413) and answers well-formed ``POST /act`` and
    ``/act_batch`` in front of the app; the FastAPI app alone gives the same answers, slower,
    without the body limit. ``stats``/``slot``: shared counters of several server processes
    (:func:`qmarl.serve.shared_stats`). With a ``token``, every path needs it, the docs too."""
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
    app.state.asgi = FastPath(app, batcher, check, decode, token, max_body_bytes)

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


def _add_guard(app: FastAPI, token: str | None) -> None:
    """Refuse a missing or wrong bearer token (401) on every path, the docs and the schema
    included; an unexpected error is a 500 with a one-line detail, never a traceback."""
    expected = None if token is None else f"Bearer {token}".encode()

    @app.middleware("http")
    async def guard(request: Request, call_next):
        if expected is not None:
            # compared as the bytes that came (Starlette decodes headers as latin-1): a header
            # outside ASCII is a wrong token, not an error
            got = request.headers.get("authorization", "").encode("latin-1")
            if not hmac.compare_digest(got, expected):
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

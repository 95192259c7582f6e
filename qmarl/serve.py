"""Decentralised execution over the network: an HTTP policy server with micro-batching.

AMRs send their observations; the server answers each robot's action. Concurrent requests
are gathered for at most ``max_wait_ms`` (or until ``max_batch`` observations) and evaluated
as one batched forward of the actor, so many robots asking at once cost one circuit forward.
Every bad request gets a 4xx with a one-line ``detail``; nothing leaks a traceback.
"""

from __future__ import annotations

import asyncio
import hmac
import math
import time
from collections.abc import Callable

import numpy as np
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from qmarl.rollout import Policy

__all__ = ["MicroBatcher", "create_app"]

MAX_BODY_BYTES = 1 << 20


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
    """Collects observations from concurrent requests and runs one forward per batch."""

    def __init__(self, actor: torch.nn.Module, device: str, max_batch: int, max_wait_ms: float):
        self.max_batch, self.max_wait = max_batch, max_wait_ms / 1000.0
        self.queue: asyncio.Queue | None = None
        self.batches = 0
        self.observations = 0
        self.requests = 0  # answered /act and /act_batch requests (reported by /health)
        # greedy answers (the random walk samples, seeded; see qmarl.rollout.Policy)
        self.policy = Policy(actor, device, torch.Generator().manual_seed(0))

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions and action probabilities pi for a batch of observations."""
        logits = self.policy.logits(obs)
        probs = torch.softmax(logits, dim=-1).cpu()
        actions = self.policy.choose(logits, greedy=True)
        self.batches += 1
        self.observations += len(obs)
        return actions, probs.numpy()

    async def submit(self, obs: np.ndarray):
        if self.queue is None:
            self.queue = asyncio.Queue()
            asyncio.get_running_loop().create_task(self._loop())
        fut = asyncio.get_running_loop().create_future()
        await self.queue.put((obs, fut))
        result = await fut
        self.requests += 1
        return result

    async def _loop(self) -> None:
        while True:
            first = await self.queue.get()
            items, n = [first], len(first[0])
            deadline = time.perf_counter() + self.max_wait
            while n < self.max_batch:
                timeout = deadline - time.perf_counter()
                if timeout <= 0:
                    break
                try:
                    item = await asyncio.wait_for(self.queue.get(), timeout)
                except TimeoutError:
                    break
                items.append(item)
                n += len(item[0])
            try:
                actions, probs = self.forward(np.concatenate([o for o, _ in items]))
                start = 0
                for obs, fut in items:
                    if not fut.done():
                        fut.set_result(
                            (actions[start : start + len(obs)], probs[start : start + len(obs)])
                        )
                    start += len(obs)
            except Exception as exc:  # answer every waiting request, keep serving
                for _, fut in items:
                    if not fut.done():
                        fut.set_exception(exc)


def create_app(
    actor: torch.nn.Module,
    meta: dict,
    decode: Callable[[int], dict],
    agents: list[str],
    token: str | None = None,
    device: str = "cpu",
    max_batch: int = 1024,
    max_wait_ms: float = 2.0,
) -> FastAPI:
    """The FastAPI app serving ``actor``; ``meta`` is returned by ``GET /policy``."""
    app = FastAPI(
        title="qmarl policy server",
        version=str(meta.get("version", "0")),
        description="Decentralised execution of a trained qmarl-factory policy: each AMR posts its observation, the server returns its action.",
    )
    batcher = MicroBatcher(actor, device, max_batch, max_wait_ms)
    app.state.batcher = batcher
    _add_guard(app, token)
    _add_error_handlers(app)
    check = _request_checker(meta, agents, max_batch)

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
        mean = batcher.observations / batcher.batches if batcher.batches else 0.0
        return {
            "status": "ok",
            "requests": batcher.requests,
            "batches": batcher.batches,
            "observations": batcher.observations,
            "mean_batch": mean,
        }

    return app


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
            if not all(math.isfinite(v) for v in o):
                raise ApiError(422, f"observation {k} contains NaN or infinity")
            if any(v < low - 1e-6 or v > high + 1e-6 for v in o):
                raise ApiError(422, f"observation {k} has values outside [{low:g}, {high:g}]")
        if names is not None:
            if len(names) != len(obs):
                raise ApiError(422, f"{len(names)} agent ids for {len(obs)} observations")
            for name in names:
                if name not in known:
                    raise ApiError(404, f"unknown agent id {name!r}")
        return np.asarray(obs, np.float32)

    return check

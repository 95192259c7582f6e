"""Micro-batching: the observations of concurrent requests evaluated as one batched forward.

The first observation waiting starts a timer of ``max_wait_ms``; when it fires (or ``max_batch``
observations wait) everything waiting goes through the actor at once, so many robots asking at
once cost one circuit forward.
"""

from __future__ import annotations

import asyncio

import numpy as np
import torch

from qmarl.run.rollout import Policy

__all__ = ["MicroBatcher", "shared_stats"]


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
        # greedy answers (the random walk samples, seeded; see qmarl.run.rollout.Policy)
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

"""A seeded model of the network between the vehicles and the master control.

``Link.parse("latency=50ms,jitter=20ms,loss=0.05")``. Each round, AMR k's ``state`` travels up
to the master control and its ``order`` back down; each one-way delay is
``max(0, latency + jitter * N(0, 1))`` and each message is lost with probability ``loss``,
drawn from a generator seeded by ``(seed, episode seed, round)`` -- a function of the run's
seed only, never of how fast the broker or the computer is (the twin's time, not the wall's).
An order is **on time** when neither message was lost and the round trip fits the vehicle's
dispatch window ``deadline`` (default 200 ms: how long an AMR docked at its bay waits for its
next order after reporting its state); otherwise the AMR follows its fallback (see
:mod:`factory3d.vda5050.twin`). The master control's own computing time is not part of the
model. ``Link()`` is the perfect link: every order on time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FALLBACKS", "Link", "LinkError"]

FALLBACKS = ("repeat", "rule", "onboard")
_UNITS = {"ms": 1e-3, "s": 1.0, "us": 1e-6}


class LinkError(ValueError):
    """A ``--link`` text that does not parse."""


@dataclass(frozen=True)
class Link:
    latency: float = 0.0
    """mean one-way delay, seconds"""
    jitter: float = 0.0
    """standard deviation of the one-way delay, seconds"""
    loss: float = 0.0
    """probability that one message is lost"""
    deadline: float = 0.2
    """seconds a docked AMR waits for its order before it follows its fallback"""
    fallback: str = "repeat"
    """what a vehicle does without an order in time: repeat its last order (the default; the
    on-board rule when it has none yet), the on-board ``rule`` (the emptiest warehouse, what it
    holds, no QC), or the ``onboard`` actor (the shared actor run on the AMR itself)"""
    seed: int = 0
    """seed of the link's draws (with the episode's seed and the round)"""

    @property
    def perfect(self) -> bool:
        return self.latency == 0 and self.jitter == 0 and self.loss == 0

    @classmethod
    def parse(cls, text: str | None) -> Link:
        """``key=value`` pairs separated by commas: latency, jitter, deadline (with a unit ms,
        s or us; a bare number is seconds), loss (a probability), fallback, seed."""
        if not text or text in ("none", "perfect"):
            return cls()
        values: dict = {}
        for part in text.split(","):
            key, sep, raw = part.strip().partition("=")
            if not sep or key not in ("latency", "jitter", "loss", "deadline", "fallback", "seed"):
                raise LinkError(
                    f"--link {text!r}: {part!r} is not key=value with key latency, jitter, "
                    "loss, deadline, fallback or seed"
                )
            if key == "fallback":
                if raw not in FALLBACKS:
                    raise LinkError(f"--link: fallback {raw!r} is none of {', '.join(FALLBACKS)}")
                values[key] = raw
                continue
            try:
                if key == "seed":
                    values[key] = int(raw)
                elif key == "loss":
                    values[key] = float(raw)
                else:
                    unit = next((u for u in _UNITS if raw.endswith(u)), None)
                    values[key] = float(raw[: -len(unit)] if unit else raw) * _UNITS.get(unit, 1.0)
            except ValueError:
                raise LinkError(f"--link: {key}={raw!r} is not a number") from None
        link = cls(**values)
        if not 0 <= link.loss <= 1:
            raise LinkError(f"--link: loss must be in [0, 1], got {link.loss}")
        if min(link.latency, link.jitter) < 0 or link.deadline <= 0:
            raise LinkError("--link: latency and jitter must be >= 0, deadline > 0")
        return link

    def on_time(self, episode_seed: int, round_index: int, n: int) -> np.ndarray:
        """(n,) bool: whether each AMR's order of this round arrives within its deadline."""
        if self.perfect:
            return np.ones(n, bool)
        rng = np.random.default_rng([self.seed, int(episode_seed), int(round_index)])
        delay = np.maximum(0.0, self.latency + self.jitter * rng.standard_normal((2, n)))
        lost = rng.random((2, n)) < self.loss
        return ~lost.any(axis=0) & (delay.sum(axis=0) <= self.deadline)

    def describe(self) -> dict:
        return {
            "latency_ms": 1e3 * self.latency,
            "jitter_ms": 1e3 * self.jitter,
            "loss": self.loss,
            "deadline_ms": 1e3 * self.deadline,
            "fallback": self.fallback,
            "seed": self.seed,
        }

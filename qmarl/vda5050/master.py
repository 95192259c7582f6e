"""The policy as a VDA 5050 master control.

:class:`MasterControl` receives the vehicles' ``connection``, ``factsheet`` and ``state``
messages, rebuilds every AMR's observation from what its vehicle reported (never from the
simulator), and, once every online vehicle of a fleet has reported the same round, decides all
of that fleet's actions in one batched call of the policy and returns one ``order`` per AMR.
It knows nothing of MQTT (every call takes one message and returns the ``(topic, message)``
pairs to publish) and nothing of the factory: the wire format comes from a codec the CLI hands
it (``factory3d.MasterCodec``), the decisions from ``act(obs (N, O)) -> actions (N,)``.

The observation layout is the factory's documented one (``qmarl.models.codec``): index bits
(``ceil(log2 N)``, most significant first), own load / c^A_max (the factsheet's
``maxLoadMass``), every warehouse's load / capacity, the load's precision and t / T -- the last
two left out for ``observation = "paper"``. Values are divided in float64 and rounded to
float32 once, as the factory does, so a perfect link gives the in-process numbers bit for bit.

Bad or unexpected messages (schema violations, unknown vehicles, a stale ``headerId``, a state
without the entries above) are one log line each and counted in :attr:`MasterControl.rejected`; a vehicle whose
``connection`` goes OFFLINE or CONNECTIONBROKEN is no longer waited for (its last will), and is
again once it reports ONLINE. A vehicle seen ONLINE (the retained message, when the master
control starts after the fleet) without a state yet is asked for one (``stateRequest``), so
either side may start first.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Fleet", "MasterControl"]

log = logging.getLogger("qmarl.vda5050")


@dataclass
class Fleet:
    """One factory's vehicles, ``serials`` in agent order."""

    manufacturer: str
    serials: list[str]
    max_load: dict = field(default_factory=dict)
    """serial -> the factsheet's maxLoadMass, kg"""
    online: dict = field(default_factory=dict)
    reports: dict = field(default_factory=dict)
    """serial -> its latest VehicleReport"""
    headers: dict = field(default_factory=dict)
    """(serial, kind) -> the last headerId received"""
    requested: set = field(default_factory=set)
    """serials asked for their state (``stateRequest``) on coming online"""
    decided: set = field(default_factory=set)
    """(episode, round) already ordered"""
    arrived: dict = field(default_factory=dict)
    """(episode, round) -> perf_counter of its first state (for latency figures)"""


class MasterControl:
    """Decides for the fleets ``fleets`` (manufacturer -> serials in agent order).

    ``act(obs (N, O)) -> actions (N,)`` is the policy; ``codec`` reads and writes the messages
    (``factory3d.MasterCodec``); ``paper`` drops precision and progress from the observation.
    ``on_decision(manufacturer, episode, round, seconds)`` sees each decision's latency from
    the round's first ``state`` to its orders being built. With ``batch``, fleets whose
    rounds are complete wait for :meth:`flush`, which decides them all in one call of the
    policy (many factories on one broker: one forward instead of one per factory).
    """

    def __init__(
        self,
        fleets: dict[str, list[str]],
        act: Callable[[np.ndarray], np.ndarray],
        codec,
        paper: bool = False,
        on_decision: Callable | None = None,
        batch: bool = False,
    ):
        self.fleets = {m: Fleet(m, list(s)) for m, s in fleets.items()}
        self.act, self.codec, self.paper = act, codec, paper
        self.on_decision, self.batch = on_decision, batch
        self._ready: list[tuple] = []
        self.rejected = 0
        self.orders = 0

    def subscriptions(self) -> list[str]:
        return [t for m in self.fleets for t in self.codec.subscriptions(m)]

    def handle(self, topic: str, payload: bytes | str) -> list[tuple[str, dict]]:
        """One received message; returns the orders to publish. Never raises for bad input."""
        try:
            kind, manufacturer, serial, msg = self.codec.parse(topic, payload)
        except ValueError as exc:  # MessageError is a ValueError
            return self._reject(str(exc))
        fleet = self.fleets.get(manufacturer)
        if fleet is None or serial not in fleet.serials:
            return self._reject(f"{kind} from unknown vehicle {manufacturer}/{serial}")
        try:
            news = self._received(fleet, kind, manufacturer, serial, msg)
        except (KeyError, TypeError, ValueError) as exc:  # MessageError, or unvalidated input
            return self._reject(f"{kind} of {manufacturer}/{serial}: {exc!s:.120}")
        out = []
        if (
            fleet.online.get(serial)
            and serial not in fleet.reports
            and serial not in fleet.requested
        ):
            # a vehicle that came online before this master control listened: ask its state
            fleet.requested.add(serial)
            out.append(
                self.codec.instant_actions(
                    manufacturer, serial, [(f"stateRequest-{serial}", "stateRequest", {})]
                )
            )
        return out + (self._maybe_decide(fleet) if news else [])

    def _received(self, fleet: Fleet, kind: str, manufacturer: str, serial: str, msg: dict):
        """Record one vehicle's message; whether it may complete a round."""
        last = fleet.headers.get((serial, kind), -1)
        if kind == "connection":  # a vehicle (re)connecting counts its headerIds from anew
            fleet.headers = {key: h for key, h in fleet.headers.items() if key[0] != serial}
        elif msg["headerId"] <= last:
            raise ValueError(f"stale headerId {msg['headerId']} (last {last})")
        fleet.headers[(serial, kind)] = msg["headerId"]
        if kind == "connection":
            state = msg["connectionState"]
            fleet.online[serial] = state == "ONLINE"
            if state != "ONLINE":
                fleet.requested.discard(serial)
            if state != "ONLINE":  # OFFLINE: it left in order; CONNECTIONBROKEN: its last will
                level = logging.INFO if state == "OFFLINE" else logging.WARNING
                log.log(level, "vda5050: %s/%s is %s", manufacturer, serial, state)
            return True
        if kind == "factsheet":
            fleet.max_load[serial] = self.codec.max_load(msg)
            return True
        if kind != "state":
            return False
        report = self.codec.report(msg)
        for err in report.errors:
            log.info("vda5050: %s/%s reports %s", manufacturer, serial, err.get("errorType"))
        fleet.reports[serial] = report
        fleet.online.setdefault(serial, True)
        fleet.arrived.setdefault((report.episode, report.round), time.perf_counter())
        return True

    def _reject(self, text: str) -> list:
        self.rejected += 1
        log.warning("vda5050: rejected: %s", text)
        return []

    def _maybe_decide(self, fleet: Fleet) -> list[tuple[str, dict]]:
        live = [s for s in fleet.serials if fleet.online.get(s, True)]
        reports = [fleet.reports.get(s) for s in live]
        if (
            not live
            or any(r is None for r in reports)
            or any(s not in fleet.max_load for s in live)
        ):
            return []
        key = (reports[0].episode, reports[0].round)
        if any((r.episode, r.round) != key for r in reports) or key in fleet.decided:
            return []
        if key[0] < 0:  # vehicles that have not started an episode yet
            return []
        if key[1] >= reports[0].rounds:  # the episode's last round has been driven
            return []
        fleet.decided.add(key)
        self._ready.append((fleet, key, live))
        return [] if self.batch else self.flush()

    @property
    def pending(self) -> bool:
        """Whether complete rounds wait for :meth:`flush`."""
        return bool(self._ready)

    def flush(self) -> list[tuple[str, dict]]:
        """Decide every fleet whose round is complete, in one call of the policy (with
        ``batch``; otherwise each fleet is decided as soon as its round is complete)."""
        ready, self._ready = self._ready, []
        if not ready:
            return []
        obs = [self.observations(fleet, live) for fleet, _, live in ready]
        actions = np.asarray(self.act(np.concatenate(obs))).reshape(-1)
        out, at = [], 0
        for (fleet, key, live), o in zip(ready, obs, strict=True):
            order_id = f"e{key[0]}r{key[1]}"
            out += [
                self.codec.order(
                    fleet.manufacturer,
                    s,
                    fleet.serials.index(s),
                    order_id,
                    self.codec.decision(a),
                    fleet.reports[s].timestamp,  # an answer to that state, on the fleet's clock
                )
                for s, a in zip(live, actions[at : at + len(o)], strict=True)
            ]
            at += len(o)
            if self.on_decision is not None:
                started = fleet.arrived.pop(key, None)
                self.on_decision(fleet.manufacturer, *key, time.perf_counter() - (started or 0.0))
        self.orders += len(out)
        return out

    def observations(self, fleet: Fleet, serials: list[str]) -> np.ndarray:
        """(len(serials), O) float32 observations rebuilt from the vehicles' reports."""
        n = len(fleet.serials)
        bits = max(1, math.ceil(math.log2(n)))
        rows = []
        for s in serials:
            r, k = fleet.reports[s], fleet.serials.index(s)
            index = [(k >> (bits - 1 - b)) & 1 for b in range(bits)]
            own = r.load / fleet.max_load[s]
            wh = np.asarray(r.warehouse_loads) / np.asarray(r.warehouse_capacities)
            row = [np.asarray(index, np.float32), np.float32([own]), wh.astype(np.float32)]
            if not self.paper:
                row += [np.float32([r.precision]), np.float32([r.round / r.rounds])]
            rows.append(np.concatenate(row))
        return np.stack(rows)

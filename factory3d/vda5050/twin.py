"""The factory's AMRs as VDA 5050 vehicles: a digital twin of the fleet.

:class:`FleetTwin` wraps a ``factory3d.FactoryEnv`` (either drive, or the abstract factory)
and speaks for each of its AMRs: it publishes ``connection``, ``factsheet`` and ``state`` and
executes the ``order``s and ``instantActions`` it receives. It knows nothing of MQTT: every
call takes one received message and returns the messages to send (:class:`Outgoing`), so the
same twin runs over a broker (:mod:`factory3d.vda5050.mqtt`) or an in-memory bus.

A round (one ``FactoryEnv.step``) starts when every AMR is docked at its bay and has reported
its ``state``; it is driven once every AMR has its errand for the round: the order it received
(read back by :meth:`RouteGraph.errand`) when the link (:class:`~factory3d.vda5050.link.Link`)
delivered it on time, else its fallback. A paused AMR (``startPause``) holds the round until
``stopPause``; a cancelled order (``cancelOrder``) makes the AMR wait for a new one. An AMR whose
MQTT connection is gone (:meth:`disconnected`) runs on its fallback until it is back.

What a vehicle reports is what the factory's public API shows: its load (``loads[0].weight``,
kg), the precision of that load and the warehouse loads its plant tells it (``information``
``loadPrecision``, ``warehouseLoads``, ``warehouseCapacities``; values as ``repr`` of the
float, so they travel exactly), the round (``information`` ``round``) and its position at its
bay. A bad message never raises: it becomes an error in the vehicle's next ``state.errors``
(``validationError``, ``orderError``, ``noRouteError``, ``orderUpdateError``) and one log line;
a message for a vehicle this twin does not have is a log line. A ``headerId`` not above the
last one is stale (a replayed order or instant action), except on an order the vehicle has not
seen: a master control that started again counts from 0, and is followed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from factory3d.vda5050 import messages as M
from factory3d.vda5050.graph import RouteGraph
from factory3d.vda5050.link import Link

__all__ = ["FleetTwin", "Outgoing", "TwinStats"]

log = logging.getLogger("factory3d.vda5050")
AMR_SIZE = {"width": 0.6, "length": 0.9, "heightMax": 0.5}  # m, the AMR model's footprint


@dataclass
class Outgoing:
    """One message to publish: ``topic``, the message, and MQTT's retain flag."""

    topic: str
    message: dict
    retain: bool = False


@dataclass
class TwinStats:
    """Counts of what the vehicles received, over the twin's life."""

    orders: int = 0
    """orders accepted and executed on time"""
    late: int = 0
    """orders the link delivered after the deadline or lost (fallback taken)"""
    rejected: int = 0
    """messages rejected (schema, unknown node, stale header, ...)"""
    fallbacks: int = 0
    """errands the vehicles chose themselves (late, lost, rejected, disconnected)"""
    rounds: int = 0
    by_error: dict = field(default_factory=dict)


class FleetTwin:
    """VDA 5050 vehicles ``amr0`` ... ``amr<N-1>`` of one factory environment ``env``.

    ``link`` models the network (default: perfect); ``onboard(obs (L, O)) -> actions (L,)``
    is the on-board actor for ``link.fallback == "onboard"``; ``manufacturer`` names the
    fleet in the topics (one per factory when several share a broker);
    ``validate_outgoing`` checks what the twin sends against the schemas as well (every
    receiver validates what it gets, so this is for tests: validation is the costly part of a
    message, docs/benchmarks.md);
    ``validate_incoming=False`` trusts the master control (a measurement of what validation
    costs, never a default).
    """

    def __init__(
        self,
        env,
        link: Link | None = None,
        onboard: Callable[[np.ndarray], np.ndarray] | None = None,
        manufacturer: str = M.MANUFACTURER,
        validate_outgoing: bool = False,
        validate_incoming: bool = True,
    ):
        self.env, self.link = env, link or Link()
        if self.link.fallback == "onboard" and onboard is None:
            raise ValueError("link fallback 'onboard' needs the on-board actor (onboard=...)")
        self.onboard, self.manufacturer = onboard, manufacturer
        self.validate_outgoing, self.validate_incoming = validate_outgoing, validate_incoming
        self.graph = RouteGraph.of_env(env)
        self.n = env.n
        self.serials = [f"amr{k}" for k in range(self.n)]
        self.index = {s: k for k, s in enumerate(self.serials)}
        self.warehouse_names = list(self.graph.warehouses)
        self.stats = TwinStats()
        self._headers: dict[tuple[str, str], int] = {}  # (serial, kind) -> last sent headerId
        self._seen: dict[tuple[str, str], int] = {}  # (serial, kind) -> last received headerId
        self.clock = 0.0  # seconds on the twin's clock
        self.episode = -1
        self.episode_seed = 0
        self.rewards: list[float] = []
        self.episode_info: dict | None = None
        self.online = np.ones(self.n, bool)
        self.paused = np.zeros(self.n, bool)
        self._obs = None
        self._last_action: list[int | None] = [None] * self.n
        self._last_order = [("", 0)] * self.n
        self._last_seq = [0] * self.n
        self._reset_round_state()

    # -- lifecycle ---------------------------------------------------------------------------------
    def connect_messages(self, k: int) -> list[Outgoing]:
        """What vehicle ``k`` publishes on connecting: ``connection`` ONLINE (retained) and its
        ``factsheet`` (retained); its ``state`` follows with the first :meth:`reset`."""
        self.online[k] = True
        return [self._connection(k, "ONLINE"), self._factsheet(k)]

    def last_will(self, k: int) -> Outgoing:
        """The ``connection`` CONNECTIONBROKEN message the broker sends if ``k`` drops."""
        return self._connection(k, "CONNECTIONBROKEN")

    def goodbye(self, k: int) -> Outgoing:
        """``connection`` OFFLINE: vehicle ``k`` leaves in an orderly way."""
        return self._connection(k, "OFFLINE")

    def disconnected(self, k: int) -> list[Outgoing]:
        """Vehicle ``k`` lost its connection: it runs on its fallback (and the round may now
        be complete)."""
        self.online[k] = False
        log.info("vda5050: %s disconnected; it follows its fallback", self.serials[k])
        return self._maybe_run_round()

    def reset(self, seed: int) -> list[Outgoing]:
        """A new episode (``env.reset(seed=seed)``): every vehicle's first ``state``."""
        self.episode += 1
        self.episode_seed = int(seed)
        self._obs, _ = self.env.reset(seed=seed)
        self.rewards, self.episode_info = [], None
        self._last_action = [None] * self.n
        self._last_order = [("", 0)] * self.n
        self._last_seq = [0] * self.n
        self._reset_round_state()
        return self._states()

    @property
    def done(self) -> bool:
        """Whether the episode's last round has been driven."""
        return self.episode_info is not None

    # -- receiving -----------------------------------------------------------------------------
    def handle(self, topic: str, payload: bytes | str) -> list[Outgoing]:
        """One received MQTT message; returns what to publish. Never raises for bad input."""
        parts = M.parse_topic(topic)
        if parts is None or parts.kind not in ("order", "instantActions"):
            log.debug("vda5050: ignored a message on topic %r", topic[:120])
            return []
        k = self.index.get(parts.serial)
        if k is None or parts[2] != self.manufacturer:
            log.warning("vda5050: %s for unknown vehicle %s/%s", parts.kind, parts[2], parts.serial)
            return []
        try:
            msg = M.decode(parts.kind, payload, self.validate_incoming)
            if msg.get("serialNumber") != parts.serial or msg["manufacturer"] != parts[2]:
                raise M.MessageError(
                    f"{parts.kind}: serialNumber/manufacturer do not match the topic"
                )
            key = (parts.serial, parts.kind)
            if msg["headerId"] <= self._seen.get(key, -1):
                if parts.kind == "instantActions" or msg["orderId"] == self._last_order[k][0]:
                    raise M.MessageError(
                        f"{parts.kind}: stale headerId {msg['headerId']} (last {self._seen[key]})",
                        references=[
                            {"referenceKey": "headerId", "referenceValue": str(msg["headerId"])}
                        ],
                    )
                # a new order with a lower headerId: a master control that started again
                log.info("vda5050: %s: headerIds start again (a new master control?)", parts.serial)
            self._seen[key] = msg["headerId"]
            if parts.kind == "order":
                return self._order(k, msg)
            return self._instant_actions(k, msg)
        except M.MessageError as exc:
            return self._reject(k, exc)
        except (KeyError, TypeError, ValueError) as exc:  # unvalidated (validate_incoming off)
            return self._reject(k, M.MessageError(f"{parts.kind}: malformed ({exc!r:.80})"))

    def expire(self) -> list[Outgoing]:
        """The round's wait is over (the caller's time-out): every AMR without an errand
        follows its fallback, a paused one included."""
        for k in np.flatnonzero(self._errand < 0):
            log.warning("vda5050: %s got no order in time; fallback", self.serials[k])
        self.paused[:] = False
        return self._maybe_run_round(force=True)

    def _order(self, k: int, msg: dict) -> list[Outgoing]:
        oid, upd = msg["orderId"], msg["orderUpdateId"]
        last_id, last_upd = self._last_order[k]
        if oid == last_id and upd <= last_upd:
            raise M.MessageError(
                f"order {oid}: orderUpdateId {upd} is not newer than {last_upd}",
                "orderUpdateError",
                [{"referenceKey": "orderId", "referenceValue": oid}],
            )
        if self._errand[k] >= 0 and self._from_order[k]:
            raise M.MessageError(
                f"order {oid}: {self.serials[k]} already has its errand for this round",
                "orderUpdateError",
                [{"referenceKey": "orderId", "referenceValue": oid}],
            )
        i, level, qc = self.graph.errand(k, msg)  # MessageError: noRouteError / orderError
        self._last_order[k] = (oid, upd)
        self._order_seq[k] = max(n["sequenceId"] for n in msg["nodes"])
        self._order_actions[k] = [
            (a["actionId"], a["actionType"]) for n in msg["nodes"] for a in n["actions"]
        ]
        if not self._on_time[k]:
            self.stats.late += 1
            log.info("vda5050: order %s for %s was late or lost on the link", oid, self.serials[k])
            self._errand[k] = self._fallback(k)
        else:
            self.stats.orders += 1
            self._errand[k] = self.env.encode_action(i, level, qc)
            self._from_order[k] = True
        return self._maybe_run_round()

    def _instant_actions(self, k: int, msg: dict) -> list[Outgoing]:
        out: list[Outgoing] = []
        for action in msg["actions"]:
            kind, aid = action["actionType"], action["actionId"]
            status = "FINISHED"
            if kind == "startPause":
                self.paused[k] = True
            elif kind == "stopPause":
                self.paused[k] = False
            elif kind == "cancelOrder":
                self._errand[k], self._from_order[k] = -1, False
            elif kind == "factsheetRequest":
                out.append(self._factsheet(k))
            elif kind != "stateRequest":
                status = "FAILED"
                self._add_error(
                    k,
                    M.MessageError(
                        f"instant action {kind!r} is not supported",
                        "unsupportedActionError",
                        [{"referenceKey": "actionId", "referenceValue": aid}],
                    ),
                )
            self._instant_states[k].append((aid, kind, status))
        out += self._maybe_run_round()
        if not out or all(o.topic.rsplit("/", 1)[1] != "state" for o in out):
            out.append(self._state(k))
        return out

    def _reject(self, k: int, exc: M.MessageError) -> list[Outgoing]:
        self.stats.rejected += 1
        self._add_error(k, exc)
        return [self._state(k)]

    def _add_error(self, k: int, exc: M.MessageError) -> None:
        self.stats.by_error[exc.error_type] = self.stats.by_error.get(exc.error_type, 0) + 1
        log.warning("vda5050: %s: %s: %s", self.serials[k], exc.error_type, exc)
        self._errors[k].append(M.error(exc.error_type, str(exc), references=exc.references))

    # -- rounds -------------------------------------------------------------------------------
    def _reset_round_state(self) -> None:
        self._errand = np.full(self.n, -1)
        self._from_order = np.zeros(self.n, bool)
        self._errors: list[list[dict]] = [[] for _ in range(self.n)]
        self._instant_states: list[list[tuple]] = [[] for _ in range(self.n)]
        self._order_actions: list[list[tuple]] = [[] for _ in range(self.n)]
        self._order_seq = [0] * self.n
        t = getattr(self.env, "t", 0)
        self._on_time = self.link.on_time(self.episode_seed, t, self.n)

    def _maybe_run_round(self, force: bool = False) -> list[Outgoing]:
        if self.done or self._obs is None:
            return []
        for k in np.flatnonzero((self._errand < 0) & ~self.online):
            self._errand[k] = self._fallback(k)
        if not force and ((self._errand < 0).any() or self.paused.any()):
            return []
        for k in np.flatnonzero(self._errand < 0):
            self._errand[k] = self._fallback(k)
        actions = {a: int(self._errand[k]) for k, a in enumerate(self.env.possible_agents)}
        self._obs, rewards, _, truncations, infos = self.env.step(actions)
        agent = self.env.possible_agents[0]
        self.rewards.append(float(rewards[agent]))
        factory = infos[agent]["factory"]
        self.clock += factory["sim_time"] or 60.0 * float(
            self.env.scenario.constants["round_minutes"]
        )
        self.stats.rounds += 1
        self._last_action = [int(a) for a in self._errand]
        finished = list(self._order_actions)
        self._last_seq = [int(s) for s in self._order_seq]
        if truncations[agent]:
            self.episode_info = factory["episode"]
        self._reset_round_state()
        return self._states(finished)

    def _fallback(self, k: int) -> int:
        """Vehicle ``k``'s own errand (see :class:`~factory3d.vda5050.link.Link.fallback`)."""
        self.stats.fallbacks += 1
        mode = self.link.fallback
        if mode == "repeat" and self._last_action[k] is not None:
            return self._last_action[k]
        if mode == "onboard":
            return int(np.asarray(self.onboard(self._obs[self.env.possible_agents[k]][None]))[0])
        env = self.env
        i = int(np.argmin(env.c_wh / env.c_wh_max))
        fits = np.flatnonzero(env.levels <= env.c_amr[k])
        return env.encode_action(i, int(fits[-1]) if len(fits) else 0, 0)

    # -- sending ------------------------------------------------------------------------------
    def _head(self, k: int, kind: str) -> dict:
        key = (self.serials[k], kind)
        self._headers[key] = self._headers.get(key, -1) + 1
        return M.header(self._headers[key], self.serials[k], self.clock, self.manufacturer)

    def _out(self, k: int, kind: str, message: dict, retain: bool = False) -> Outgoing:
        if self.validate_outgoing:
            M.validate(kind, message)
        return Outgoing(M.topic(self.serials[k], kind, self.manufacturer), message, retain)

    def _connection(self, k: int, state: str) -> Outgoing:
        return self._out(k, "connection", M.connection(self._head(k, "connection"), state), True)

    def _factsheet(self, k: int) -> Outgoing:
        env = self.env
        msg = self._head(k, "factsheet") | {
            "typeSpecification": {
                "seriesName": "qmarl-factory AMR",
                "agvKinematic": "DIFF",
                "agvClass": "CARRIER",
                "maxLoadMass": float(env.c_amr_max),
                "localizationTypes": ["NATURAL"],
                "navigationTypes": ["AUTONOMOUS"],
            },
            "physicalParameters": {
                "speedMin": 0.0,
                "speedMax": 1.0,
                "accelerationMax": 1.0,
                "decelerationMax": 1.0,
                **AMR_SIZE,
            },
            "protocolLimits": {
                "maxStringLens": {},
                "maxArrayLens": {},
                "timing": {"minOrderInterval": 0.0, "minStateInterval": 0.0},
            },
            "protocolFeatures": {
                "optionalParameters": [],
                "agvActions": [
                    {"actionType": kind, "actionScopes": scopes}
                    for kind, scopes in (
                        ("pick", ["NODE"]),
                        ("drop", ["NODE"]),
                        ("qualityCheck", ["NODE"]),
                        ("dropDefects", ["NODE"]),
                        ("startPause", ["INSTANT"]),
                        ("stopPause", ["INSTANT"]),
                        ("cancelOrder", ["INSTANT"]),
                        ("stateRequest", ["INSTANT"]),
                        ("factsheetRequest", ["INSTANT"]),
                    )
                ],
            },
            "agvGeometry": {},
            "loadSpecification": {"loadPositions": ["deck"]},
        }
        return self._out(k, "factsheet", msg, True)

    def _states(self, finished: list | None = None) -> list[Outgoing]:
        return [self._state(k, finished[k] if finished else ()) for k in range(self.n)]

    def _state(self, k: int, finished=()) -> Outgoing:
        env, bay = self.env, self.graph.bays[k]
        oid, upd = self._last_order[k] if self.episode >= 0 else ("", 0)
        ref = [
            {"referenceKey": "episode", "referenceValue": str(self.episode)},
            {"referenceKey": "round", "referenceValue": str(env.t)},
            {"referenceKey": "rounds", "referenceValue": str(env.horizon)},
        ]

        def info(kind: str, refs: list) -> dict:
            return {"infoType": kind, "infoLevel": "INFO", "infoReferences": refs}

        def exact(values) -> list:
            return [
                {"referenceKey": name, "referenceValue": repr(float(v))}
                for name, v in zip(self.warehouse_names, values, strict=True)
            ]

        done = [(aid, kind, "FINISHED") for aid, kind in finished]
        msg = self._head(k, "state") | {
            "orderId": oid,
            "orderUpdateId": upd,
            "lastNodeId": bay,
            "lastNodeSequenceId": self._last_seq[k],
            "nodeStates": [],
            "edgeStates": [],
            "driving": False,
            "paused": bool(self.paused[k]),
            "actionStates": [
                {"actionId": aid, "actionType": kind, "actionStatus": status}
                for aid, kind, status in done + self._instant_states[k]
            ],
            "batteryState": {"batteryCharge": 100.0, "charging": False},
            "operatingMode": "AUTOMATIC",
            "errors": list(self._errors[k]),
            "safetyState": {"eStop": "NONE", "fieldViolation": False},
            "loads": [
                {
                    "loadId": f"{self.serials[k]}-lcd",
                    "loadType": "LCD",
                    "weight": float(env.c_amr[k]),
                }
            ],
            "information": [
                info("round", ref),
                info(
                    "loadPrecision",
                    [{"referenceKey": "precision", "referenceValue": repr(float(env.p_amr[k]))}],
                ),
                info("warehouseLoads", exact(env.c_wh)),
                info("warehouseCapacities", exact(env.c_wh_max)),
            ],
        }
        if (pos := self.graph.position(bay)) is not None:
            msg["agvPosition"] = pos | {"theta": 0.0, "positionInitialized": True}
        return self._out(k, "state", msg)

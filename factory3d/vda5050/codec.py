"""The master control's side of the wire: reading the vehicles' messages, writing their orders.

A master control (``qmarl.vda5050``) never imports the factory; the CLI hands it a
:class:`MasterCodec`, which knows the VDA 5050 messages of this toolkit's vehicles and turns
them into plain numbers (:class:`VehicleReport`) and decisions ``(warehouse i, level p, QC q)``
back into schema-valid ``order`` messages on the route graph's nodes.
"""

from __future__ import annotations

from dataclasses import dataclass

from factory3d.vda5050 import messages as M
from factory3d.vda5050.graph import RouteGraph

__all__ = ["MasterCodec", "VehicleReport"]


@dataclass
class VehicleReport:
    """What one vehicle's ``state`` says, as numbers."""

    manufacturer: str
    serial: str
    episode: int
    round: int
    rounds: int
    load: float
    """kg on board (``loads[0].weight``)"""
    precision: float
    warehouse_loads: list[float]
    warehouse_capacities: list[float]
    warehouses: list[str]
    errors: list[dict]
    timestamp: str
    """the state's own (the vehicle's clock)"""


class MasterCodec:
    """Messages of a fleet of AMRs on a plan with warehouses and quantity
    ``levels`` (kg), from its route ``graph``; ``validate_outgoing`` checks the orders against
    the schema before they are sent (the vehicles validate them on receipt in any case)."""

    def __init__(
        self, graph: RouteGraph, validate_outgoing: bool = False, validate_incoming: bool = True
    ):
        self.graph = graph
        self.validate_incoming = validate_incoming
        self.levels = list(graph.levels)
        self.n_warehouses = len(graph.warehouses)
        self.validate_outgoing = validate_outgoing
        self._headers: dict[tuple[str, str], int] = {}

    @classmethod
    def of_env(cls, env, **kw) -> MasterCodec:
        return cls(RouteGraph.of_env(env), **kw)

    # -- reading ---------------------------------------------------------------------------------
    def parse(self, topic: str, payload: bytes | str) -> tuple[str, str, str, dict]:
        """``(kind, manufacturer, serial, message)`` of a vehicle's message, validated
        (unless ``validate_incoming`` is off); :class:`MessageError` if it is not one."""
        parts = M.parse_topic(topic)
        if parts is None or parts.kind not in ("state", "connection", "factsheet", "visualization"):
            raise M.MessageError(f"not a vehicle's VDA 5050 topic: {topic[:120]!r}")
        message = M.decode(parts.kind, payload, self.validate_incoming)
        if message.get("serialNumber") != parts.serial or message.get("manufacturer") != parts[2]:
            raise M.MessageError(f"{topic}: serialNumber/manufacturer do not match the topic")
        return parts.kind, parts[2], parts.serial, message

    @staticmethod
    def max_load(factsheet: dict) -> float:
        return float(factsheet["typeSpecification"]["maxLoadMass"])

    @staticmethod
    def report(state: dict) -> VehicleReport:
        """The numbers of a (validated) ``state``; :class:`MessageError` if an entry this
        fleet's vehicles always send is missing or malformed."""
        try:
            info = {
                i["infoType"]: i.get("infoReferences", []) for i in state.get("information", [])
            }
            rnd = {r["referenceKey"]: int(r["referenceValue"]) for r in info["round"]}
            loads = info["warehouseLoads"]
            caps = {
                r["referenceKey"]: float(r["referenceValue"]) for r in info["warehouseCapacities"]
            }
            names = [r["referenceKey"] for r in loads]
            return VehicleReport(
                manufacturer=state["manufacturer"],
                serial=state["serialNumber"],
                episode=rnd["episode"],
                round=rnd["round"],
                rounds=rnd["rounds"],
                load=float(state["loads"][0]["weight"]),
                precision=float(info["loadPrecision"][0]["referenceValue"]),
                warehouse_loads=[float(r["referenceValue"]) for r in loads],
                warehouse_capacities=[caps[w] for w in names],
                warehouses=names,
                errors=list(state["errors"]),
                timestamp=state["timestamp"],
            )
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise M.MessageError(
                f"state of {state.get('serialNumber')}: missing or bad {exc!s:.60}"
            ) from None

    def decision(self, action: int) -> tuple[int, int, int]:
        """``(warehouse i, level p, QC q)`` of a discrete action ``a = (i |P| + p) 2 + q``
        (the factory's action codec)."""
        a, n = int(action), len(self.levels)
        return a // (2 * n), (a // 2) % n, a % 2

    # -- writing ---------------------------------------------------------------------------------
    def order(
        self,
        manufacturer: str,
        serial: str,
        k: int,
        order_id: str,
        decision,
        timestamp: str | None = None,
    ) -> tuple[str, dict]:
        """``(topic, order)`` sending AMR ``k`` (``serial``) on errand ``decision = (i, p, q)``,
        stamped ``timestamp`` (the master control gives the one of the state it answers;
        default: the start of the twin's clock) -- never the wall clock, so the messages
        repeat with the seed."""
        key = (manufacturer, serial)
        self._headers[key] = self._headers.get(key, -1) + 1
        i, p, q = (int(x) for x in decision)
        head = M.header(self._headers[key], serial, 0.0, manufacturer)
        if timestamp is not None:
            head["timestamp"] = timestamp
        message = head | {
            "orderId": order_id,
            "orderUpdateId": 0,
            **self.graph.order_body(k, i, p, q),
        }
        if self.validate_outgoing:
            M.validate("order", message)
        return M.topic(serial, "order", manufacturer), message

    def instant_actions(
        self, manufacturer: str, serial: str, actions: list[tuple[str, str, dict]]
    ) -> tuple[str, dict]:
        key = (manufacturer, serial, "instantActions")
        self._headers[key] = self._headers.get(key, -1) + 1
        head = M.header(self._headers[key], serial, 0.0, manufacturer)
        return M.topic(serial, "instantActions", manufacturer), M.instant_actions(head, actions)

    @staticmethod
    def subscriptions(manufacturer: str = "+") -> list[str]:
        return [M.topic("+", kind, manufacturer) for kind in ("connection", "factsheet", "state")]

    encode = staticmethod(M.encode)

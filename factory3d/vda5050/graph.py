"""The floor plan as a VDA 5050 route graph, and an errand as an order on it.

Nodes are the plan's stations: each AMR's bay ``bay<k>`` (its spawn pose, where it picks up),
the QC bay ``qc`` and its defect point ``defect``, and every warehouse dock under its own name.
An errand ``(warehouse i, quantity p, QC q)`` of AMR k is the order

    bay<k> [pick p kg] -> (qc [qualityCheck] -> defect [dropDefects] if q) -> <warehouse> [drop p kg] -> bay<k>

with even ``sequenceId``s on the nodes, odd ones on the edges between them, everything released
(this twin takes no horizon). :meth:`RouteGraph.errand` reads such an order back and rejects
anything else with a :class:`~factory3d.vda5050.messages.MessageError` of the VDA 5050 error
type a vehicle reports (``noRouteError`` for a node the plan lacks, ``orderError`` otherwise).
"""

from __future__ import annotations

import math

from factory3d.vda5050.messages import MessageError

__all__ = ["RouteGraph"]

PICK, DROP, QC, DROP_DEFECTS = "pick", "drop", "qualityCheck", "dropDefects"


class RouteGraph:
    """The route graph of a factory of ``n`` AMRs with warehouses ``warehouses`` (names) and
    quantity ``levels`` (kg); ``positions`` (node id -> (x, y)) where the plan has geometry."""

    def __init__(
        self,
        n: int,
        warehouses: list[str],
        levels,
        positions: dict | None = None,
        map_id: str = "factory",
    ):
        self.n, self.warehouses = n, list(warehouses)
        self.levels = [float(v) for v in levels]
        self.bays = [f"bay{k}" for k in range(n)]
        self.nodes = set(self.bays) | {"qc", "defect"} | set(self.warehouses)
        self.positions = positions or {}
        self.map_id = map_id

    @classmethod
    def of_env(cls, env) -> RouteGraph:
        """The graph of a ``factory3d.FactoryEnv`` (positions from its floor plan, if any)."""
        sc = env.scenario
        names = [w.name for w in sc.warehouses]
        positions = {}
        if hasattr(sc, "spawns"):  # the physics factory's plan (the abstract one has no geometry)
            stations = [(f"bay{k}", s) for k, s in enumerate(sc.spawns[: env.n])]
            stations += [("qc", sc.qc), ("defect", sc.defect)]
            stations += list(zip(names, sc.warehouses, strict=True))
            positions = {node: (float(s.pos[0]), float(s.pos[1])) for node, s in stations}
        return cls(env.n, names, env.levels, positions, map_id=sc.name)

    def position(self, node: str) -> dict | None:
        if node not in self.positions:
            return None
        x, y = self.positions[node]
        return {"x": x, "y": y, "mapId": self.map_id}

    # -- master control's side -------------------------------------------------------------------
    def order_body(self, k: int, warehouse: int, level: int, qc: int) -> dict:
        """``nodes`` and ``edges`` of AMR ``k``'s errand."""
        kg = self.levels[level]
        stops = [(self.bays[k], [self._action(PICK, k, 0, kg)])]
        if qc:
            stops += [
                ("qc", [self._action(QC, k, 1)]),
                ("defect", [self._action(DROP_DEFECTS, k, 2)]),
            ]
        stops += [(self.warehouses[warehouse], [self._action(DROP, k, 3, kg)]), (self.bays[k], [])]
        nodes, edges = [], []
        for j, (node, actions) in enumerate(stops):
            entry = {"nodeId": node, "sequenceId": 2 * j, "released": True, "actions": actions}
            if (pos := self.position(node)) is not None:
                entry["nodePosition"] = pos
            nodes.append(entry)
            if j:
                a = stops[j - 1][0]
                edges.append(
                    {
                        "edgeId": f"{a}->{node}",
                        "sequenceId": 2 * j - 1,
                        "released": True,
                        "startNodeId": a,
                        "endNodeId": node,
                        "actions": [],
                    }
                )
        return {"nodes": nodes, "edges": edges}

    @staticmethod
    def _action(kind: str, k: int, j: int, kg: float | None = None) -> dict:
        action = {"actionId": f"amr{k}-{kind}-{j}", "actionType": kind, "blockingType": "HARD"}
        if kg is not None:
            action["actionParameters"] = [{"key": "quantity", "value": kg}]
        return action

    # -- the vehicle's side ----------------------------------------------------------------------
    def errand(self, k: int, order: dict) -> tuple[int, int, int]:
        """``(warehouse i, level p, QC q)`` of a (schema-valid) order for AMR ``k``."""
        nodes = sorted(order["nodes"], key=lambda n: n["sequenceId"])
        edges = sorted(order["edges"], key=lambda e: e["sequenceId"])
        ids = [n["nodeId"] for n in nodes]
        ref = [{"referenceKey": "orderId", "referenceValue": order["orderId"]}]
        unknown = [i for i in ids if i not in self.nodes]
        if unknown:
            ref.append({"referenceKey": "nodeId", "referenceValue": unknown[0]})
            raise MessageError(
                f"order: node {unknown[0]!r} is not on the plan", "noRouteError", ref
            )

        def bad(text: str):
            return MessageError(f"order {order['orderId']}: {text}", "orderError", ref)

        if [n["sequenceId"] for n in nodes] != list(range(0, 2 * len(nodes), 2)):
            raise bad("node sequenceIds must be 0, 2, 4, ...")
        links = [(e["sequenceId"], e["startNodeId"], e["endNodeId"]) for e in edges]
        if links != [(2 * j + 1, a, b) for j, (a, b) in enumerate(zip(ids, ids[1:], strict=False))]:
            raise bad("edges must join consecutive nodes with sequenceIds 1, 3, 5, ...")
        if not all(x["released"] for x in nodes + edges):
            raise bad("this vehicle takes fully released orders only (no horizon)")
        bay = self.bays[k]
        if len(ids) not in (3, 5) or ids[0] != bay or ids[-1] != bay:
            raise bad(f"an errand starts and ends at {bay}, with 1 or 3 stops between")
        via, dock = ids[1:-2], ids[-2]
        if via not in ([], ["qc", "defect"]) or dock not in self.warehouses:
            raise bad(f"stops {ids[1:-1]} are not [qc, defect,] <warehouse>")
        kg = self._quantity(nodes[-2], DROP, bad)
        if self._quantity(nodes[0], PICK, bad) != kg:
            raise bad("pick and drop quantities differ")
        level = next((j for j, v in enumerate(self.levels) if math.isclose(v, kg)), None)
        if level is None:
            raise bad(f"quantity {kg} kg is none of the levels {self.levels}")
        return self.warehouses.index(dock), level, int(bool(via))

    @staticmethod
    def _quantity(node: dict, kind: str, bad) -> float:
        acts = [a for a in node["actions"] if a["actionType"] == kind]
        if len(acts) != 1:
            raise bad(f"node {node['nodeId']} needs one {kind!r} action")
        params = {p["key"]: p["value"] for p in acts[0].get("actionParameters", [])}
        kg = params.get("quantity")
        if isinstance(kg, bool) or not isinstance(kg, int | float):
            raise bad(f"{kind} at {node['nodeId']} needs a numeric 'quantity' parameter")
        return float(kg)

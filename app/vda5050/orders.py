"""Orders from a path of nodes: the base released as traffic allows, the rest horizon.

Sequence ids are even for nodes (node i is ``2i``) and odd for edges (the edge
after node i is ``2i + 1``), so they run across every update of one order. An
update (``orderUpdateId`` + 1) starts at the last base node it stitches to and
never resends earlier base nodes (VDA 5050 §6.6.2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from app.vda5050.protocol import Dialect

__all__ = ["Node", "OrderPlan", "load_action", "node_id"]


@dataclass(frozen=True)
class Node:
    """One node: its stable id, where it is on the site map, its actions."""

    node_id: str
    x: float
    y: float
    actions: tuple[dict[str, Any], ...] = ()
    theta: float | None = None  # None: the way the path goes on from it


def node_id(x: float, y: float, name: str | None = None) -> str:
    """A place's name, or the position to the centimetre: the same spot always
    gets the same id, across orders."""
    return name if name else f"x{x:.2f}_y{y:.2f}"


def load_action(
    kind: str, action_id: str, load_id: str, station_type: str, load_type: str
) -> dict[str, Any]:
    """A HARD ``pick`` or ``drop`` of load ``load_id``."""
    return {
        "actionType": kind,
        "actionId": action_id,
        "blockingType": "HARD",
        "actionParameters": [
            {"key": "loadId", "value": load_id},
            {"key": "stationType", "value": station_type},
            {"key": "loadType", "value": load_type},
        ],
    }


class OrderPlan:
    """One order's nodes and how much of it is released (``base`` nodes)."""

    def __init__(
        self,
        order_id: str,
        nodes: Sequence[Node],
        map_id: str,
        d: Dialect,
        deviation_m: float = 0.5,
        first_deviation_m: float = 1.0,
    ) -> None:
        if not nodes:
            raise ValueError("an order needs at least one node")
        self.order_id = order_id
        self.nodes = tuple(nodes)
        self.map_id = map_id
        self.dialect = d
        self.deviation_m = deviation_m
        self.first_deviation_m = first_deviation_m
        self.update_id = 0
        self.base = 0  # nodes released so far

    @property
    def complete(self) -> bool:
        """Every node is released."""
        return self.base >= len(self.nodes)

    def _heading(self, i: int) -> float:
        """The node's own theta, else the way the path goes on at node i (the
        way it came, at the last)."""
        nodes = self.nodes
        own = nodes[i].theta
        if own is not None:
            return round(float(own), 4)
        a, b = (i, i + 1) if i + 1 < len(nodes) else (i - 1, i)
        if a < 0:
            return 0.0
        return round(math.atan2(nodes[b].y - nodes[a].y, nodes[b].x - nodes[a].x), 4)

    def _node(self, i: int, released: bool) -> dict[str, Any]:
        n = self.nodes[i]
        dev = self.first_deviation_m if i == 0 else self.deviation_m
        return {
            "nodeId": n.node_id,
            "sequenceId": 2 * i,
            "released": released,
            "nodePosition": {
                "x": n.x,
                "y": n.y,
                # the 2.0.0 state schema wants theta on every node it echoes;
                # any heading is accepted on arrival
                "theta": self._heading(i),
                "allowedDeviationTheta": 3.1415,  # pi, at most the schema's
                "mapId": self.map_id,
                self.dialect.deviation_key: dev,
            },
            "actions": list(n.actions),
        }

    def _edge(self, i: int, released: bool) -> dict[str, Any]:
        a, b = self.nodes[i], self.nodes[i + 1]
        return {
            "edgeId": f"{a.node_id}--{b.node_id}",
            "sequenceId": 2 * i + 1,
            "released": released,
            "startNodeId": a.node_id,
            "endNodeId": b.node_id,
            "actions": [],
        }

    def _body(self, first: int, base: int) -> dict[str, Any]:
        n = len(self.nodes)
        return {
            "orderId": self.order_id,
            "orderUpdateId": self.update_id,
            "nodes": [self._node(i, i < base) for i in range(first, n)],
            "edges": [self._edge(i, i + 1 < base) for i in range(first, n - 1)],
        }

    def order(self, base: int) -> dict[str, Any]:
        """The first message: nodes ``[0, base)`` released (at least one)."""
        self.base = max(1, min(base, len(self.nodes)))
        self.update_id = 0
        return self._body(0, self.base)

    def update(self, base: int) -> dict[str, Any] | None:
        """An order update releasing nodes up to ``base``, stitched at the last base
        node; None if that releases nothing new."""
        base = min(base, len(self.nodes))
        if base <= self.base:
            return None
        first = self.base - 1
        self.base = base
        self.update_id += 1
        return self._body(first, base)

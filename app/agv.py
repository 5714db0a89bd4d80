"""Our own VDA 5050 2.1.0 vehicle: one simulated differential-drive robot on the broker.

``dispatcher agv --serial S --pose x,y,theta`` runs it. It accepts orders and
order updates (stitched at the last base node, or rejected with
``orderUpdateError``), drives node to node along the released base (turning on
the spot, then driving, by the unicycle model of :mod:`control`), runs HARD
``pick`` / ``drop`` actions at nodes, and the instant actions ``cancelOrder``,
``startPause``, ``stopPause`` and ``stateRequest``. It publishes ``state`` every
``state_period_s`` and at once on every change, ``connection`` ONLINE (retained)
at connect, OFFLINE on a clean stop, and CONNECTIONBROKEN as its last will.
Integrators can test against it; the tests run many at once.
"""

from __future__ import annotations

import math
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.settings import MqttEndpoint
from app.vda5050 import (
    Headers,
    Link,
    Rejected,
    dialect,
    parse,
    schema_errors,
    topic,
)
from control import integrate

__all__ = ["AgvParams", "SimulatedAgv"]

_ACTIONS = ("pick", "drop")
_INSTANT = ("cancelOrder", "startPause", "stopPause", "stateRequest")


@dataclass(frozen=True)
class AgvParams:
    """How the simulated vehicle moves and acts."""

    speed_mps: float = 1.0
    turn_rps: float = 1.5
    action_s: float = 1.0  # each of INITIALIZING and RUNNING of pick and drop
    state_period_s: float = 1.0
    dt: float = 0.05
    reach_m: float = 0.05
    deviation_m: float = 0.5  # where a node allows none
    drain_per_s: float = 0.005  # battery % per second driving


@dataclass
class _Action:
    action: dict[str, Any]
    status: str = "WAITING"
    since: float = 0.0
    result: str = ""


@dataclass
class _Order:
    order_id: str
    update_id: int
    nodes: list[dict[str, Any]]  # not yet reached, in order
    edges: list[dict[str, Any]]
    actions: dict[str, _Action] = field(default_factory=dict)


class SimulatedAgv:
    """One vehicle: its pose, its order, and the messages in and out."""

    def __init__(
        self,
        broker: MqttEndpoint,
        serial: str,
        pose: tuple[float, float, float],
        manufacturer: str = "dispatcher",
        interface: str = "uagv",
        map_id: str = "warehouse-demo",
        version: str = "2.1.0",
        params: AgvParams | None = None,
    ) -> None:
        self.dialect = dialect(version)
        self.params = params or AgvParams()
        self.map_id = map_id
        self.pose = np.array(pose, dtype=float)
        self.headers = Headers(self.dialect, manufacturer, serial)
        self.order: _Order | None = None
        self.last_node_id = ""
        self.last_seq = 0
        self.paused = False
        self.driving = False
        self.battery = 100.0
        self.load: str | None = None
        self.errors: list[dict[str, Any]] = []
        self.instant: dict[str, _Action] = {}
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._stop = threading.Event()
        self._changed = True
        self._last_state = -math.inf
        self.now = 0.0

        def name(sub: str) -> str:
            return topic(interface, self.dialect, manufacturer, serial, sub)

        self._topic = name
        broken = self.headers.header("connection") | {
            "connectionState": "CONNECTIONBROKEN"
        }
        self.link = Link(
            broker.host,
            broker.port,
            [
                (name("order"), 0),
                (name("instantActions"), self.dialect.qos["instantActions"]),
            ],
            lambda t, p: self._inbox.put((t.rsplit("/", 1)[-1], p)),
            self._connected,
            broker.tls,
            broker.username,
            broker.password,
            client_id=f"agv-{manufacturer}-{serial}",
            will=(name("connection"), broken, 1),
        )

    # -- connection ----------------------------------------------------------------

    def _connected(self, up: bool) -> None:
        if up:
            self._publish("connection", {"connectionState": "ONLINE"}, retain=True)
            self._changed = True

    def _publish(self, sub: str, body: dict[str, Any], retain: bool = False) -> None:
        msg = self.headers.header(sub) | body
        self.link.publish(self._topic(sub), msg, self.dialect.qos.get(sub, 0), retain)

    def run(self, seconds: float | None = None) -> None:
        """Connect, then step in real time until :meth:`stop` (or ``seconds``)."""
        self.link.start()
        t0 = time.monotonic()
        next_at = t0
        try:
            while not self._stop.is_set():
                self.now = time.monotonic() - t0
                if seconds is not None and self.now >= seconds:
                    break
                self.step()
                next_at += self.params.dt
                self._stop.wait(max(0.0, next_at - time.monotonic()))
        finally:
            if self.link.connected:
                self._publish("connection", {"connectionState": "OFFLINE"}, True)
                time.sleep(0.1)
            self.link.stop()

    def stop(self) -> None:
        """End :meth:`run` cleanly (connection OFFLINE)."""
        self._stop.set()

    # -- one step ------------------------------------------------------------------

    def step(self) -> None:
        """Take what arrived, move, run actions, publish state when due."""
        while True:
            try:
                sub, payload = self._inbox.get_nowait()
            except queue.Empty:
                break
            self._take(sub, payload)
        self._act()
        self._move()
        if self._changed or self.now - self._last_state >= self.params.state_period_s:
            self._publish("state", self.state())
            self._last_state = self.now
            self._changed = False

    def _error(self, kind: str, text: str, level: str = "WARNING") -> None:
        self.errors = [
            {
                "errorType": kind,
                "errorLevel": level,
                "errorDescription": text,
                "errorReferences": [],
            }
        ]
        self._changed = True

    def _take(self, sub: str, payload: bytes) -> None:
        try:
            msg = parse(payload)
        except Rejected as exc:
            self._error("validationError", f"{sub}: {exc}")
            return
        kind = "order" if sub == "order" else "instantActions"
        problems = schema_errors(msg, self.dialect.version, kind)
        if problems:
            self._error("validationError", f"{sub}: {problems[0]}")
            return
        if sub == "order":
            self._take_order(msg)
        else:
            for a in msg[self.dialect.instant_key]:
                self._take_instant(a)

    def _take_order(self, msg: dict[str, Any]) -> None:
        o = self.order
        oid, uid = msg["orderId"], msg["orderUpdateId"]
        nodes = sorted(msg["nodes"], key=lambda n: n["sequenceId"])
        edges = sorted(msg["edges"], key=lambda e: e["sequenceId"])
        if o is not None and oid == o.order_id:
            if uid <= o.update_id:
                return  # a repeat: nothing new
            stitch = nodes[0]
            base_end = self._base_end()
            if (stitch["nodeId"], stitch["sequenceId"]) != base_end:
                self._error(
                    "orderUpdateError",
                    f"update {uid} starts at {stitch['nodeId']}/{stitch['sequenceId']}"
                    f", not the last base node {base_end[0]}/{base_end[1]}",
                )
                return
            reached = (self.last_node_id, self.last_seq) == base_end
            o.nodes = [n for n in o.nodes if n["released"]]
            if o.nodes and (o.nodes[-1]["nodeId"], o.nodes[-1]["sequenceId"]) == (
                base_end
            ):
                o.nodes.pop()
            o.nodes += nodes[1:] if reached else nodes
            o.edges = [e for e in o.edges if e["released"]] + edges
            o.update_id = uid
            self._add_actions(o, nodes)
            self.errors = []
            self._changed = True
            return
        if o is not None and (any(n["released"] for n in o.nodes) or self._busy(o)):
            self._error("orderError", f"order {oid}: order {o.order_id} still runs")
            return
        first = nodes[0]
        pos = first.get("nodePosition")
        if pos is not None:
            dev = pos.get(self.dialect.deviation_key) or self.params.deviation_m
            d = math.hypot(pos["x"] - self.pose[0], pos["y"] - self.pose[1])
            if d > dev:
                self._error(
                    "noRouteError",
                    f"order {oid}: first node {first['nodeId']} is {d:.2f} m away "
                    f"(allowed {dev:.2f})",
                )
                return
        new = _Order(oid, uid, nodes, edges)
        self._add_actions(new, nodes)
        self.order = new
        self.errors = []
        self._changed = True

    def _base_end(self) -> tuple[str, int]:
        o = self.order
        assert o is not None
        released = [n for n in o.nodes if n["released"]]
        if released:
            return released[-1]["nodeId"], released[-1]["sequenceId"]
        return self.last_node_id, self.last_seq

    @staticmethod
    def _add_actions(o: _Order, nodes: list[dict[str, Any]]) -> None:
        for n in nodes:
            for a in n["actions"]:
                o.actions.setdefault(a["actionId"], _Action(a))

    @staticmethod
    def _busy(o: _Order) -> bool:
        return any(a.status not in ("FINISHED", "FAILED") for a in o.actions.values())

    def _take_instant(self, a: dict[str, Any]) -> None:
        kind, aid = a["actionType"], a["actionId"]
        act = self.instant[aid] = _Action(a, "FINISHED", self.now)
        self._changed = True
        if kind == "cancelOrder":
            o = self.order
            if o is None:
                act.status, act.result = "FAILED", "no order to cancel"
                self._error("noOrderToCancel", "cancelOrder: no order runs")
                return
            for x in o.actions.values():
                if x.status not in ("FINISHED", "FAILED"):
                    x.status, x.result = "FAILED", "order canceled"
            o.nodes, o.edges = [], []
            self.driving = False
        elif kind == "startPause":
            self.paused = True
        elif kind == "stopPause":
            self.paused = False
        elif kind == "stateRequest":
            pass
        else:
            act.status, act.result = "FAILED", f"{kind} is not supported"

    def _act(self) -> None:
        """Actions of the node the vehicle stands on, one at a time (all HARD)."""
        o = self.order
        if o is None or self.paused:
            return
        for a in o.actions.values():
            if a.status == "WAITING" and self._at_action_node(a):
                kind = a.action["actionType"]
                if kind not in _ACTIONS:
                    a.status, a.result = "FAILED", f"{kind} is not supported"
                elif kind == "pick" and self.load is not None:
                    a.status, a.result = "FAILED", "a load is already on"
                elif kind == "drop" and self.load is None:
                    a.status, a.result = "FAILED", "no load to drop"
                else:
                    a.status, a.since = "INITIALIZING", self.now
                self._changed = True
                return
            if a.status in ("INITIALIZING", "RUNNING"):
                if self.now - a.since >= self.params.action_s:
                    if a.status == "INITIALIZING":
                        a.status, a.since = "RUNNING", self.now
                    else:
                        a.status = "FINISHED"
                        a.result = f"{a.action['actionType']} done"
                        load = _param(a.action, "loadId")
                        self.load = (
                            str(load) if a.action["actionType"] == "pick" else None
                        )
                    self._changed = True
                return

    def _at_action_node(self, a: _Action) -> bool:
        """Whether the vehicle stands on the node that holds action ``a``."""
        o = self.order
        assert o is not None
        # a node leaves ``nodes`` once reached: then its actions may run
        return not any(a.action in n["actions"] for n in o.nodes)

    def _on(self, node: dict[str, Any]) -> bool:
        pos = node.get("nodePosition")
        if pos is None:
            return True
        return math.hypot(pos["x"] - self.pose[0], pos["y"] - self.pose[1]) < (
            self.params.reach_m
        )

    def _arrive(self, node: dict[str, Any]) -> None:
        o = self.order
        assert o is not None
        o.nodes.remove(node)
        o.edges = [e for e in o.edges if e["sequenceId"] > node["sequenceId"]]
        self.last_node_id, self.last_seq = node["nodeId"], node["sequenceId"]
        self._changed = True

    def _move(self) -> None:
        o = self.order
        dt = self.params.dt
        target = None
        acting = o is not None and any(
            a.status in ("INITIALIZING", "RUNNING") for a in o.actions.values()
        )
        free = not (self.paused or acting)
        if free and o is not None and o.nodes and o.nodes[0]["released"]:
            target = o.nodes[0]
        if target is None:
            if self.driving:
                self.driving = False
                self._changed = True
            return
        pos = target.get("nodePosition")
        if pos is None or self._on(target):
            self._arrive(target)
            return
        dx, dy = pos["x"] - self.pose[0], pos["y"] - self.pose[1]
        d = math.hypot(dx, dy)
        err = math.atan2(
            math.sin(math.atan2(dy, dx) - self.pose[2]),
            math.cos(math.atan2(dy, dx) - self.pose[2]),
        )
        p = self.params
        w = max(-p.turn_rps, min(p.turn_rps, err / dt))
        v = 0.0 if abs(err) > 0.3 else min(p.speed_mps, d / dt) * math.cos(err)
        self.pose = integrate(self.pose, np.array([v, w]), dt)[0]
        self.pose[2] = math.atan2(math.sin(self.pose[2]), math.cos(self.pose[2]))
        self.battery = max(0.0, self.battery - p.drain_per_s * dt)
        if not self.driving:
            self.driving = True
            self._changed = True

    # -- state ---------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The ``state`` message's body."""
        o = self.order
        actions = list(self.instant.values()) + (
            list(o.actions.values()) if o is not None else []
        )
        return {
            "orderId": o.order_id if o is not None else "",
            "orderUpdateId": o.update_id if o is not None else 0,
            "lastNodeId": self.last_node_id,
            "lastNodeSequenceId": self.last_seq,
            "driving": self.driving,
            "paused": self.paused,
            "operatingMode": "AUTOMATIC",
            "nodeStates": [
                {
                    "nodeId": n["nodeId"],
                    "sequenceId": n["sequenceId"],
                    "released": n["released"],
                }
                for n in (o.nodes if o is not None else [])
            ],
            "edgeStates": [
                {
                    "edgeId": e["edgeId"],
                    "sequenceId": e["sequenceId"],
                    "released": e["released"],
                }
                for e in (o.edges if o is not None else [])
            ],
            "agvPosition": {
                "x": round(float(self.pose[0]), 4),
                "y": round(float(self.pose[1]), 4),
                "theta": round(float(self.pose[2]), 4),
                "mapId": self.map_id,
                "positionInitialized": True,
            },
            "velocity": {"vx": 0.0, "vy": 0.0, "omega": 0.0},
            "loads": [] if self.load is None else [{"loadId": self.load}],
            "actionStates": [
                {
                    "actionId": a.action["actionId"],
                    "actionType": a.action["actionType"],
                    "actionStatus": a.status,
                    **({"resultDescription": a.result} if a.result else {}),
                }
                for a in actions
            ],
            "batteryState": {
                "batteryCharge": round(self.battery, 2),
                "charging": False,
            },
            "errors": self.errors,
            "safetyState": {"eStop": "NONE", "fieldViolation": False},
        }


def _param(action: dict[str, Any], key: str) -> Any:
    for p in action.get("actionParameters", []):
        if p["key"] == key:
            return p["value"]
    return None


def run_agv(agv: SimulatedAgv) -> None:
    """Run until SIGINT or SIGTERM, then say OFFLINE."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: agv.stop())
    agv.run()

"""One vehicle as master control sees it: the order it runs, and what its state says.

Pure of MQTT: :class:`Vehicle` turns a task into messages to publish and a
received state into :class:`Report` s of progress (``picked``, ``dropped``,
``failed``, ``canceled``, ``fault``, ``stale``), or raises
:class:`~app.vda5050.protocol.Rejected` and changes nothing.
"""

from __future__ import annotations

import json
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from app.vda5050.orders import Node, OrderPlan, load_action, node_id
from app.vda5050.protocol import Dialect, Headers, Rejected, validate

__all__ = ["REJECTIONS", "Outgoing", "Report", "Vehicle", "parse"]

REJECTIONS = ("validationError", "orderError", "orderUpdateError", "noRouteError")
"""Error types by which a vehicle refuses an order (they end or requeue its task)."""
_ENDED = ("FINISHED", "FAILED")


@dataclass(frozen=True)
class Outgoing:
    """A message to publish on the vehicle's ``subtopic``."""

    subtopic: str
    message: dict[str, Any]


@dataclass(frozen=True)
class Report:
    """What a state meant: ``kind`` happened to ``task`` (None: to the vehicle)."""

    kind: str
    task: str | None
    detail: str = ""


def parse(payload: bytes | str) -> dict[str, Any]:
    """A message's JSON object, or :class:`Rejected` (``malformed``)."""
    try:
        msg = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise Rejected("malformed", f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise Rejected("malformed", "not a JSON object")
    return msg


class Vehicle:
    """Master control's side of one AGV: orders out, state in."""

    def __init__(
        self,
        robot_id: str,
        manufacturer: str,
        serial: str,
        d: Dialect,
        map_id: str,
        station_type: str = "floor",
        load_type: str = "EPAL",
        deviation_m: float = 0.5,
    ) -> None:
        self.robot_id = robot_id
        self.manufacturer = manufacturer
        self.serial = serial
        self.dialect = d
        self.map_id = map_id
        self.station_type = station_type
        self.load_type = load_type
        self.deviation_m = deviation_m
        self.headers = Headers(d, manufacturer, serial)
        self.connection = "OFFLINE"  # until the vehicle says otherwise
        self.pose: tuple[float, float, float] | None = None
        self.charge: float | None = None  # 0 to 1
        self.paused = False
        self.fatal = False
        self.plan: OrderPlan | None = None
        self.task: str | None = None
        self.reached = -1  # index of the plan's last node reached
        self.picked = False
        self._pick: str | None = None
        self._drop: str | None = None
        self._failed = False
        self.canceling: str | None = None  # the task a cancelOrder is for
        self._cancel_id: str | None = None
        self._sent: deque[str] = deque(maxlen=256)
        self._known: set[str] = set()
        self._errors: set[str] = set()
        self._stale_sent: str | None = None

    # -- out ---------------------------------------------------------------------

    def _out(self, subtopic: str, body: dict[str, Any]) -> Outgoing:
        msg = self.headers.header(subtopic) | body
        return Outgoing(subtopic, msg)

    def _remember(self, action_id: str) -> None:
        if len(self._sent) == self._sent.maxlen:
            self._known.discard(self._sent[0])
        self._sent.append(action_id)
        self._known.add(action_id)

    def start(
        self,
        task: str,
        points: Sequence[tuple[float, float]],
        pick: int,
        names: Sequence[str | None] | None = None,
        heading: float | None = None,
        stations: tuple[str | None, str | None] = (None, None),
    ) -> OrderPlan:
        """Plan a new order for ``task`` along ``points`` (first: where the vehicle
        stands; last: the dropoff), picking at node ``pick``; :meth:`order` sends
        it. ``heading``: the vehicle's own, given as the first node's theta (a
        vehicle checks its pose against the first node's). ``stations``: the
        station types of the pickup and the dropoff (None: the vehicle's
        default)."""
        order_id = f"{task}.{uuid.uuid4().hex[:8]}"
        self._pick, self._drop = f"{order_id}.pick", f"{order_id}.drop"
        self._remember(self._pick)
        self._remember(self._drop)
        names = names or [None] * len(points)
        nodes = []
        last = len(points) - 1
        for i, ((x, y), name) in enumerate(zip(points, names, strict=True)):
            acts: tuple[dict[str, Any], ...] = ()
            if i == pick:
                where = stations[0] or self.station_type
                acts = (load_action("pick", self._pick, task, where, self.load_type),)
            elif i == last:
                where = stations[1] or self.station_type
                acts = (load_action("drop", self._drop, task, where, self.load_type),)
            ident = node_id(x, y, name)
            theta = heading if i == 0 else None
            nodes.append(
                Node(ident, round(float(x), 3), round(float(y), 3), acts, theta)
            )
        self.plan = OrderPlan(
            order_id, nodes, self.map_id, self.dialect, self.deviation_m
        )
        self.task = task
        self.reached = -1
        self.picked = False
        self._failed = False
        return self.plan

    def order(self, base: int) -> Outgoing:
        """The planned order's first message, ``base`` nodes released."""
        assert self.plan is not None
        return self._out("order", self.plan.order(base))

    def release(self, base: int) -> Outgoing | None:
        """An order update releasing nodes up to ``base`` (None: nothing new)."""
        if self.plan is None:
            return None
        body = self.plan.update(base)
        return None if body is None else self._out("order", body)

    def instant(
        self, action_type: str, params: dict[str, Any] | None = None
    ) -> Outgoing:
        """An instant action (``cancelOrder``, ``startPause``, ``stopPause``, ...)."""
        action_id = f"{action_type}.{uuid.uuid4().hex[:8]}"
        self._remember(action_id)
        action: dict[str, Any] = {
            "actionType": action_type,
            "actionId": action_id,
            "blockingType": "HARD",
        }
        if params:
            action["actionParameters"] = [
                {"key": k, "value": v} for k, v in params.items()
            ]
        if action_type == "cancelOrder":
            self._cancel_id = action_id
            self.canceling = self.task
        return self._out("instantActions", {self.dialect.instant_key: [action]})

    def drop_order(self) -> None:
        """Forget the order (its task ended here, or went elsewhere)."""
        self.plan = None
        self.task = None
        self.reached = -1

    # -- in ----------------------------------------------------------------------

    def _check_header(self, msg: dict[str, Any], kind: str) -> None:
        if msg.get("serialNumber") != self.serial or (
            msg.get("manufacturer") != self.manufacturer
        ):
            raise Rejected(
                "mismatch",
                f"{kind}: serialNumber/manufacturer {msg.get('serialNumber')!r}/"
                f"{msg.get('manufacturer')!r} are not the topic's",
            )
        validate(msg, self.dialect.version, kind)

    def on_connection(self, msg: dict[str, Any]) -> bool:
        """Take a ``connection`` message; whether the connection state changed."""
        self._check_header(msg, "connection")
        state = str(msg["connectionState"])
        changed = state != self.connection
        self.connection = state
        return changed

    def on_state(self, msg: dict[str, Any]) -> list[Report]:
        """Take a ``state`` message (checked whole before anything changes)."""
        self._check_header(msg, "state")
        actions = msg["actionStates"]
        for a in actions:
            if a["actionId"] not in self._known:
                raise Rejected(
                    "unknown_action", f"state: action {a['actionId']!r} was never sent"
                )
        pos = msg.get("agvPosition")
        if pos and pos.get("positionInitialized") and pos.get("mapId") == self.map_id:
            self.pose = (float(pos["x"]), float(pos["y"]), float(pos["theta"]))
        battery = msg["batteryState"]
        self.charge = min(max(float(battery["batteryCharge"]) / 100.0, 0.0), 1.0)
        self.paused = bool(msg.get("paused", False))
        status = {a["actionId"]: a for a in actions}
        out: list[Report] = []
        errors = msg["errors"]
        new_errors = []
        seen = set()
        for e in errors:
            key = json.dumps(e, sort_keys=True)
            seen.add(key)
            if key not in self._errors:
                new_errors.append(e)
        self._errors = seen
        fatal = any(e["errorLevel"] == "FATAL" for e in errors)
        if fatal != self.fatal:
            self.fatal = fatal
            words = "; ".join(_words(e) for e in errors if e["errorLevel"] == "FATAL")
            out.append(Report("fault" if fatal else "recovered", self.task, words))
        if self._cancel_id is not None:
            c = status.get(self._cancel_id)
            if c is not None and c["actionStatus"] in _ENDED:
                out.append(Report("canceled", self.canceling, _result(c)))
                self._cancel_id = None
                self.canceling = None
        order_id = str(msg["orderId"])
        plan = self.plan
        if plan is None or order_id != plan.order_id:
            # a vehicle that came back still running an order nobody gave it now
            running = bool(msg["nodeStates"]) or any(
                a["actionStatus"] not in _ENDED for a in actions
            )
            if order_id and running and self._stale_sent != order_id:
                self._stale_sent = order_id
                out.append(Report("stale", None, f"order {order_id} still running"))
        if plan is not None and self.task is not None and not self._failed:
            rejected = [
                e
                for e in new_errors
                if e["errorType"] in REJECTIONS
                and _order_of(e) in (None, plan.order_id)
            ]
            if rejected:
                self._failed = True
                out.append(Report("failed", self.task, _words(rejected[0])))
                return out
            if order_id == plan.order_id:
                self.reached = int(msg["lastNodeSequenceId"]) // 2
            for aid, kind in ((self._pick, "picked"), (self._drop, "dropped")):
                a = status.get(aid or "")
                if a is None or order_id != plan.order_id:
                    continue
                if a["actionStatus"] == "FAILED":
                    self._failed = True
                    out.append(Report("failed", self.task, _result(a, kind[:-2])))
                    return out
                if a["actionStatus"] == "FINISHED":
                    if kind == "picked" and not self.picked:
                        self.picked = True
                        out.append(Report("picked", self.task))
                    elif kind == "dropped":
                        out.append(Report("dropped", self.task))
                        self.drop_order()
                        break
            if fatal and self.task is not None:
                self._failed = True
        return out


def _order_of(e: dict[str, Any]) -> str | None:
    """The order an error names in its references, if it names one."""
    for ref in e.get("errorReferences") or []:
        if ref.get("referenceKey") == "orderId":
            return str(ref.get("referenceValue"))
    return None


def _words(e: dict[str, Any]) -> str:
    """An error as the vehicle put it."""
    text = f"{e['errorType']} ({e['errorLevel']})"
    if e.get("errorDescription"):
        text += f": {e['errorDescription']}"
    return text


def _result(a: dict[str, Any], what: str = "") -> str:
    """An action state's own words."""
    words = a.get("resultDescription") or ""
    head = f"{what} {a['actionStatus'].lower()}".strip()
    return f"{head}: {words}" if words else head

"""Real robots: the VDA 5050 driver between the runtime and vehicles on an MQTT broker.

A scenario robot with ``"driver": {"kind": "vda5050", ...}`` is driven from
outside: the executor gives it no commands. When the dispatcher starts a task on
it, this driver sends the vehicle an order along the planned path (pick at the
pickup, drop at the dropoff), releasing the base a few nodes ahead of the vehicle
as the floor ahead is clear of other robots and keeping the rest as horizon. The
vehicle's ``state`` moves the robot (pose, charge) and its task (``pick``
finished: carrying; ``drop`` finished: done; a rejection or a failed action:
retried elsewhere with the vehicle's words). ``connection`` OFFLINE or
CONNECTIONBROKEN takes the robot offline through the usual fault path.

Messages arrive on paho's thread and are posted to the runtime's: every change of
the simulation happens there, between ticks.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.metrics import ServiceMetrics
from app.runtime import Runtime
from app.runtime.snapshot import SnapshotBuilder
from app.settings import Settings
from app.simulation import FINAL, Simulation
from app.vda5050 import (
    Link,
    Outgoing,
    Rejected,
    Report,
    Vehicle,
    dialect,
    parse,
    topic,
)
from sim import Scenario
from sim.executor import Executor

__all__ = ["CANCEL_WAIT_S", "Vda5050Drivers", "order_points"]

log = logging.getLogger("dispatcher.vda5050")
CANCEL_WAIT_S = 10.0
"""How long a cancel waits for the vehicle to confirm ``cancelOrder`` (sim s)."""
RECHECK_S = 0.5
"""How often a vehicle held short of taken floor is looked at again (sim s)."""
NODE_SPACING_M = 2.0
NODE_MIN_M = 0.3


def order_points(path: np.ndarray) -> list[tuple[float, float]]:
    """A path's nodes: its corners, with nodes put in so no edge is longer than
    ``NODE_SPACING_M``, and none closer than ``NODE_MIN_M`` to the one before
    (but the last)."""
    pts = [(float(path[0, 0]), float(path[0, 1]))]
    for q in path[1:]:
        x0, y0 = pts[-1]
        x1, y1 = float(q[0]), float(q[1])
        d = math.hypot(x1 - x0, y1 - y0)
        k = max(1, math.ceil(d / NODE_SPACING_M))
        for i in range(1, k + 1):
            pts.append((x0 + (x1 - x0) * i / k, y0 + (y1 - y0) * i / k))
    out = [pts[0]]
    for p in pts[1:-1]:
        if math.hypot(p[0] - out[-1][0], p[1] - out[-1][1]) >= NODE_MIN_M:
            out.append(p)
    last = pts[-1]
    if len(pts) > 1:
        if len(out) > 1 and math.hypot(last[0] - out[-1][0], last[1] - out[-1][1]) < (
            NODE_MIN_M
        ):
            out[-1] = last
        else:
            out.append(last)
    return out


@dataclass
class _Link:
    """A driven robot: its vehicle, and the cancel it waits to confirm."""

    robot: str
    vehicle: Vehicle
    cancel_reason: str | None = None
    cancel_at: float = 0.0
    reached_seen: int = -2  # the node reached when the base was last looked at
    checked_at: float = -math.inf


class Vda5050Drivers:
    """Every VDA 5050 robot of the scenario, on one MQTT connection."""

    def __init__(
        self,
        runtime: Runtime,
        scenario: Scenario,
        settings: Settings,
        metrics: ServiceMetrics | None = None,
    ) -> None:
        self.runtime = runtime
        self.metrics = metrics
        self.dialect = dialect(settings.vda5050_version)
        self.interface = settings.vda5050_interface
        self.base_nodes = settings.vda5050_base_nodes
        map_id = settings.vda5050_map_id or scenario.name
        self.links: dict[str, _Link] = {}
        self._lock = threading.Lock()  # vehicles, while a standby follows them
        self.by_vehicle: dict[tuple[str, str], _Link] = {}
        self.clearance_m = 2.0 * scenario.robot_model.radius + 0.2
        self._places = [
            (loc.name, loc.x, loc.y, loc.station_type) for loc in scenario.locations
        ]
        self._legs: dict[tuple[float, ...], list[tuple[float, float]]] = {}
        for r in scenario.robots:
            if r.driver is None:
                continue
            v = Vehicle(
                r.id,
                r.driver.manufacturer,
                r.driver.serial_number,
                self.dialect,
                map_id,
                settings.vda5050_station_type,
                settings.vda5050_load_type,
            )
            link = _Link(r.id, v)
            self.links[r.id] = link
            self.by_vehicle[(v.manufacturer, v.serial)] = link
        self.link: Link | None = None
        ep = settings.mqtt()
        if ep is not None and self.links:
            base = f"{self.interface}/{self.dialect.major}/+/+"
            self.link = Link(
                ep.host,
                ep.port,
                [(f"{base}/state", 0), (f"{base}/connection", 1)],
                self._received,
                self._broker,
                ep.tls,
                ep.username,
                ep.password,
            )

    # -- lifecycle ---------------------------------------------------------------

    def start(self) -> None:
        """Connect to the broker (in the background, retrying while it is down)."""
        if self.link is not None:
            self.link.start()

    def stop(self) -> None:
        """Disconnect."""
        if self.link is not None:
            self.link.stop()

    def connection(self, robot_id: str) -> str | None:
        """A driven robot's connection state as its vehicle last said."""
        link = self.links.get(robot_id)
        return None if link is None else link.vehicle.connection

    def prepare(self, sim: Simulation, snapshots: SnapshotBuilder) -> None:
        """Mark the driven robots; each is offline until its vehicle says ONLINE."""
        snapshots.connection = self.connection
        sim.on_cancel = self._cancel_requested
        with self._lock:
            self._prepare(sim)

    def _prepare(self, sim: Simulation) -> None:
        # the first orders should not wait for the planner's graph and searches
        sim.executor.warm_paths([loc.point for loc in sim.scenario.locations])
        for rid, link in self.links.items():
            sim.executor.set_external(rid)
            v = link.vehicle
            if v.pose is not None:
                sim.executor.drive_external(rid, v.pose, v.charge)
            if not self._usable(v):
                sim.set_online(rid, False, self._why_offline(v))
            elif sim.executor.robot_state(rid).value == "offline":
                sim.set_online(rid, True)  # stored offline, connected now
            v.drop_order()  # a rebuilt floor requeued every task

    @staticmethod
    def _usable(v: Vehicle) -> bool:
        return v.connection == "ONLINE" and not v.fatal

    @staticmethod
    def _why_offline(v: Vehicle) -> str:
        if v.fatal:
            return f"VDA 5050 vehicle {v.serial} reports a FATAL error"
        return f"VDA 5050 vehicle {v.serial} is {v.connection}"

    # -- in: paho's thread ------------------------------------------------------

    def _broker(self, up: bool) -> None:
        """The broker came or went. Lost, no vehicle can be told anything: each
        goes offline until its retained connection message comes again."""
        if self.metrics is not None:
            self.metrics.vda5050_broker.set(1 if up else 0)
        if not up:
            self.runtime.post(self._broker_lost)

    def _broker_lost(self, sim: Simulation) -> None:
        for link in self.links.values():
            v = link.vehicle
            was = self._usable(v)
            v.connection = "OFFLINE"
            if was:
                v.drop_order()
                sim.set_online(link.robot, False, "the MQTT broker is unreachable")

    def _reject(self, reason: str, detail: str) -> None:
        log.warning("VDA 5050 message rejected (%s): %s", reason, detail)
        if self.metrics is not None:
            self.metrics.vda5050_rejected.labels(reason=reason).inc()

    def _received(self, topic_name: str, payload: bytes) -> None:
        parts = topic_name.split("/")
        if len(parts) != 5:
            self._reject("topic", f"unexpected topic {topic_name!r}")
            return
        _, _, manufacturer, serial, sub = parts
        link = self.by_vehicle.get((manufacturer, serial))
        if link is None:
            self._reject("unknown_serial", f"no robot is {manufacturer}/{serial}")
            return
        try:
            msg = parse(payload)
        except Rejected as exc:
            self._reject(exc.reason, f"{serial} {sub}: {exc}")
            return
        if self.metrics is not None:
            self.metrics.vda5050_messages.labels(subtopic=sub).inc()
        if not self.runtime.active:
            self._follow(link, sub, msg)
            return
        self.runtime.post(lambda sim: self._apply(sim, link, sub, msg))

    def _follow(self, link: _Link, sub: str, msg: dict[str, Any]) -> None:
        """A standby keeps each vehicle's connection, pose and charge as it says
        (on paho's thread: nothing else touches them here), so that on a takeover
        it knows which vehicles are there; it sends nothing."""
        with self._lock:
            self._take(link.vehicle, sub, msg)

    def _take(self, v: Vehicle, sub: str, msg: dict[str, Any]) -> list[Report] | None:
        """The vehicle takes ``msg``: what it reported, None if it was rejected
        (logged and counted) or is not a subtopic we read."""
        try:
            if sub == "connection":
                v.on_connection(msg)
                return []
            if sub == "state":
                return v.on_state(msg)
        except Rejected as exc:
            self._reject(exc.reason, f"{v.serial} {sub}: {exc}")
        except (KeyError, TypeError, ValueError) as exc:  # past the schema: odd types
            self._reject("malformed", f"{v.serial} {sub}: {exc!r}")
        return None

    # -- in: the runtime's thread ------------------------------------------------

    def _apply(
        self, sim: Simulation, link: _Link, sub: str, msg: dict[str, Any]
    ) -> None:
        v = link.vehicle
        was = self._usable(v)
        reports = self._take(v, sub, msg)
        if reports is None:
            return
        rid = link.robot
        ex = sim.executor
        if sub == "state":
            ex.drive_external(rid, v.pose, v.charge)
        for rep in reports:
            self._report(sim, link, rep)
        now = self._usable(v)
        if was and not now:
            v.drop_order()
            sim.set_online(rid, False, self._why_offline(v))
        elif now and not was:
            sim.set_online(rid, True)

    def _report(self, sim: Simulation, link: _Link, rep: Report) -> None:
        v, rid = link.vehicle, link.robot
        ex = sim.executor
        if rep.kind in ("picked", "dropped", "failed"):
            if rep.task is not None and ex.task_of(rid) == rep.task:
                detail = f"VDA 5050 vehicle {v.serial}: {rep.detail}"
                ex.drive_external(rid, reports=[(rep.kind, detail)])
            if rep.kind == "failed":
                v.drop_order()
        elif rep.kind == "canceled":
            reason, link.cancel_reason = link.cancel_reason, None
            if reason is not None and rep.task is not None:
                self._cancel_now(sim, rep.task, reason)
        elif rep.kind == "stale":
            log.info("%s: %s; canceling it", v.serial, rep.detail)
            self._send(v, v.instant("cancelOrder"))

    def _cancel_now(self, sim: Simulation, task_id: str, reason: str) -> None:
        """Cancel a task the vehicle stopped (or would not confirm), past the
        hold :meth:`_cancel_requested` puts on it; one that ended meanwhile
        stays as it ended."""
        rec = sim.records.get(task_id)
        if rec is None or rec.status in FINAL:
            return
        sim.cancel(task_id, reason, confirmed=True)

    def _cancel_requested(self, task_id: str, reason: str) -> bool:
        """A cancel of a task on a vehicle waits for it to confirm ``cancelOrder``."""
        for link in self.links.values():
            v = link.vehicle
            if v.task == task_id and self._usable(v):
                if link.cancel_reason is None:
                    link.cancel_reason = reason
                    link.cancel_at = self.runtime.sim.time
                    self._send(v, v.instant("cancelOrder"))
                return True
        return False

    # -- out ---------------------------------------------------------------------

    def _send(self, v: Vehicle, out: Outgoing) -> bool:
        if self.link is None:
            return False
        name = topic(
            self.interface, self.dialect, v.manufacturer, v.serial, out.subtopic
        )
        qos = self.dialect.qos.get(out.subtopic, 0)
        return self.link.publish(name, out.message, qos)

    def pause(self, robot_id: str, on: bool) -> None:
        """``startPause`` / ``stopPause`` to a driven robot (KeyError: not driven;
        RuntimeError: its vehicle is not connected)."""
        link = self.links[robot_id]
        v = link.vehicle
        if v.connection != "ONLINE" or not self._send(
            v, v.instant("startPause" if on else "stopPause")
        ):
            raise RuntimeError(f"robot {robot_id!r}: its vehicle is {v.connection}")

    def tick(self, sim: Simulation, started: float) -> None:
        """Orders for tasks just started (in the tick that began at ``started``,
        ``time.perf_counter``), updates as the floor ahead clears, cancels for
        tasks that ended here without the vehicle."""
        ex = sim.executor
        for rid, link in self.links.items():
            v = link.vehicle
            task = ex.task_of(rid)
            if v.task is not None and v.task != task:
                # ended or taken away (timeout, a cancel that gave up, offline)
                if self._usable(v):
                    self._send(v, v.instant("cancelOrder"))
                v.drop_order()
                link.cancel_reason = None
            if not self._usable(v):
                continue
            if task is not None and v.task is None:
                self._start(sim, link, task, started)
            elif (
                v.plan is not None
                and not v.plan.complete
                and (
                    v.reached != link.reached_seen
                    or sim.time - link.checked_at >= RECHECK_S
                )
            ):
                # more base when the vehicle moved on, or now and then while the
                # floor ahead was taken
                link.reached_seen, link.checked_at = v.reached, sim.time
                out = v.release(self._base(sim, link))
                if out is not None:
                    self._send(v, out)
            if (
                link.cancel_reason is not None
                and sim.time - link.cancel_at > CANCEL_WAIT_S
            ):
                reason, link.cancel_reason = link.cancel_reason, None
                if task is not None:
                    self._cancel_now(
                        sim,
                        task,
                        f"{reason} (vehicle {v.serial} did not confirm "
                        f"cancelOrder in {CANCEL_WAIT_S:g} s)",
                    )

    def _place(self, p: tuple[float, float]) -> tuple[str | None, str | None]:
        """The name and station type of the named place at ``p``, if any."""
        for name, x, y, station in self._places:
            if abs(x - p[0]) < 0.01 and abs(y - p[1]) < 0.01:
                return name, station
        return None, None

    def _start(self, sim: Simulation, link: _Link, task: str, started: float) -> None:
        ex = sim.executor
        job = ex.job(task)
        if job is None:
            return
        here = ex.position(link.robot)
        if math.dist(here, job.pickup) < NODE_MIN_M:
            first = [job.pickup]  # it stands there: the order starts at the pick
        else:
            first = self._leg(ex, here, job.pickup)
        second = self._leg(ex, job.pickup, job.dropoff)
        points = list(first) + list(second[1:])
        pick = len(first) - 1
        names: list[str | None] = [None] * len(points)
        names[pick], at_pick = self._place(job.pickup)
        names[-1], at_drop = self._place(job.dropoff)
        v = link.vehicle
        heading = float(sim.world.poses[sim.world.ids.index(link.robot), 2])
        v.start(task, points, pick, names, heading, (at_pick, at_drop))
        if self._send(v, v.order(self._base(sim, link))) and self.metrics is not None:
            self.metrics.vda5050_order_latency.observe(time.perf_counter() - started)

    def _leg(
        self, ex: Executor, a: tuple[float, float], b: tuple[float, float]
    ) -> list[tuple[float, float]]:
        """Nodes from ``a`` to ``b`` round the racks. Legs are kept by start cell
        (a quarter metre) and goal while the map is unchanged: vehicles start
        where the last task left them, at named places, so most legs recur."""
        key = (round(a[0] * 4), round(a[1] * 4), b[0], b[1], ex.maps.planner.version)
        pts = self._legs.get(key)
        if pts is None:
            path = ex.plan_path(a, b)
            if path is None:
                path = np.array([a, b], dtype=float)
            pts = order_points(path)
            if len(self._legs) >= 4096:
                self._legs.clear()
            self._legs[key] = pts
        return [a, *pts[1:]] if len(pts) > 1 else [a, b]

    def _base(self, sim: Simulation, link: _Link) -> int:
        """How many of the order's nodes may be released: up to ``base_nodes``
        past the last node reached, stopping short of a node another robot stands
        on. The base never ends on a node with actions but the last one: the
        stitching node is sent again in the next update, and vda-5050-lib (1.4)
        runs its actions twice, where VDA 5050 §6.6.2 says to keep the first's."""
        v = link.vehicle
        plan = v.plan
        assert plan is not None
        n = len(plan.nodes)
        want = min(n, max(v.reached, 0) + 1 + self.base_nodes)
        held = max(plan.base, 1)
        me = sim.world.ids.index(link.robot)
        pts = sim.executor.estimate[:, :2]

        def clear(i: int) -> bool:
            node = plan.nodes[i]
            gap = np.hypot(pts[:, 0] - node.x, pts[:, 1] - node.y)
            gap[me] = np.inf
            return bool(gap.min() >= self.clearance_m)

        base = held
        while base < want and clear(base):
            base += 1
        if base < n and plan.nodes[base - 1].actions:
            if base - 1 >= held and not clear(base):
                base -= 1  # hold the action node back with the one after it
            else:
                base += 1  # release the node after it too
        return base

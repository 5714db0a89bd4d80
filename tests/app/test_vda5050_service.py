"""The service driving VDA 5050 vehicles, without a broker: the driver's link is a
recorder, the vehicles' messages are handed to it as paho would."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.drivers import Vda5050Drivers
from app.vda5050 import Headers, schema_errors
from sim import Scenario
from tests.app.conftest import AUTH, advance, make_settings


class Recorder:
    """What the driver published, by vehicle and subtopic."""

    connected = True

    def __init__(self, version: str) -> None:
        self.version = version
        self.sent: list[tuple[str, dict[str, Any], int]] = []

    def publish(
        self, topic: str, message: dict[str, Any], qos: int = 0, retain: bool = False
    ) -> bool:
        kind = topic.rsplit("/", 1)[1]
        assert schema_errors(message, self.version, kind) == []
        assert message["version"] == self.version
        self.sent.append((topic, message, qos))
        return True

    def of(self, serial: str, sub: str) -> list[dict[str, Any]]:
        return [m for t, m, _ in self.sent if t == f"uagv/v2/acme/{serial}/{sub}"]

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


def _scenario() -> Scenario:
    def vda(rid: str, x: float, y: float) -> dict[str, Any]:
        return {
            "id": rid,
            "pose": [x, y, 0.0],
            "driver": {"kind": "vda5050", "manufacturer": "acme", "serial_number": rid},
        }

    return Scenario.model_validate(
        {
            "name": "site",
            "map": {"width": 24, "height": 14, "resolution": 0.25},
            "robots": [
                vda("a1", 2, 2),
                vda("a2", 2, 6),
                {"id": "s1", "pose": [22, 12, 0]},
            ],
            "locations": [
                {
                    "name": "dock-1",
                    "kind": "dock",
                    "x": 8.0,
                    "y": 2.0,
                    "station_type": "floor-dock",
                },
                {"name": "station-1", "kind": "station", "x": 8.0, "y": 10.0},
            ],
        }
    )


def _instant(msg: dict[str, Any]) -> dict[str, Any]:
    """The one action of an instant actions message, in either dialect."""
    key = "instantActions" if msg["version"] == "2.0.0" else "actions"
    return dict(msg[key][0])


@pytest.fixture(params=["2.0.0", "2.1.0"])
def svc(
    request: pytest.FixtureRequest, tmp_path: Any
) -> Iterator[tuple[TestClient, Vda5050Drivers, Recorder]]:
    settings = make_settings(
        f"sqlite:///{tmp_path / 'v.db'}",
        mqtt_url="mqtt://127.0.0.1:1",
        vda5050_version=request.param,
    )
    app = create_app(settings, threaded=False, scenario=_scenario())
    drivers = app.state.drivers
    rec = Recorder(request.param)
    drivers.link = rec  # type: ignore[assignment]
    with TestClient(app) as c:
        yield c, drivers, rec


class Agv:
    """A vehicle's messages as it would send them."""

    def __init__(self, drivers: Vda5050Drivers, serial: str) -> None:
        self.drivers = drivers
        self.serial = serial
        self.headers = Headers(drivers.dialect, "acme", serial)
        self.x, self.y = 2.0, 2.0

    def say(self, sub: str, body: dict[str, Any] | bytes) -> None:
        raw = (
            body
            if isinstance(body, bytes)
            else json.dumps(self.headers.header(sub) | body).encode()
        )
        self.drivers._received(f"uagv/v2/acme/{self.serial}/{sub}", raw)

    def online(self, state: str = "ONLINE") -> None:
        self.say("connection", {"connectionState": state})

    def state(self, order: dict[str, Any] | None = None, **kw: Any) -> None:
        body: dict[str, Any] = {
            "orderId": order["orderId"] if order else "",
            "orderUpdateId": order["orderUpdateId"] if order else 0,
            "lastNodeId": "",
            "lastNodeSequenceId": 0,
            "nodeStates": [],
            "edgeStates": [],
            "driving": False,
            "operatingMode": "AUTOMATIC",
            "actionStates": [],
            "batteryState": {"batteryCharge": 90.0, "charging": False},
            "errors": [],
            "safetyState": {"eStop": "NONE", "fieldViolation": False},
            "agvPosition": {
                "x": self.x,
                "y": self.y,
                "theta": 0.0,
                "mapId": "site",
                "positionInitialized": True,
            },
        }
        body.update(kw)
        self.say("state", body)


def _robot(c: TestClient, rid: str) -> dict[str, Any]:
    return c.get(f"/v1/robots/{rid}", headers=AUTH).json()


def _post(c: TestClient, priority: int = 90) -> str:
    r = c.post(
        "/v1/tasks",
        json={
            "pickup": {"location": "dock-1"},
            "dropoff": {"location": "station-1"},
            "priority": priority,
        },
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def _task(c: TestClient, tid: str) -> dict[str, Any]:
    return c.get(f"/v1/tasks/{tid}", headers=AUTH).json()


def _up(c: TestClient, drivers: Vda5050Drivers) -> tuple[Agv, Agv]:
    a1, a2 = Agv(drivers, "a1"), Agv(drivers, "a2")
    a2.x, a2.y = 2.0, 6.0
    for agv in (a1, a2):
        agv.online()
        agv.state()
    c.post("/v1/robots/s1/offline", headers=AUTH)  # the vehicles take the work
    advance(c, 0.1)
    return a1, a2


def _pick_id(order: dict[str, Any]) -> str:
    for n in order["nodes"]:
        for a in n["actions"]:
            if a["actionType"] == "pick":
                return str(a["actionId"])
    raise AssertionError("no pick")


def test_vehicles_show_offline_until_they_say_online(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """/v1/robots names the driver and the connection; a vehicle is offline until
    its connection message says ONLINE; a simulated robot has neither."""
    c, drivers, _ = svc
    a1 = _robot(c, "a1")
    assert a1["driver"] == {
        "kind": "vda5050",
        "manufacturer": "acme",
        "serial_number": "a1",
    }
    assert (a1["connection"], a1["online"]) == ("OFFLINE", False)
    s1 = _robot(c, "s1")
    assert s1["driver"] is None and s1["connection"] is None and s1["online"]
    Agv(drivers, "a1").online()
    advance(c, 0.1)
    a1 = _robot(c, "a1")
    assert (a1["connection"], a1["state"]) == ("ONLINE", "idle")


def test_a_task_on_a_vehicle_runs_by_its_state_to_completed(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """Assigned: an order from where it stands, pick at the pickup and drop at the
    dropoff, part of it released; progress releases more in a stitched update;
    the pose follows the state; pick FINISHED makes it carrying, drop FINISHED
    completes it."""
    c, drivers, rec = svc
    a1, _ = _up(c, drivers)
    tid = _post(c)
    advance(c, 0.2)
    orders = rec.of("a1", "order")
    assert len(orders) == 1, rec.sent
    order = orders[0]
    nodes = order["nodes"]
    first = nodes[0]["nodePosition"]
    assert abs(first["x"] - 2.0) < 0.3 and abs(first["y"] - 2.0) < 0.3
    assert any(n["nodeId"] == "dock-1" and n["actions"] for n in nodes)
    assert nodes[-1]["nodeId"] == "station-1"
    assert nodes[-1]["actions"][0]["actionType"] == "drop"

    def station(action: dict[str, Any]) -> str:
        params = {p["key"]: p["value"] for p in action["actionParameters"]}
        assert params["loadId"] == tid and params["loadType"] == "EPAL"
        return str(params["stationType"])

    pick_node = next(n for n in nodes if n["nodeId"] == "dock-1")
    assert station(pick_node["actions"][0]) == "floor-dock"  # the place's own
    assert station(nodes[-1]["actions"][0]) == "floor"  # the setting
    released = [n["released"] for n in nodes]
    assert released[0] and not released[-1]
    assert _task(c, tid)["status"] == "in_progress"
    base_end = max(i for i, r in enumerate(released) if r)
    a1.x, a1.y = (
        nodes[base_end]["nodePosition"]["x"],
        nodes[base_end]["nodePosition"]["y"],
    )
    a1.state(
        order,
        lastNodeId=nodes[base_end]["nodeId"],
        lastNodeSequenceId=nodes[base_end]["sequenceId"],
    )
    advance(c, 0.2)
    updates = rec.of("a1", "order")[1:]
    assert updates and updates[0]["orderUpdateId"] == 1
    assert updates[0]["nodes"][0]["nodeId"] == nodes[base_end]["nodeId"]
    assert updates[0]["nodes"][0]["sequenceId"] == nodes[base_end]["sequenceId"]
    robot = _robot(c, "a1")
    assert (round(robot["x"], 2), round(robot["y"], 2)) == (
        round(a1.x, 2),
        round(a1.y, 2),
    )
    pick = _pick_id(order)
    a1.state(order, actionStates=[{"actionId": pick, "actionStatus": "FINISHED"}])
    advance(c, 0.2)
    assert _task(c, tid)["phase"] == "carrying"
    drop = nodes[-1]["actions"][0]["actionId"]
    a1.state(
        order,
        actionStates=[
            {"actionId": pick, "actionStatus": "FINISHED"},
            {"actionId": drop, "actionStatus": "FINISHED"},
        ],
    )
    advance(c, 0.2)
    body = _task(c, tid)
    assert (body["status"], body["robots"]) == ("completed", ["a1"])


def test_connection_lost_hands_the_task_over_and_a_stale_order_is_canceled(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """CONNECTIONBROKEN (the last will) takes the robot offline through the fault
    path: its task goes to the other vehicle. Back ONLINE still running the old
    order, it gets cancelOrder first."""
    c, drivers, rec = svc
    a1, a2 = _up(c, drivers)
    tid = _post(c)
    advance(c, 0.2)
    holder = _task(c, tid)["robots"][0]
    lost, other = (a1, a2) if holder == "a1" else (a2, a1)
    old = rec.of(lost.serial, "order")[0]
    lost.online("CONNECTIONBROKEN")
    advance(c, 0.5)
    assert _robot(c, lost.serial)["state"] == "offline"
    body = _task(c, tid)
    assert body["robots"] == [other.serial], body
    assert rec.of(other.serial, "order"), "the other vehicle got an order"
    lost.online()
    lost.state(
        old,
        nodeStates=[
            {"nodeId": old["nodes"][1]["nodeId"], "sequenceId": 2, "released": True}
        ],
    )
    advance(c, 0.2)
    cancels = rec.of(lost.serial, "instantActions")
    assert cancels and _instant(cancels[-1])["actionType"] == "cancelOrder"
    assert _robot(c, lost.serial)["state"] == "idle"


def test_a_cancel_waits_for_the_vehicle_to_finish_cancel_order(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """Canceling through the API sends cancelOrder; the task ends canceled only
    when the vehicle reports that action FINISHED."""
    c, drivers, rec = svc
    a1, a2 = _up(c, drivers)
    tid = _post(c)
    advance(c, 0.2)
    holder = a1 if _task(c, tid)["robots"] == ["a1"] else a2
    order = rec.of(holder.serial, "order")[0]
    r = c.post(f"/v1/tasks/{tid}/cancel", headers=AUTH)
    assert r.status_code == 200, r.text
    advance(c, 0.2)
    cancel = _instant(rec.of(holder.serial, "instantActions")[-1])
    assert cancel["actionType"] == "cancelOrder"
    assert _task(c, tid)["status"] == "in_progress"
    holder.state(
        order,
        actionStates=[{"actionId": cancel["actionId"], "actionStatus": "FINISHED"}],
    )
    advance(c, 0.2)
    body = _task(c, tid)
    assert body["status"] == "canceled", body


def test_a_rejected_order_is_retried_with_the_vehicles_words(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    c, drivers, rec = svc
    a1, a2 = _up(c, drivers)
    tid = _post(c)
    advance(c, 0.2)
    holder = a1 if _task(c, tid)["robots"] == ["a1"] else a2
    order = rec.of(holder.serial, "order")[0]
    err = {
        "errorType": "validationError",
        "errorLevel": "WARNING",
        "errorDescription": "stationType dock is not supported",
        "errorReferences": [
            {"referenceKey": "orderId", "referenceValue": order["orderId"]}
        ],
    }
    holder.state(None, errors=[err])
    advance(c, 0.2)
    text = c.get("/v1/events?follow=false", headers=AUTH).text
    body = _task(c, tid)
    assert "stationType dock is not supported" in body["reason"], body
    assert "stationType dock is not supported" in text
    assert body["attempts"] >= 1


def test_bad_messages_from_vehicles_are_counted_and_change_nothing(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """Malformed JSON, an unknown serial, a state that fails the schema, an action
    id never sent: counted by reason, the robot where it was, the service up."""
    c, drivers, _ = svc
    a1, _ = _up(c, drivers)
    before = _robot(c, "a1")
    a1.say("state", b"{oops")
    Agv(drivers, "nobody").state()
    a1.x = 9.0
    a1.state(batteryState={"batteryCharge": "full", "charging": False})
    a1.state(actionStates=[{"actionId": "made-up", "actionStatus": "FINISHED"}])
    advance(c, 0.2)
    after = _robot(c, "a1")
    assert (after["x"], after["y"]) == (before["x"], before["y"])
    metrics = c.get("/metrics").text
    for reason in ("malformed", "unknown_serial", "schema", "unknown_action"):
        line = f'dispatcher_vda5050_messages_rejected_total{{reason="{reason}"}} 1.0'
        assert line in metrics, reason
    assert c.get("/healthz").status_code == 200


def test_pause_and_resume_send_instant_actions_and_refuse_a_simulated_robot(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    c, drivers, rec = svc
    _up(c, drivers)
    assert c.post("/v1/robots/a1/pause", headers=AUTH).status_code == 200
    assert c.post("/v1/robots/a1/resume", headers=AUTH).status_code == 200
    kinds = [_instant(m)["actionType"] for m in rec.of("a1", "instantActions")]
    assert kinds == ["startPause", "stopPause"]
    r = c.post("/v1/robots/s1/pause", headers=AUTH)
    assert r.status_code == 409 and "simulated" in r.json()["detail"]
    Agv(drivers, "a2").online("OFFLINE")
    advance(c, 0.1)
    r = c.post("/v1/robots/a2/pause", headers=AUTH)
    assert r.status_code == 409 and "OFFLINE" in r.json()["detail"]


def test_a_team_task_never_goes_to_vehicles(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """Two vehicles and one simulated robot: a two-robot task is refused, saying
    vehicles work alone."""
    c, drivers, _ = svc
    _up(c, drivers)
    r = c.post(
        "/v1/tasks",
        json={
            "pickup": {"location": "dock-1"},
            "dropoff": {"location": "station-1"},
            "robots_required": 2,
        },
        headers=AUTH,
    )
    assert r.status_code == 422, r.text
    assert "work alone" in r.text


def test_the_dashboard_marks_vehicles_and_their_connection(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """The fleet summary counts vehicles by connection and names those not
    connected."""
    from app.dashboard.tables import fleet_markdown

    c, drivers, _ = svc
    Agv(drivers, "a1").online()
    advance(c, 0.1)
    text = fleet_markdown(c.app.state.runtime.snapshot)  # type: ignore[attr-defined]
    assert "**VDA 5050 vehicles** (2): OFFLINE 1, ONLINE 1" in text
    assert "**not connected**: a2" in text


def test_a_standby_follows_the_vehicles_and_takes_over_with_them_online(
    svc: tuple[TestClient, Vda5050Drivers, Recorder],
) -> None:
    """While another instance leads, connection and state are still followed (and
    nothing sent); on a takeover the rebuilt floor has the vehicle online where
    it last stood, and the one never heard from offline."""
    c, drivers, rec = svc
    runtime = c.app.state.runtime  # type: ignore[attr-defined]
    runtime.deactivate()
    a1 = Agv(drivers, "a1")
    a1.online()
    a1.x, a1.y = 4.0, 3.0
    a1.state()
    assert drivers.links["a1"].vehicle.connection == "ONLINE"
    assert rec.sent == []
    runtime.activate()
    advance(c, 0.1)
    robot = _robot(c, "a1")
    assert robot["state"] == "idle" and (robot["x"], robot["y"]) == (4.0, 3.0)
    assert _robot(c, "a2")["state"] == "offline"

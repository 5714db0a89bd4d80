"""VDA 5050 without a broker: messages against the official schemas, orders and their
updates, a vehicle's state read into progress, bad input from vehicles, our own AGV."""

from __future__ import annotations

import json
from typing import Any

import pytest

from app.agv import AgvParams, SimulatedAgv
from app.settings import MqttEndpoint
from app.vda5050 import (
    Headers,
    OrderPlan,
    Rejected,
    Vehicle,
    check_level,
    dialect,
    node_id,
    parse,
    schema_errors,
    topic,
)
from app.vda5050.orders import Node
from sim import Scenario

VERSIONS = ["2.0.0", "2.1.0"]
POINTS = [(1.0, 1.0), (3.0, 1.0), (5.0, 1.0), (5.0, 3.0), (5.0, 5.0)]


def _vehicle(version: str = "2.1.0") -> Vehicle:
    return Vehicle("r1", "acme", "agv-1", dialect(version), "site")


def _state(v: Vehicle, **kw: Any) -> dict[str, Any]:
    """A state the vehicle ``v`` might send, valid in its version."""
    body: dict[str, Any] = {
        "orderId": v.plan.order_id if v.plan else "",
        "orderUpdateId": v.plan.update_id if v.plan else 0,
        "lastNodeId": "",
        "lastNodeSequenceId": 0,
        "nodeStates": [],
        "edgeStates": [],
        "driving": False,
        "paused": False,
        "operatingMode": "AUTOMATIC",
        "actionStates": [],
        "batteryState": {"batteryCharge": 80.0, "charging": False},
        "errors": [],
        "safetyState": {"eStop": "NONE", "fieldViolation": False},
        "agvPosition": {
            "x": 2.0,
            "y": 1.0,
            "theta": 0.5,
            "mapId": "site",
            "positionInitialized": True,
        },
    }
    body.update(kw)
    msg = Headers(v.dialect, v.manufacturer, v.serial).header("state") | body
    assert schema_errors(msg, v.dialect.version, "state") == []
    return msg


def _action_state(action_id: str, status: str, words: str = "") -> dict[str, Any]:
    out = {"actionId": action_id, "actionStatus": status}
    if words:
        out["resultDescription"] = words
    return out


# -- what we publish ------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
def test_every_message_published_validates_against_the_official_schema(
    version: str,
) -> None:
    """Orders, updates, instant actions and connection messages of both dialects
    hold against VDA's schemas of that version; each dialect names its own keys."""
    v = _vehicle(version)
    v.start("t1", POINTS, pick=2, names=[None, None, "dock-1", None, "station-1"])
    order = v.order(2).message
    assert schema_errors(order, version, "order") == []
    update = v.release(4)
    assert update is not None
    assert schema_errors(update.message, version, "order") == []
    for kind in ("cancelOrder", "startPause", "stopPause"):
        msg = v.instant(kind).message
        assert schema_errors(msg, version, "instantActions") == []
        key = "instantActions" if version == "2.0.0" else "actions"
        assert msg[key][0]["actionType"] == kind
    deviation = "allowedDeviationXy" if version == "2.0.0" else "allowedDeviationXY"
    assert deviation in order["nodes"][0]["nodePosition"]
    conn = Headers(v.dialect, "acme", "agv-1").header("connection") | {
        "connectionState": "ONLINE"
    }
    assert schema_errors(conn, version, "connection") == []
    assert order["version"] == version


def test_a_message_that_breaks_the_schema_is_found() -> None:
    """The schema check is real: a node without its sequence id fails it."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2)
    order = v.order(2).message
    del order["nodes"][1]["sequenceId"]
    errors = schema_errors(order, "2.1.0", "order")
    assert errors and "sequenceId" in errors[0]


def test_order_ids_sequence_and_the_base_released_as_asked() -> None:
    """Node i has sequence id 2i, the edge after it 2i + 1; the first ``base``
    nodes (and the edges between them) are released, the rest is horizon; pick at
    the pickup and drop at the dropoff are HARD and carry the task as load id."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2, names=[None, None, "dock-1", None, "station-1"])
    order = v.order(3).message
    nodes, edges = order["nodes"], order["edges"]
    assert [n["sequenceId"] for n in nodes] == [0, 2, 4, 6, 8]
    assert [e["sequenceId"] for e in edges] == [1, 3, 5, 7]
    assert [n["released"] for n in nodes] == [True, True, True, False, False]
    assert [e["released"] for e in edges] == [True, True, False, False]
    assert nodes[2]["nodeId"] == "dock-1" and nodes[1]["nodeId"] == node_id(3.0, 1.0)
    pick = nodes[2]["actions"][0]
    drop = nodes[4]["actions"][0]
    assert (pick["actionType"], pick["blockingType"]) == ("pick", "HARD")
    assert (drop["actionType"], drop["blockingType"]) == ("drop", "HARD")
    params = {p["key"]: p["value"] for p in pick["actionParameters"]}
    assert params == {"loadId": "t1", "stationType": "floor", "loadType": "EPAL"}
    assert order["orderUpdateId"] == 0


def test_an_update_stitches_at_the_last_base_node_and_resends_no_earlier_base() -> None:
    """Update k+1 starts at the last base node (same id and sequence id), never
    sends base nodes before it, and releasing nothing new sends nothing."""
    plan = OrderPlan(
        "o1", [Node(f"n{i}", float(i), 0.0) for i in range(6)], "site", dialect("2.1.0")
    )
    plan.order(2)
    assert plan.update(2) is None
    up = plan.update(4)
    assert up is not None and up["orderUpdateId"] == 1
    assert [n["nodeId"] for n in up["nodes"]] == ["n1", "n2", "n3", "n4", "n5"]
    assert up["nodes"][0]["sequenceId"] == 2 and up["nodes"][0]["released"]
    assert [n["released"] for n in up["nodes"]] == [True, True, True, False, False]
    up2 = plan.update(10)
    assert up2 is not None and up2["orderUpdateId"] == 2
    assert up2["nodes"][0]["nodeId"] == "n3"
    assert all(n["released"] for n in up2["nodes"]) and plan.complete


def test_topics_and_levels() -> None:
    """Topics are interface/v2/manufacturer/serial/subtopic; a level with / $ + #
    or a serial outside A-Z a-z 0-9 _ . : - is refused, the field named."""
    assert topic("uagv", dialect("2.0.0"), "acme", "a-1", "state") == (
        "uagv/v2/acme/a-1/state"
    )
    assert check_level("AGV_01.a:b-c", "serial", serial=True) == "AGV_01.a:b-c"
    for bad in ("a/b", "a$b", "a b", "a+b", ""):
        with pytest.raises(ValueError, match="serial"):
            check_level(bad, "serial", serial=True)
    with pytest.raises(ValueError, match=r"manufacturer.*/"):
        check_level("ac/me", "manufacturer")
    with pytest.raises(ValueError, match="version"):
        dialect("1.1.0")


def _scenario(robots: list[dict[str, Any]]) -> dict[str, Any]:
    return {"name": "s", "map": {"width": 10, "height": 10}, "robots": robots}


def test_a_scenario_robot_driver_is_validated_with_the_field_named() -> None:
    """A driver's serial with a slash, a manufacturer with $, an unknown kind, or
    one vehicle named for two robots: refused, saying which field."""
    ok = {"kind": "vda5050", "manufacturer": "acme", "serial_number": "a1"}
    s = Scenario.model_validate(
        _scenario([{"id": "r", "pose": [1, 1, 0], "driver": ok}])
    )
    assert s.robots[0].driver is not None
    cases = [
        ({**ok, "serial_number": "a/1"}, "serial_number"),
        ({**ok, "manufacturer": "ac$me"}, "manufacturer"),
        ({**ok, "kind": "ros2"}, "kind"),
    ]
    for driver, field in cases:
        with pytest.raises(ValueError, match=field):
            Scenario.model_validate(
                _scenario([{"id": "r", "pose": [1, 1, 0], "driver": driver}])
            )
    with pytest.raises(ValueError, match=r"robots\[1\].driver.*acme/a1"):
        Scenario.model_validate(
            _scenario(
                [
                    {"id": "r", "pose": [1, 1, 0], "driver": ok},
                    {"id": "q", "pose": [3, 1, 0], "driver": ok},
                ]
            )
        )


# -- what vehicles send ---------------------------------------------------------------


def test_state_moves_the_robot_and_its_task() -> None:
    """Position and charge come from the state; pick FINISHED reports picked once,
    drop FINISHED reports dropped and ends the order; the last node reached is
    read from the sequence id."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2)
    v.order(3)
    pick, drop = f"{v.plan.order_id}.pick", f"{v.plan.order_id}.drop"  # type: ignore[union-attr]
    assert v.on_state(_state(v, lastNodeSequenceId=2)) == []
    assert v.pose == (2.0, 1.0, 0.5) and v.charge == pytest.approx(0.8)
    assert v.reached == 1
    running = _state(v, actionStates=[_action_state(pick, "RUNNING")])
    assert v.on_state(running) == []
    done = _state(v, actionStates=[_action_state(pick, "FINISHED")])
    assert [r.kind for r in v.on_state(done)] == ["picked"]
    assert v.on_state(done) == []  # once
    both = _state(
        v,
        actionStates=[_action_state(pick, "FINISHED"), _action_state(drop, "FINISHED")],
    )
    assert [(r.kind, r.task) for r in v.on_state(both)] == [("dropped", "t1")]
    assert v.plan is None and v.task is None


def test_a_rejection_or_a_failed_action_fails_the_task_in_the_vehicles_words() -> None:
    """validationError naming the order, and a pick the vehicle reports FAILED,
    each end the task once, with what the vehicle said."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2)
    v.order(3)
    err = {
        "errorType": "noRouteError",
        "errorLevel": "WARNING",
        "errorDescription": "no way to node x5.00_y1.00",
        "errorReferences": [
            {"referenceKey": "orderId", "referenceValue": v.plan.order_id}
        ],  # type: ignore[union-attr]
    }
    reps = v.on_state(_state(v, orderId="", errors=[err]))
    assert [r.kind for r in reps] == ["failed"]
    assert "noRouteError" in reps[0].detail and "no way to node" in reps[0].detail
    assert v.on_state(_state(v, orderId="", errors=[err])) == []
    w = _vehicle()
    w.start("t2", POINTS, pick=2)
    w.order(3)
    pick = f"{w.plan.order_id}.pick"  # type: ignore[union-attr]
    failed = _state(w, actionStates=[_action_state(pick, "FAILED", "no load there")])
    reps = w.on_state(failed)
    assert [r.kind for r in reps] == ["failed"] and "no load there" in reps[0].detail


def test_an_error_about_another_order_does_not_fail_this_one() -> None:
    """An old order's rejection still listed does not end the new order."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2)
    v.order(3)
    err = {
        "errorType": "orderError",
        "errorLevel": "WARNING",
        "errorReferences": [{"referenceKey": "orderId", "referenceValue": "old"}],
    }
    assert v.on_state(_state(v, errors=[err])) == []


def test_bad_input_from_a_vehicle_is_rejected_and_changes_nothing() -> None:
    """Malformed JSON, a state failing the schema, another vehicle's serial, an
    action id we never sent: each raises Rejected with its reason, and the pose
    stays as it was."""
    v = _vehicle()
    v.start("t1", POINTS, pick=2)
    v.order(3)
    v.on_state(_state(v))
    before = v.pose
    with pytest.raises(Rejected) as info:
        parse(b"{not json")
    assert info.value.reason == "malformed"
    with pytest.raises(Rejected) as info:
        parse(b"[1, 2]")
    assert info.value.reason == "malformed"
    bad_type = _state(v)
    bad_type["agvPosition"] = {**bad_type["agvPosition"], "x": "three", "y": 9.0}
    with pytest.raises(Rejected) as info:
        v.on_state(bad_type)
    assert info.value.reason == "schema"
    missing = _state(v)
    del missing["batteryState"]
    with pytest.raises(Rejected):
        v.on_state(missing)
    other = _state(v, agvPosition={**_state(v)["agvPosition"], "x": 7.0})
    other["serialNumber"] = "agv-9"
    with pytest.raises(Rejected) as info:
        v.on_state(other)
    assert info.value.reason == "mismatch"
    stranger = _state(
        v,
        actionStates=[_action_state("made-up", "FINISHED")],
        agvPosition={**_state(v)["agvPosition"], "x": 8.0},
    )
    with pytest.raises(Rejected) as info:
        v.on_state(stranger)
    assert info.value.reason == "unknown_action"
    assert v.pose == before


def test_a_fatal_error_is_a_fault_and_a_stale_order_is_reported() -> None:
    """A FATAL error reports a fault (and recovered when it clears); a vehicle that
    comes back running an order we do not know is reported stale, once."""
    v = _vehicle()
    fatal = {"errorType": "motorFault", "errorLevel": "FATAL"}
    assert [r.kind for r in v.on_state(_state(v, errors=[fatal]))] == ["fault"]
    assert v.fatal
    assert [r.kind for r in v.on_state(_state(v))] == ["recovered"]
    stale = _state(
        v,
        orderId="someone-elses",
        nodeStates=[{"nodeId": "n1", "sequenceId": 2, "released": True}],
    )
    assert [r.kind for r in v.on_state(stale)] == ["stale"]
    assert v.on_state(stale) == []


def test_connection_messages() -> None:
    """ONLINE, then the last will CONNECTIONBROKEN: each change is seen."""
    v = _vehicle()
    h = Headers(v.dialect, "acme", "agv-1")
    assert v.on_connection(h.header("connection") | {"connectionState": "ONLINE"})
    assert v.connection == "ONLINE"
    assert not v.on_connection(h.header("connection") | {"connectionState": "ONLINE"})
    broken = h.header("connection") | {"connectionState": "CONNECTIONBROKEN"}
    assert v.on_connection(broken) and v.connection == "CONNECTIONBROKEN"
    with pytest.raises(Rejected):
        v.on_connection(h.header("connection") | {"connectionState": "SLEEPY"})


# -- our own vehicle ------------------------------------------------------------------


def _agv(pose: tuple[float, float, float] = (1.0, 1.0, 0.0)) -> SimulatedAgv:
    broker = MqttEndpoint("127.0.0.1", 1, False, None, None)  # never connected
    return SimulatedAgv(
        broker, "agv-1", pose, "acme", map_id="site", params=AgvParams(action_s=0.2)
    )


def _feed(agv: SimulatedAgv, sub: str, msg: dict[str, Any]) -> None:
    agv._inbox.put((sub, json.dumps(msg).encode()))


def _run(agv: SimulatedAgv, seconds: float) -> None:
    for _ in range(round(seconds / agv.params.dt)):
        agv.now += agv.params.dt
        agv.step()


def test_our_agv_runs_an_order_with_updates_to_the_drop() -> None:
    """dispatcher agv takes the master's order, drives the released base, waits at
    its end, takes the update stitched there, picks and drops; every state it
    would publish holds against the 2.1.0 schema."""
    agv = _agv()
    v = _vehicle("2.1.0")
    v.start("t1", POINTS, pick=2)
    _feed(agv, "order", v.order(2).message)
    _run(agv, 5.0)
    st = Headers(agv.dialect, "acme", "agv-1").header("state") | agv.state()
    assert schema_errors(st, "2.1.0", "state") == []
    assert agv.last_seq == 2  # waits at the end of the base
    assert v.on_state(st) == []
    up = v.release(5)
    assert up is not None
    _feed(agv, "order", up.message)
    _run(agv, 20.0)
    st = Headers(agv.dialect, "acme", "agv-1").header("state") | agv.state()
    assert schema_errors(st, "2.1.0", "state") == []
    kinds = [r.kind for r in v.on_state(st)]
    assert kinds == ["picked", "dropped"]
    assert agv.last_seq == 8 and agv.load is None
    assert abs(agv.pose[0] - 5.0) < 0.1 and abs(agv.pose[1] - 5.0) < 0.1


def test_our_agv_refuses_a_bad_update_a_far_first_node_and_cancels() -> None:
    """An update that does not start at the last base node: orderUpdateError; a
    new order whose first node is far away: noRouteError; cancelOrder stops the
    order and reports FINISHED; pause holds it still."""
    agv = _agv()
    v = _vehicle("2.1.0")
    v.start("t1", POINTS, pick=2)
    _feed(agv, "order", v.order(2).message)
    _run(agv, 0.5)
    bad = v.release(4)
    assert bad is not None
    bad.message["nodes"] = bad.message["nodes"][1:]
    bad.message["edges"] = bad.message["edges"][1:]
    _feed(agv, "order", bad.message)
    _run(agv, 0.2)
    assert agv.errors and agv.errors[0]["errorType"] == "orderUpdateError"
    pause = v.instant("startPause").message
    _feed(agv, "instantActions", pause)
    x = agv.pose[0]
    _run(agv, 1.0)
    assert agv.paused and agv.pose[0] == x
    cancel = v.instant("cancelOrder")
    _feed(agv, "instantActions", cancel.message)
    _run(agv, 0.2)
    st = Headers(agv.dialect, "acme", "agv-1").header("state") | agv.state()
    reps = v.on_state(st)
    assert any(r.kind == "canceled" and r.task == "t1" for r in reps)
    assert st["nodeStates"] == []
    far = _vehicle("2.1.0")
    far.start("t2", [(9.0, 9.0), (9.0, 7.0)], pick=0)
    _feed(agv, "order", far.order(2).message)
    _run(agv, 0.2)
    assert agv.errors[0]["errorType"] == "noRouteError"

"""What a WMS integrates with: places by name, the layout, batches, admission, and
the SQLite file's upkeep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import scenarios
from app.api import create_app
from sim import load_scenario
from tests.app.conftest import AUTH, READ, advance, make_settings, run_until

SINGLE = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}
DEMO = load_scenario(scenarios.path("warehouse-demo"))


def _place(name: str) -> tuple[float, float]:
    loc = DEMO.location(name)
    assert loc is not None
    return loc.point


# -- places ------------------------------------------------------------------


def test_tasks_take_places_by_name_and_answer_with_them(client: TestClient) -> None:
    """A pickup named ``dock-3`` is stored at the place's point, the name is in the
    answer and in later reads, and the task runs to completion."""
    r = client.post(
        "/v1/tasks",
        json={"pickup": {"location": "dock-3"}, "dropoff": {"x": 22.43, "y": 13.1}},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    task = r.json()
    x, y = _place("dock-3")
    assert task["pickup"] == {"x": x, "y": y, "location": "dock-3"}
    assert task["dropoff"]["location"] is None
    again = client.get(f"/v1/tasks/{task['id']}", headers=READ).json()
    assert again["pickup"]["location"] == "dock-3"
    assert run_until(client, task["id"], {"completed"}, 600)["status"] == "completed"


@pytest.mark.parametrize("end", ["pickup", "dropoff"])
def test_an_unknown_place_is_422_naming_field_and_name(
    client: TestClient, end: str
) -> None:
    """The error's loc ends in the field's ``location`` and the message names it."""
    body: dict[str, Any] = {**SINGLE, end: {"location": "dock-99"}}
    r = client.post("/v1/tasks", json=body, headers=AUTH)
    assert r.status_code == 422
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", end, "location"] and "'dock-99'" in err["msg"]
    assert client.get("/v1/tasks", headers=READ).json()["items"] == []


def test_a_point_missing_y_names_y(client: TestClient) -> None:
    """Points and places share a field; a bad point still names its own part."""
    r = client.post(
        "/v1/tasks", json={**SINGLE, "pickup": {"x": 1.0}}, headers=AUTH
    ).json()
    assert r["detail"][0]["loc"] == ["body", "pickup", "y"]


def test_estimates_take_places(client: TestClient) -> None:
    """The estimate endpoint resolves places as the task endpoint does."""
    r = client.post(
        "/v1/estimates",
        json={"pickup": {"location": "dock-1"}, "dropoff": {"location": "park-3"}},
        headers=READ,
    )
    assert r.status_code == 200 and r.json()["duration_s"] > 0


# -- layout ------------------------------------------------------------------


def test_layout_matches_the_scenario(client: TestClient) -> None:
    """The map, every place, the robots' home poses and the model, as the file has
    them; a read-only key may read it."""
    r = client.get("/v1/layout", headers=READ)
    assert r.status_code == 200
    lay = r.json()
    assert lay["name"] == DEMO.name
    assert lay["map"]["width"] == DEMO.map.width
    assert lay["map"]["resolution"] == DEMO.map.resolution
    assert [tuple(r) for r in lay["map"]["racks"]] == list(DEMO.map.racks)
    assert [(p["name"], p["kind"], p["x"], p["y"]) for p in lay["places"]] == [
        (p.name, p.kind, p.x, p.y) for p in DEMO.locations
    ]
    assert [(r["id"], r["x"], r["y"], r["theta"]) for r in lay["robots"]] == [
        (r.id, *r.pose) for r in DEMO.robots
    ]
    assert lay["robot_model"]["radius"] == DEMO.robot_model.radius


def test_layout_filters_by_kind(client: TestClient) -> None:
    """``?kind=dock`` keeps the docks; an unknown kind is a 422."""
    docks = client.get("/v1/layout?kind=dock", headers=READ).json()["places"]
    assert docks and {p["kind"] for p in docks} == {"dock"}
    assert len(docks) == sum(p.kind == "dock" for p in DEMO.locations)
    both = client.get("/v1/layout?kind=dock&kind=charger", headers=READ).json()
    assert {p["kind"] for p in both["places"]} == {"dock", "charger"}
    assert client.get("/v1/layout?kind=lift", headers=READ).status_code == 422
    assert client.get("/v1/layout").status_code == 401


# -- batches -----------------------------------------------------------------


def test_a_batch_is_stored_whole_in_order(client: TestClient) -> None:
    """201 with every task, in the batch's order; urgent items start at once."""
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    runtime.sim.dispatcher._next_batch = 1e9  # no level-2 batch during this test
    urgent = {**SINGLE, "priority": 95}
    r = client.post(
        "/v1/tasks/batch",
        json={"tasks": [SINGLE, urgent, {**SINGLE, "labels": {"order": "SO-7"}}]},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    made = r.json()["tasks"]
    assert [t["priority"] for t in made] == [50, 95, 50]
    assert made[2]["labels"] == {"order": "SO-7"}
    listed = client.get("/v1/tasks", headers=READ).json()["items"]
    assert [t["id"] for t in listed] == [t["id"] for t in made]
    advance(client, 0.1)  # less than a batch period: only the auction has run
    assert client.get(f"/v1/tasks/{made[1]['id']}", headers=READ).json()["status"] in (
        "assigned",
        "in_progress",
    )
    assert (
        client.get(f"/v1/tasks/{made[0]['id']}", headers=READ).json()["status"]
        == "queued"
    )


@pytest.mark.parametrize(
    ("bad", "loc"),
    [
        ({"pickup": {"x": 10.0, "y": 14.5}}, ["body", "tasks", 2, "pickup"]),  # rack
        ({"priority": 101}, ["body", "tasks", 2, "priority"]),  # out of range
        ({"pickup": {"location": "nowhere"}}, ["body", "tasks", 2, "pickup"]),
        ({"robots_required": 11}, ["body", "tasks", 2, "robots_required"]),  # fleet
    ],
)
def test_a_bad_item_stores_nothing_and_names_its_index(
    client: TestClient, bad: dict[str, Any], loc: list[Any]
) -> None:
    """All or nothing: one bad item is a 422 whose loc holds its index."""
    body = {"tasks": [SINGLE, SINGLE, {**SINGLE, **bad}, SINGLE]}
    r = client.post("/v1/tasks/batch", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"][: len(loc)] == loc
    assert client.get("/v1/tasks", headers=READ).json()["items"] == []


def test_batch_limits(db_url: str) -> None:
    """An empty batch and one over max_batch are 422s."""
    settings = make_settings(db_url, max_batch=3)
    with TestClient(create_app(settings, threaded=False)) as c:
        assert (
            c.post("/v1/tasks/batch", json={"tasks": []}, headers=AUTH).status_code
            == 422
        )
        r = c.post("/v1/tasks/batch", json={"tasks": [SINGLE] * 4}, headers=AUTH)
        assert r.status_code == 422 and "at most 3" in r.json()["detail"][0]["msg"]
        assert r.json()["detail"][0]["loc"] == ["body", "tasks"]


def test_a_batch_is_idempotent(client: TestClient) -> None:
    """The same key and body return the same tasks; another body is a 409."""
    key = {**AUTH, "Idempotency-Key": "batch-1"}
    body = {"tasks": [SINGLE, SINGLE]}
    first = client.post("/v1/tasks/batch", json=body, headers=key)
    again = client.post("/v1/tasks/batch", json=body, headers=key)
    assert first.status_code == again.status_code == 201
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert [t["id"] for t in again.json()["tasks"]] == [
        t["id"] for t in first.json()["tasks"]
    ]
    other = client.post("/v1/tasks/batch", json={"tasks": [SINGLE]}, headers=key)
    assert other.status_code == 409
    single = client.post("/v1/tasks", json=SINGLE, headers=key)
    assert single.status_code == 409  # one key, one request
    assert len(client.get("/v1/tasks", headers=READ).json()["items"]) == 2


# -- admission ---------------------------------------------------------------


def test_a_full_backlog_answers_503_and_stores_nothing(db_url: str) -> None:
    """Past max_open_tasks, POSTs get 503 with Retry-After; once tasks end, room
    comes back."""
    settings = make_settings(db_url, max_open_tasks=2)
    with TestClient(create_app(settings, threaded=False)) as c:
        r = c.post("/v1/tasks/batch", json={"tasks": [SINGLE] * 3}, headers=AUTH)
        assert r.status_code == 503 and r.headers["Retry-After"]
        assert "backlog is full" in r.json()["detail"]
        ids = [
            c.post("/v1/tasks", json=SINGLE, headers=AUTH).json()["id"] for _ in "ab"
        ]
        full = c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        assert full.status_code == 503 and "2 open tasks, at most 2" in full.text
        assert len(c.get("/v1/tasks", headers=READ).json()["items"]) == 2
        c.post(f"/v1/tasks/{ids[0]}/cancel", headers=AUTH)
        assert c.post("/v1/tasks", json=SINGLE, headers=AUTH).status_code == 201
        metrics = c.get("/metrics").text
        assert "dispatcher_admission_refused_total 2.0" in metrics


def test_a_repeated_key_is_answered_even_when_the_backlog_is_full(
    db_url: str,
) -> None:
    """A client that retries a POST it already made gets its task back (201,
    replayed) with the backlog full; a new key gets 503; nothing is stored twice."""
    settings = make_settings(db_url, max_open_tasks=1)
    with TestClient(create_app(settings, threaded=False)) as c:
        key = {**AUTH, "Idempotency-Key": "retry-1"}
        first = c.post("/v1/tasks", json=SINGLE, headers=key)
        again = c.post("/v1/tasks", json=SINGLE, headers=key)
        assert first.status_code == again.status_code == 201
        assert again.json()["id"] == first.json()["id"]
        assert again.headers.get("Idempotent-Replayed") == "true"
        other = {**AUTH, "Idempotency-Key": "retry-2"}
        assert c.post("/v1/tasks", json=SINGLE, headers=other).status_code == 503
        assert len(c.get("/v1/tasks", headers=READ).json()["items"]) == 1


def test_open_tasks_are_counted_again_after_a_restart(db_url: str) -> None:
    """A restarted service counts the tasks it requeued against the limit."""
    settings = make_settings(db_url, max_open_tasks=1)
    with TestClient(create_app(settings, threaded=False)) as c:
        assert c.post("/v1/tasks", json=SINGLE, headers=AUTH).status_code == 201
    with TestClient(create_app(settings, threaded=False)) as c:
        assert c.post("/v1/tasks", json=SINGLE, headers=AUTH).status_code == 503


# -- SQLite upkeep -----------------------------------------------------------


def test_the_sqlite_file_shrinks_after_pruning(tmp_path: Path) -> None:
    """Incremental auto-vacuum: events pruned past the retention give their pages
    back to the disk."""
    db = tmp_path / "shrink.db"
    settings = make_settings(f"sqlite:///{db}", event_retention=50)
    with TestClient(create_app(settings, threaded=False)) as c:
        runtime = c.app.state.runtime  # type: ignore[attr-defined]
        body = {"tasks": [{**SINGLE, "labels": {"pad": "x" * 200}}] * 50}
        for _ in range(40):
            c.post("/v1/tasks/batch", json=body, headers=AUTH)
        grown = db.stat().st_size + Path(f"{db}-wal").stat().st_size
        with runtime.engine.connect() as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        before = db.stat().st_size
        runtime.prune()
        with runtime.engine.connect() as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            mode = conn.exec_driver_sql("PRAGMA auto_vacuum").scalar()
        after = db.stat().st_size
    assert mode == 2  # incremental
    assert grown > 0 and after < before, (before, after)


# -- batteries through the service ------------------------------------------


def _battery_demo(chargers: bool = False) -> Any:
    import json

    from sim import parse_scenario

    doc = json.loads(scenarios.path("warehouse-demo").read_text())
    doc["robot_model"] = {
        "battery": {
            "capacity_wh": 1.0,  # small: an idle hour would empty it
            "idle_w": 15.0,
            "moving_w": 90.0,
            "carrying_w": 140.0,
            "charge_w": 400.0,
        }
    }
    doc["robots"][1]["battery"] = 0.5  # r1
    if not chargers:  # no chargers nor parking: the robots stand idle where they are
        doc["locations"] = [
            p for p in doc["locations"] if p["kind"] not in ("parking", "charger")
        ]
    return parse_scenario(doc)


def test_robots_show_their_battery_and_keep_it_across_a_restart(db_url: str) -> None:
    """With a battery model, /v1/robots and the metrics give each robot's charge;
    a restarted service resumes from the stored charge, not the file's."""
    sc = _battery_demo()
    settings = make_settings(db_url)
    with TestClient(create_app(settings, threaded=False, scenario=sc)) as c:
        advance(c, 60.0)  # a minute idle: 15 W of 1 Wh is 0.25 an hour
        r1 = c.get("/v1/robots/r1", headers=READ).json()["battery"]
        assert r1["soc"] == pytest.approx(0.5 - 15 * 60 / 3600, abs=0.01)
        assert r1["charging"] is False and r1["range_min"] > 0
        assert 'dispatcher_robot_battery{robot="r1"}' in c.get("/metrics").text
        before = r1["soc"]
    with TestClient(create_app(settings, threaded=False, scenario=sc)) as c:
        again = c.get("/v1/robots/r1", headers=READ).json()["battery"]["soc"]
        assert again == pytest.approx(before, abs=0.005) and again < 0.5


def test_robots_have_no_battery_without_a_model(client: TestClient) -> None:
    assert client.get("/v1/robots/r1", headers=READ).json()["battery"] is None


# -- deadlines through the service ------------------------------------------


def test_deadlines_through_the_api_and_a_restart(db_url: str) -> None:
    """deadline_in_s and deadline_at are stored as a UTC time and shown; a task
    that cannot make it raises task.at_risk in the event stream; a restarted
    service still knows the deadline."""
    from datetime import UTC, datetime, timedelta

    settings = make_settings(db_url)
    far = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 2.0, "y": 30.0}}
    with TestClient(create_app(settings, threaded=False)) as c:
        before = datetime.now(UTC)
        r = c.post("/v1/tasks", json={**far, "deadline_in_s": 5}, headers=AUTH)
        assert r.status_code == 201, r.text
        t1 = r.json()
        due = datetime.fromisoformat(t1["deadline_at"])
        assert before + timedelta(seconds=5) <= due <= before + timedelta(seconds=9)
        at = (datetime.now(UTC) + timedelta(hours=2)).isoformat()
        r = c.post("/v1/tasks", json={**SINGLE, "deadline_at": at}, headers=AUTH)
        assert r.status_code == 201, r.text
        t2 = r.json()
        run_until(c, t1["id"], {"completed"}, 300.0)
        text = c.get("/v1/events?follow=false", headers=AUTH).text
        kinds = [
            b.split("\n")[1].removeprefix("event: ")
            for b in text.split("\n\n")
            if b.strip() and t1["id"] in b
        ]
        assert kinds.count("at_risk") == 1 and "late" in kinds
        done = c.get(f"/v1/tasks/{t1['id']}", headers=READ).json()
        assert done["lateness_s"] > 0 and done["at_risk"] is False
        assert "dispatcher_tasks_late_total 1.0" in c.get("/metrics").text
        runtime = c.app.state.runtime  # type: ignore[attr-defined]
        runtime.paused = True
    with TestClient(create_app(settings, threaded=False)) as c:
        runtime = c.app.state.runtime  # type: ignore[attr-defined]
        rec = runtime.sim.records.get(t2["id"])
        if rec is not None:  # not yet done before the restart
            assert rec.deadline is not None and rec.deadline > 7000 * 0.9
        got = c.get(f"/v1/tasks/{t2['id']}", headers=READ).json()
        assert got["deadline_at"] is not None


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ({"deadline_at": "2020-01-01T00:00:00Z"}, "deadline_at"),
        ({"deadline_in_s": -3}, "deadline_in_s"),
        ({"deadline_at": "2099-01-01T00:00:00"}, "deadline_at"),  # no zone
        (
            {"deadline_at": "2099-01-01T00:00:00Z", "deadline_in_s": 60},
            "body",
        ),
    ],
)
def test_bad_deadlines_are_refused(client: TestClient, extra: Any, field: str) -> None:
    """A deadline in the past, a negative one, one without a zone, or both kinds
    at once: 422 naming the field."""
    r = client.post("/v1/tasks", json={**SINGLE, **extra}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert field in str(r.json()), r.json()


def test_chargers_through_the_api(db_url: str) -> None:
    """GET /v1/chargers lists the chargers; an operator takes one out of service
    and back; an unknown one is a 404, and a read-only key may not."""
    settings = make_settings(db_url)
    with TestClient(
        create_app(settings, threaded=False, scenario=_battery_demo(chargers=True))
    ) as c:
        got = c.get("/v1/chargers", headers=READ).json()
        assert len(got) == 4 and all(ch["in_service"] for ch in got)
        name = got[0]["name"]
        r = c.post(f"/v1/chargers/{name}/offline", headers=AUTH)
        assert r.status_code == 200 and r.json()["in_service"] is False
        advance(c, 1.0)
        assert not c.get("/v1/chargers", headers=READ).json()[0]["in_service"]
        assert c.post(f"/v1/chargers/{name}/online", headers=AUTH).json()["in_service"]
        assert c.post("/v1/chargers/nope/offline", headers=AUTH).status_code == 404
        assert c.post(f"/v1/chargers/{name}/offline", headers=READ).status_code == 403

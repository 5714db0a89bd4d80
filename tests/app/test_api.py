"""The REST API on SQLite and PostgreSQL, driven by simulated time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine

from app.api import create_app
from tests.app.conftest import AUTH, READ, advance, make_settings, run_until

SINGLE = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}
TEAM = {
    "pickup": {"x": 12.22, "y": 6.54},
    "dropoff": {"x": 40.0, "y": 5.5},
    "dropoff_heading": 0.0,
    "robots_required": 3,
    "formation": {"spacing": 2.0},
}


def _post(client: TestClient, body: dict[str, Any], **headers: str) -> Any:
    r = client.post("/v1/tasks", json=body, headers={**AUTH, **headers})
    assert r.status_code == 201, r.text
    return r.json()


def test_single_task_lifecycle(client: TestClient) -> None:
    """queued -> assigned -> in_progress (to_pickup, carrying) -> completed, every
    step recorded, durations estimated and measured."""
    task = _post(client, {**SINGLE, "labels": {"order": "SO-1"}})
    assert task["status"] == "queued" and task["labels"] == {"order": "SO-1"}
    done = run_until(client, task["id"], {"completed", "failed"}, 300)
    assert done["status"] == "completed", done
    assert len(done["robots"]) == 1
    assert done["estimated_duration_s"] > 0 and done["actual_duration_s"] > 0
    assert done["created_at"] <= done["assigned_at"] <= done["started_at"]
    assert done["started_at"] <= done["finished_at"]
    kinds = [
        e["kind"]
        for e in client.get(f"/v1/tasks/{task['id']}/events", headers=AUTH).json()
    ]
    assert kinds[:3] == ["created", "queued", "assigned"]
    phases = [
        e["data"]["detail"]
        for e in client.get(f"/v1/tasks/{task['id']}/events", headers=AUTH).json()
        if e["kind"] == "phase"
    ]
    assert phases == ["to_pickup", "carrying"]
    assert kinds[-1] == "completed"
    alloc = client.get(f"/v1/tasks/{task['id']}/allocation", headers=AUTH).json()
    (decision,) = alloc["decisions"]
    assert decision["level"] == 2 and decision["robots"] == done["robots"]
    assert decision["data"]["bid"]["cost_s"] > 0


def test_team_task_lifecycle(client: TestClient) -> None:
    task = _post(client, TEAM)
    seen: set[str] = set()
    for _ in range(400):
        body = client.get(f"/v1/tasks/{task['id']}", headers=AUTH).json()
        if body["phase"]:
            seen.add(body["phase"])
        if body["status"] in ("completed", "failed"):
            break
        teams = client.get("/v1/teams", headers=AUTH).json()
        if teams:
            assert teams[0]["task"] == task["id"] and len(teams[0]["robots"]) == 3
        advance(client, 1.0)
    assert body["status"] == "completed", body
    assert "carrying" in seen
    phases = [
        e["data"]["detail"]
        for e in client.get(f"/v1/tasks/{task['id']}/events", headers=AUTH).json()
        if e["kind"] == "phase"
    ]
    assert phases == ["gathering", "forming", "carrying"]
    assert len(body["robots"]) == 3


def test_urgent_task_is_assigned_within_one_tick(client: TestClient) -> None:
    """Priority 90: auctioned when the runtime takes it, not at the next batch."""
    client.app.state.runtime.sim.dispatcher._next_batch = 1e9  # no batch will run
    task = _post(client, {**SINGLE, "priority": 90})
    advance(client, 0.05)
    body = client.get(f"/v1/tasks/{task['id']}", headers=AUTH).json()
    assert body["status"] in ("assigned", "in_progress")
    (decision,) = client.get(f"/v1/tasks/{task['id']}/allocation", headers=AUTH).json()[
        "decisions"
    ]
    assert decision["level"] == 1 and decision["method"] == "cnp"


def test_batch_task_waits_for_the_batch(client: TestClient) -> None:
    advance(client, 0.1)  # the first batch (empty) has run; the next is 1 s on
    task = _post(client, {**SINGLE, "priority": 50})
    advance(client, 0.1)
    assert (
        client.get(f"/v1/tasks/{task['id']}", headers=AUTH).json()["status"] == "queued"
    )
    advance(client, 1.0)
    assert client.get(f"/v1/tasks/{task['id']}", headers=AUTH).json()["status"] in (
        "assigned",
        "in_progress",
    )


def test_assign_to_books_the_named_robots(client: TestClient) -> None:
    task = _post(client, {**SINGLE, "assign_to": ["r9"]})
    done = run_until(client, task["id"], {"completed", "failed"}, 300)
    assert done["status"] == "completed" and done["robots"] == ["r9"]


@pytest.mark.parametrize("stage", ["queued", "assigned", "in_progress", "carrying"])
def test_cancel_in_every_status(client: TestClient, stage: str) -> None:
    client.app.state.runtime.sim.dispatcher._next_batch = 1e9
    body = dict(TEAM) if stage == "carrying" else dict(SINGLE)
    if stage != "queued":
        body["priority"] = 90  # auctioned at once
    if stage == "assigned":
        # r0 is busy with another task, so one booked on it waits in its queue
        _post(client, {**SINGLE, "assign_to": ["r0"]})
        advance(client, 0.1)
        body["assign_to"] = ["r0"]
    task = _post(client, body)
    tid = task["id"]
    if stage == "assigned":
        advance(client, 0.1)
    elif stage == "in_progress":
        run_until(client, tid, {"in_progress"}, 30)
    elif stage == "carrying":
        for _ in range(300):
            if (
                client.get(f"/v1/tasks/{tid}", headers=AUTH).json()["phase"]
                == "carrying"
            ):
                break
            advance(client, 1.0)
    before = client.get(f"/v1/tasks/{tid}", headers=AUTH).json()
    if stage == "carrying":
        assert before["phase"] == "carrying"
    else:
        assert before["status"] == stage
    r = client.post(f"/v1/tasks/{tid}/cancel", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "canceled"
    advance(client, 2.0)
    robots = client.get("/v1/robots", headers=AUTH).json()
    assert all(rb["task"] != tid for rb in robots)
    assert all(tid not in rb["queue"] for rb in robots)
    again = client.post(f"/v1/tasks/{tid}/cancel", headers=AUTH)
    assert again.status_code == 409


def test_cancel_a_completed_task_is_a_conflict(client: TestClient) -> None:
    task = _post(client, SINGLE)
    assert run_until(client, task["id"], {"completed"}, 300)["status"] == "completed"
    r = client.post(f"/v1/tasks/{task['id']}/cancel", headers=AUTH)
    assert r.status_code == 409 and "completed" in r.json()["detail"]


def test_idempotency_key_returns_the_same_task(client: TestClient) -> None:
    a = _post(client, SINGLE, **{"Idempotency-Key": "order-77"})
    r = client.post(
        "/v1/tasks", json=SINGLE, headers={**AUTH, "Idempotency-Key": "order-77"}
    )
    assert r.status_code == 201 and r.json()["id"] == a["id"]
    assert r.headers.get("Idempotent-Replayed") == "true"
    other = client.post(
        "/v1/tasks",
        json={**SINGLE, "priority": 10},
        headers={**AUTH, "Idempotency-Key": "order-77"},
    )
    assert other.status_code == 409
    page = client.get("/v1/tasks", headers=AUTH).json()
    assert [t["id"] for t in page["items"]] == [a["id"]]


def _field(r: Any) -> tuple[int, list[str], str]:
    d = r.json()["detail"][0]
    return r.status_code, d["loc"], d["msg"]


@pytest.mark.parametrize(
    ("body", "loc", "words"),
    [
        (
            {**SINGLE, "pickup": {"x": 10.0, "y": 14.5}},
            ["body", "pickup"],
            "inside rack",
        ),
        (
            {**SINGLE, "dropoff": {"x": 500.0, "y": 5.0}},
            ["body", "dropoff"],
            "off the map",
        ),
        (
            {**SINGLE, "robots_required": 11},
            ["body", "robots_required"],
            "fleet has 10",
        ),
        ({**SINGLE, "assign_to": ["nobody"]}, ["body", "assign_to"], "unknown robot"),
        ({**SINGLE, "priority": 101}, ["body", "priority"], "less than or equal"),
        ({**SINGLE, "priority": 5.5}, ["body", "priority"], "integer"),
        ({**SINGLE, "colour": "red"}, ["body", "colour"], "Extra inputs"),
        ({"pickup": {"x": 1.0}}, ["body", "pickup", "y"], "required"),
        ({**SINGLE, "robots_required": 2, "assign_to": ["r1"]}, ["body"], "assign_to"),
    ],
)
def test_bad_input_names_the_field(
    client: TestClient, body: dict[str, Any], loc: list[str], words: str
) -> None:
    r = client.post("/v1/tasks", json=body, headers=AUTH)
    status, where, msg = _field(r)
    assert status == 422
    assert where[: len(loc)] == loc
    assert words in msg
    assert client.get("/v1/tasks", headers=AUTH).json()["items"] == []  # nothing stored


def test_nan_and_infinity_are_refused(client: TestClient) -> None:
    raw = '{"pickup": {"x": NaN, "y": 2}, "dropoff": {"x": Infinity, "y": 3}}'
    r = client.post(
        "/v1/tasks", content=raw, headers={**AUTH, "Content-Type": "application/json"}
    )
    assert r.status_code == 422
    locs = [e["loc"] for e in r.json()["detail"]]
    assert ["body", "pickup", "x"] in locs and ["body", "dropoff", "x"] in locs


def test_offline_robot_cannot_be_named(client: TestClient) -> None:
    assert (
        client.post("/v1/robots/r3/offline", headers=AUTH).json()["state"] == "offline"
    )
    r = client.post("/v1/tasks", json={**SINGLE, "assign_to": ["r3"]}, headers=AUTH)
    assert _field(r)[0] == 422 and "offline" in _field(r)[2]


def test_oversized_body_is_413(client: TestClient) -> None:
    body = {**SINGLE, "labels": {"k": "x" * 200_000}}
    r = client.post("/v1/tasks", json=body, headers=AUTH)
    assert r.status_code == 413
    assert r.json()["detail"][0]["type"] == "body_too_large"


def test_unknown_ids_are_404(client: TestClient) -> None:
    for path in (
        "/v1/tasks/nope",
        "/v1/tasks/nope/events",
        "/v1/tasks/nope/allocation",
    ):
        assert client.get(path, headers=AUTH).status_code == 404
    assert client.post("/v1/tasks/nope/cancel", headers=AUTH).status_code == 404
    assert client.get("/v1/robots/nope", headers=AUTH).status_code == 404
    assert client.post("/v1/robots/nope/offline", headers=AUTH).status_code == 404


def test_auth_and_roles(client: TestClient) -> None:
    assert client.get("/v1/tasks").status_code == 401
    assert (
        client.get("/v1/tasks", headers={"Authorization": "Bearer wrong"}).status_code
        == 401
    )
    assert (
        client.get("/v1/tasks", headers={"Authorization": "Basic abc"}).status_code
        == 401
    )
    assert client.get("/v1/tasks", headers=READ).status_code == 200
    assert client.post("/v1/tasks", json=SINGLE, headers=READ).status_code == 403
    assert client.post("/v1/robots/r1/offline", headers=READ).status_code == 403
    assert client.post("/v1/estimates", json=SINGLE, headers=READ).status_code == 200
    assert client.get("/healthz").status_code == 200


def test_pagination_and_filters(client: TestClient) -> None:
    ids = [
        _post(client, {**SINGLE, "labels": {"order": f"SO-{k % 2}"}})["id"]
        for k in range(5)
    ]
    page = client.get("/v1/tasks?limit=2", headers=AUTH).json()
    got = [t["id"] for t in page["items"]]
    while page["next_cursor"]:
        page = client.get(
            f"/v1/tasks?limit=2&cursor={page['next_cursor']}", headers=AUTH
        ).json()
        got += [t["id"] for t in page["items"]]
    assert got == ids
    odd = client.get("/v1/tasks?label=order:SO-1", headers=AUTH).json()["items"]
    assert [t["id"] for t in odd] == ids[1::2]
    advance(client, 3.0)
    robot = client.get(f"/v1/tasks/{ids[0]}", headers=AUTH).json()["robots"][0]
    mine = client.get(f"/v1/tasks?robot={robot}", headers=AUTH).json()["items"]
    assert ids[0] in [t["id"] for t in mine]
    assert client.get("/v1/tasks?status=queued", headers=AUTH).status_code == 200
    assert client.get("/v1/tasks?limit=100000", headers=AUTH).status_code == 422


def test_estimate_books_nothing(client: TestClient) -> None:
    r = client.post("/v1/estimates", json=SINGLE, headers=AUTH)
    assert r.status_code == 200
    est = r.json()
    assert len(est["robots"]) == 1 and est["duration_s"] > 0
    assert est["finish_in_s"] >= est["duration_s"]
    assert client.get("/v1/tasks", headers=AUTH).json()["items"] == []
    bad = client.post(
        "/v1/estimates", json={**SINGLE, "robots_required": 50}, headers=AUTH
    )
    assert bad.status_code == 422


def test_robot_offline_hands_back_its_task(client: TestClient) -> None:
    task = _post(client, {**SINGLE, "priority": 90})
    body = run_until(client, task["id"], {"in_progress"}, 30)
    robot = body["robots"][0]
    off = client.post(f"/v1/robots/{robot}/offline", headers=AUTH).json()
    assert off["state"] == "offline" and off["task"] is None
    done = run_until(client, task["id"], {"completed", "failed"}, 400)
    assert done["status"] == "completed" and robot not in done["robots"]
    assert done["attempts"] == 2
    back = client.post(f"/v1/robots/{robot}/online", headers=AUTH).json()
    assert back["online"]


def test_fleet_events_and_metrics(client: TestClient) -> None:
    _post(client, SINGLE)
    advance(client, 3.0)
    fleet = client.get("/v1/fleet", headers=AUTH).json()
    assert sum(fleet["robots_by_state"].values()) == 10
    assert sum(fleet["tasks_by_status"].values()) == 1
    r = client.get("/v1/events?follow=false", headers=AUTH)
    assert r.headers["content-type"].startswith("text/event-stream")
    blocks = [b for b in r.text.split("\n\n") if b.strip()]
    ids = [int(b.split("\n")[0].split(": ")[1]) for b in blocks]
    assert ids == sorted(ids) and len(ids) >= 3
    resumed = client.get(
        "/v1/events?follow=false", headers={**AUTH, "Last-Event-ID": str(ids[1])}
    )
    again = [b for b in resumed.text.split("\n\n") if b.strip()]
    assert int(again[0].split("\n")[0].split(": ")[1]) == ids[2]
    text = client.get("/metrics").text
    for name in (
        "dispatcher_queue_depth",
        "dispatcher_allocation_seconds_bucket",
        "dispatcher_robot_utilisation",
        "dispatcher_task_duration_seconds",
    ):
        assert name in text
    # requests timed by route template (ids make no new series), the stream left out
    client.get("/v1/tasks/t-nosuchtask", headers=AUTH)
    lines = client.get("/metrics").text.splitlines()
    counts = {
        line[line.index("{") + 1 : line.rindex("}")]: float(line.rsplit(" ", 1)[1])
        for line in lines
        if line.startswith("dispatcher_http_request_duration_seconds_count")
    }
    assert counts['method="POST",route="/v1/tasks",status="2xx"'] == 1.0
    assert counts.get('method="GET",route="/v1/tasks/{task_id}",status="4xx"') == 1.0, (
        counts
    )
    assert not any("/v1/events" in k for k in counts)


def test_restart_recovers_tasks_poses_and_keys(db_url: str) -> None:
    """Stop the service mid-run and start it on the same database: accepted tasks
    are all there, unfinished ones requeued and then done, robots resume where they
    stood, and an Idempotency-Key still maps to its task."""
    settings = make_settings(db_url)
    app = create_app(settings, threaded=False)
    with TestClient(app) as c:
        first = _post(c, SINGLE, **{"Idempotency-Key": "k1"})
        second = _post(c, TEAM)
        run_until(c, first["id"], {"in_progress"}, 30)
        advance(c, 10.0)
        moved = {
            r["id"]: (r["x"], r["y"]) for r in c.get("/v1/robots", headers=AUTH).json()
        }
    app2 = create_app(settings, threaded=False)
    with TestClient(app2) as c:
        robots = {
            r["id"]: (r["x"], r["y"]) for r in c.get("/v1/robots", headers=AUTH).json()
        }
        for rid, (x, y) in moved.items():
            assert robots[rid] == pytest.approx((x, y), abs=0.5)
        page = c.get("/v1/tasks", headers=AUTH).json()["items"]
        assert {t["id"] for t in page} == {first["id"], second["id"]}
        assert all(t["status"] == "queued" for t in page)
        events = c.get(f"/v1/tasks/{first['id']}/events", headers=AUTH).json()
        assert any(e["kind"] == "requeued" for e in events)
        again = c.post(
            "/v1/tasks", json=SINGLE, headers={**AUTH, "Idempotency-Key": "k1"}
        )
        assert again.json()["id"] == first["id"]
        done = run_until(c, second["id"], {"completed", "failed"}, 600)
        assert done["status"] == "completed"
        assert run_until(c, first["id"], {"completed"}, 300)["status"] == "completed"


def test_migrations_from_empty_match_the_models(db_url: str) -> None:
    """Alembic's upgrade builds exactly the tables the models describe."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from app.db import Base, create_engine_for
    from app.migrate import upgrade

    upgrade(db_url)
    engine = create_engine_for(db_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []


def test_cli_db_upgrade(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sqlalchemy import inspect

    from app.cli import main

    url = f"sqlite:///{tmp_path / 'x.db'}"
    assert main(["db", "upgrade", "--database", url]) == 0
    assert "latest schema" in capsys.readouterr().out
    tables = set(inspect(create_engine(url)).get_table_names())
    assert {"tasks", "events", "decisions", "robots", "idempotency_keys"} <= tables
    assert main(["db", "upgrade", "--database", "nosuchdb://x"]) == 2


def test_the_snapshot_is_built_at_its_rate_and_fresh_after_a_run(
    db_url: str,
) -> None:
    """Handlers read a snapshot built at ``snapshot_rate_hz`` of wall time, not
    every tick; a run of simulated time ends on a fresh one, and so does a command
    a caller waits on."""
    settings = make_settings(db_url, snapshot_rate_hz=0.001)  # one per 1000 s
    app = create_app(settings, threaded=False)
    with TestClient(app) as client:
        runtime = app.state.runtime
        seen: list[int] = []
        runtime.on_tick = lambda snap: seen.append(snap.tick)
        start = runtime.ticks
        advance(client, 2.0)
        assert runtime.ticks == start + 40
        assert len(set(seen)) <= 2  # at most one built inside the run
        assert runtime.snapshot.tick == runtime.ticks
        assert runtime.snapshot.time == pytest.approx(runtime.sim.time)
        robots = client.get("/v1/robots", headers=READ).json()
        assert {r["id"] for r in robots} == {r.id for r in runtime.snapshot.robots}


def test_a_snapshot_rate_that_is_not_positive_is_refused() -> None:
    """The setting is named in the error."""
    with pytest.raises(ValueError, match="snapshot_rate_hz"):
        make_settings("sqlite://", snapshot_rate_hz=0)

"""Several instances on one PostgreSQL database: the lease and its epoch, fencing
of a stale leader's writes, standbys serving the API and passing writes on, and
SQLite refusing a second ``serve``. In-process, deterministic; the two-process
failover is in ``test_failover.py``."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.api import create_app
from app.db import CommandRow, EventRow, RobotRow, TaskRow, create_engine_for
from app.lease import Lease
from tests.app.conftest import AUTH, advance, make_settings, run_until

ROOT = Path(__file__).resolve().parents[2]
SINGLE = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}


@pytest.fixture
def engine(pg_url: str) -> Iterator[Any]:
    from app.migrate import upgrade

    upgrade(pg_url)
    e = create_engine_for(pg_url)
    yield e
    e.dispose()


def _post(c: TestClient, body: dict[str, Any], **headers: str) -> dict[str, Any]:
    r = c.post("/v1/tasks", json=body, headers={**AUTH, **headers})
    assert r.status_code == 201, r.text
    return r.json()  # type: ignore[no-any-return]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _health(c: TestClient) -> dict[str, Any]:
    return c.get("/healthz").json()  # type: ignore[no-any-return]


def test_the_lease_goes_to_one_holder_and_its_epoch_rises(engine: Any) -> None:
    a, b = Lease(engine, "a", ttl_s=5.0), Lease(engine, "b", ttl_s=5.0)
    assert a.acquire() == 1
    assert b.acquire() is None  # live: not taken
    assert a.renew(1) and not b.renew(1)
    state = b.current()
    assert state.holder == "a" and state.live and 4.0 < state.left_s <= 5.0
    a.release(1)
    assert not a.current().live
    assert b.acquire() == 2
    assert not a.renew(1)  # a's epoch is gone for good
    assert b.current().holder == "b"


def test_racing_standbys_take_an_expired_lease_once(engine: Any) -> None:
    Lease(engine, "old", ttl_s=0.2).acquire()
    time.sleep(0.3)
    won: list[int | None] = []
    leases = [Lease(engine, f"s{k}", ttl_s=5.0) for k in range(6)]
    barrier = threading.Barrier(len(leases))

    def take(lease: Lease) -> None:
        barrier.wait()
        won.append(lease.acquire())

    threads = [threading.Thread(target=take, args=(le,)) for le in leases]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(e for e in won if e is not None) == [2]
    assert won.count(None) == len(leases) - 1


def test_a_holder_hung_mid_transaction_is_evicted(pg_url: str, engine: Any) -> None:
    """A lapsed holder whose open transaction holds the lease row blocks the
    compare-and-set (it times out, not hangs); ending the holder's sessions lets
    the standby take over. The holder's engine is the service's own
    (``create_engine_for``): its sessions must carry the instance's name."""
    from sqlalchemy.exc import OperationalError

    from app.db import create_engine_for

    hung = create_engine_for(pg_url, application_name="old")
    old = Lease(hung, "old", ttl_s=0.3)
    assert old.acquire() == 1
    conn = hung.connect()
    conn.begin()
    old.check(conn, 1)  # holds the row FOR SHARE, and never ends
    time.sleep(0.5)
    standby = Lease(engine, "standby", ttl_s=5.0)
    t0 = time.monotonic()
    with pytest.raises(OperationalError):
        standby.acquire()
    assert time.monotonic() - t0 < 3.0
    assert standby.evict("old") >= 1
    assert standby.acquire() == 2
    conn.invalidate()
    hung.dispose()


def _counts(engine: Any) -> tuple[Any, ...]:
    with engine.connect() as conn:
        events = conn.scalar(select(func.count()).select_from(EventRow))
        tasks = tuple(
            conn.execute(
                select(TaskRow.id, TaskRow.status, TaskRow.phase).order_by(TaskRow.id)
            ).all()
        )
        robots = tuple(
            conn.execute(
                select(RobotRow.id, RobotRow.x, RobotRow.y).order_by(RobotRow.id)
            ).all()
        )
    return events, tasks, robots


def test_a_stale_leader_writes_nothing_and_stands_by(pg_url: str) -> None:
    """A leader whose lease passed (it hung; a standby took over) tries to write
    its next tick: nothing it wrote is kept, it stops its runtime, and carries on
    as a standby in the same process, still taking requests."""
    app = create_app(make_settings(pg_url), threaded=False)
    with TestClient(app) as c:
        assert _health(c)["role"] == "leader"
        task = _post(c, SINGLE)
        run_until(c, task["id"], {"in_progress"}, 60)
        engine = app.state.engine
        # another instance takes the lease while this one is not looking
        assert Lease(engine, "usurper").acquire(seen_epoch=1) == 2
        before = _counts(engine)
        advance(c, 5.0)  # ticks that move robots and would store their poses
        assert _counts(engine) == before
        health = _health(c)
        assert health["role"] == "standby"
        assert app.state.runtime.active is False
        # still serving: a task posted here is stored for whoever leads
        again = _post(c, SINGLE)
        with engine.connect() as conn:
            pending = conn.execute(
                select(CommandRow.payload).where(CommandRow.done_at.is_(None))
            ).all()
        assert {"tasks": [again["id"]]} in [p for (p,) in pending]
        metrics = c.get("/metrics").text
        assert "dispatcher_leader 0.0" in metrics


def test_a_standby_serves_reads_and_passes_writes_to_the_leader(pg_url: str) -> None:
    """Two instances in one process: the second stands by, serves tasks from the
    database and robots from the leader's stored snapshot, and what is posted or
    canceled through it reaches the leader; idempotency keys hold across both."""
    settings = make_settings(pg_url)
    lead_app = create_app(settings, threaded=False)
    with TestClient(lead_app) as lead:
        standby_app = create_app(settings, threaded=False)
        with TestClient(standby_app) as standby:
            a, b = _health(lead), _health(standby)
            assert (a["role"], b["role"]) == ("leader", "standby")
            assert b["leader"] == a["instance"] != b["instance"]
            lead_node, standby_node = lead_app.state.node, standby_app.state.node

            task = _post(standby, SINGLE, **{"Idempotency-Key": "both"})
            same = _post(lead, SINGLE, **{"Idempotency-Key": "both"})
            assert same["id"] == task["id"]
            assert lead_node.run_commands() == 1
            done = run_until(lead, task["id"], {"completed"}, 300)
            assert done["status"] == "completed"
            seen = standby.get(f"/v1/tasks/{task['id']}", headers=AUTH).json()
            assert seen["status"] == "completed"

            lead_node.store_snapshot()
            standby_node._read_snapshot()
            robots = {r["id"]: r for r in lead.get("/v1/robots", headers=AUTH).json()}
            mirrored = standby.get("/v1/robots", headers=AUTH).json()
            assert {r["id"]: r for r in mirrored} == robots
            fleet = standby.get("/v1/fleet", headers=AUTH).json()
            assert fleet["tasks_by_status"]["completed"] == 1

            # a cancel through the standby waits for the leader to apply it
            other = _post(lead, SINGLE)
            answer: dict[str, Any] = {}

            def cancel() -> None:
                r = standby.post(f"/v1/tasks/{other['id']}/cancel", headers=AUTH)
                answer.update(r.json())

            t = threading.Thread(target=cancel)
            t.start()
            deadline = time.monotonic() + 5
            while t.is_alive() and time.monotonic() < deadline:
                lead_node.run_commands()
                advance(lead, 0.2)
            t.join()
            assert answer["status"] == "canceled"
            # the standby's own runtime never ran or wrote
            assert standby_app.state.runtime.ticks == 0


def test_a_task_the_fleet_refused_is_not_admitted_again_from_its_command(
    tmp_path: Path,
) -> None:
    """A task this instance's own request handed over fails (the fleet changed
    under it); the stored command for it, read while its row still said queued,
    must not hand it over a second time."""
    from allocation import InfeasibleTask
    from app.runtime import spec_of_row

    app = create_app(make_settings(f"sqlite:///{tmp_path / 'x.db'}"), threaded=False)
    with TestClient(app):
        rt = app.state.runtime
        row = TaskRow(
            id="t-refused",
            status="queued",
            pickup_x=46.0,
            pickup_y=2.0,
            dropoff_x=22.43,
            dropoff_y=13.1,
            robots_required=1,
            priority=50,
        )
        calls: list[str] = []
        real = rt.sim.add_task

        def refuse(spec: Any, assign: Any = None) -> None:
            calls.append(spec.id)
            raise InfeasibleTask(spec.id, "no robot can take it now")

        rt.sim.add_task = refuse
        with pytest.raises(InfeasibleTask):
            rt.admit(spec_of_row(row), reserved=True)
        rt.sim.add_task = real
        rt.call(lambda sim: rt.admit_rows([row]))
        assert calls == ["t-refused"]
        assert "t-refused" not in rt.sim.records


def test_a_takeover_rebuilds_the_floor_and_says_so(pg_url: str) -> None:
    """The standby takes the lease once the leader's passes: it requeues the work
    in progress as a restart does, writes ``leader.changed``, and its metrics
    show it leads."""
    settings = make_settings(pg_url)
    first = create_app(settings, threaded=False)
    with TestClient(first) as lead:
        task = _post(lead, SINGLE)
        run_until(lead, task["id"], {"in_progress"}, 60)
        advance(lead, 3.0)
        second = create_app(settings, threaded=False)
        with TestClient(second) as standby:
            assert _health(standby)["role"] == "standby"
            lead_epoch = first.state.node.epoch
            first.state.node.lease.release(lead_epoch)  # its lease runs out
            second.state.node._try_lead()
            assert _health(standby)["role"] == "leader"
            advance(lead, 1.0)  # the old leader's next tick is fenced
            assert _health(lead)["role"] == "standby"
            events = standby.get(f"/v1/tasks/{task['id']}/events", headers=AUTH)
            kinds = [e["kind"] for e in events.json()]
            assert kinds[-1] == "requeued"
            done = run_until(standby, task["id"], {"completed"}, 300)
            assert done["status"] == "completed"
            with second.state.engine.connect() as conn:
                changed = conn.execute(
                    select(EventRow.data).where(EventRow.kind == "leader.changed")
                ).all()
            assert [d["epoch"] for (d,) in changed] == [1, 2]
            assert changed[-1][0]["previous"] == _health(lead)["instance"]
            assert "dispatcher_leader 1.0" in standby.get("/metrics").text
            assert "dispatcher_leader_changes_total 1.0" in standby.get("/metrics").text


def test_a_second_serve_on_one_sqlite_file_refuses_to_start(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'one.db'}"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from app.ha import single_instance_lock; "
            f"single_instance_lock({url!r}); print('held', flush=True); time.sleep(60)",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "app.cli",
                "serve",
                "--no-dashboard",
                "--port",
                str(_free_port()),
                "--database",
                url,
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "DISPATCHER_API_KEY": "k" * 20},
        )
    finally:
        holder.kill()
        holder.wait()
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "two instances need PostgreSQL" in lines[0], r.stderr

"""Webhooks: subscriptions, signed deliveries to a local receiver, retries, order per
subscription, deletion, and the outbox surviving a restart."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, get_args

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.api import create_app
from app.settings import Settings
from app.webhooks import (
    EVENT_TYPES,
    Destinations,
    EventType,
    sign,
    url_problem,
    verify,
)
from tests.app.conftest import AUTH, READ, advance, make_settings, run_until
from tests.app.receiver import Receiver, receiver

SECRET = "whsec-test-0123456789abcdef"
SINGLE = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}


@contextmanager
def _service(db_url: str, **kw: Any) -> Iterator[TestClient]:
    kw = {"webhook_allow_private": True} | kw  # the receiver is on loopback
    settings = make_settings(
        db_url, webhook_retry_base_s=0.01, webhook_retry_max_s=0.05, **kw
    )
    with TestClient(create_app(settings, threaded=False)) as c:
        yield c


def _subscribe(c: TestClient, url: str, events: list[str]) -> str:
    r = c.post(
        "/v1/webhooks",
        json={"url": url, "events": events, "secret": SECRET},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def _deliver(c: TestClient, done: Callable[[], bool], limit_s: float = 10.0) -> None:
    """Run the delivery worker's rounds in this thread until ``done()``."""
    worker = c.app.state.webhook_worker  # type: ignore[attr-defined]
    deadline = time.monotonic() + limit_s
    while not done():
        assert time.monotonic() < deadline, "deliveries did not arrive in time"
        worker.run_due(wait=True)
        time.sleep(0.01)


def _events(rcv: Receiver) -> list[dict[str, Any]]:
    return [json.loads(b) for b in rcv.bodies()]


def test_event_types_are_documented() -> None:
    """Every type a subscription may name has a description, and no other."""
    assert set(get_args(EventType)) == set(EVENT_TYPES)


def test_signatures_verify_and_a_wrong_secret_does_not(db_url: str) -> None:
    """A delivery carries the event id, type, time and data, signed over the raw
    body; verifying with the subscription's secret passes, with another fails."""
    with receiver() as rcv, _service(db_url) as c:
        _subscribe(c, rcv.url, ["task.created"])
        task = c.post("/v1/tasks", json=SINGLE, headers=AUTH).json()
        _deliver(c, lambda: len(rcv.received) >= 1)
        got = rcv.received[0]
        body = json.loads(got.body)
        assert set(body) == {"id", "type", "created_at", "data"}
        assert body["type"] == "task.created" and body["data"]["task_id"] == task["id"]
        assert got.headers["Dispatcher-Event-Id"] == body["id"]
        header = got.headers["Dispatcher-Signature"]
        assert verify(SECRET, header, got.body)
        assert not verify("another-secret-0123456789", header, got.body)
        assert not verify(SECRET, header, got.body + b" ")  # body altered
        t = int(header.split(",")[0][2:])
        assert not verify(SECRET, header, got.body, now=t + 3600)  # a replay


def test_sign_matches_the_documented_recipe() -> None:
    """v1 is the hex HMAC-SHA256 of "<t>.<body>" keyed by the secret."""
    import hashlib
    import hmac

    mac = hmac.new(b"k" * 16, b"1700000000.{}", hashlib.sha256).hexdigest()
    assert sign("k" * 16, 1700000000, b"{}") == f"t=1700000000,v1={mac}"


def test_500_twice_then_200_is_delivered_three_times_and_no_more(db_url: str) -> None:
    """Retries follow 5xx until a 2xx; then the delivery is done, and its three
    attempts are listed with their statuses."""
    with receiver() as rcv, _service(db_url) as c:
        rcv.script = [500, 500]
        wid = _subscribe(c, rcv.url, ["task.created"])
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        _deliver(c, lambda: len(rcv.received) >= 3)
        for _ in range(20):  # more rounds send nothing more
            c.app.state.webhook_worker.run_due(wait=True)  # type: ignore[attr-defined]
            time.sleep(0.01)
        assert len(rcv.received) == 3
        assert len({e["id"] for e in _events(rcv)}) == 1  # one event, three tries
        (d,) = c.get(f"/v1/webhooks/{wid}/deliveries", headers=READ).json()
        assert d["status"] == "delivered" and d["delivered_at"] is not None
        assert [a["status_code"] for a in d["attempts"]] == [500, 500, 200]
        assert [a["error"] for a in d["attempts"]] == ["HTTP 500", "HTTP 500", ""]


def test_retries_stop_at_the_limit_and_4xx_is_not_retried(db_url: str) -> None:
    """A receiver that keeps failing gets webhook_max_attempts tries; one that
    answers 400 gets one, and the delivery is marked failed."""
    with receiver() as rcv, _service(db_url, webhook_max_attempts=3) as c:
        rcv.default = 503
        wid = _subscribe(c, rcv.url, ["task.created"])
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)

        def ended() -> bool:
            out = c.get(f"/v1/webhooks/{wid}/deliveries", headers=READ).json()
            return bool(out) and out[0]["status"] == "failed"

        _deliver(c, ended)
        assert len(rcv.received) == 3
        rcv.default = 400
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        _deliver(c, lambda: len(rcv.received) == 4)
        c.app.state.webhook_worker.run_due(wait=True)  # type: ignore[attr-defined]
        newest = c.get(f"/v1/webhooks/{wid}/deliveries", headers=READ).json()[0]
        assert newest["status"] == "failed" and len(newest["attempts"]) == 1


def test_deliveries_keep_their_order_per_subscription(db_url: str) -> None:
    """A failed head of the line is retried before anything after it is sent."""
    with receiver() as rcv, _service(db_url) as c:
        rcv.script = [500]
        _subscribe(c, rcv.url, ["task.created"])
        ids = [
            c.post("/v1/tasks", json=SINGLE, headers=AUTH).json()["id"]
            for _ in range(5)
        ]
        _deliver(c, lambda: len(rcv.received) >= 6)
        seen = [e["data"]["task_id"] for e in _events(rcv)]
        assert seen == [ids[0], *ids]  # the first twice (500, then 200), in order


def test_deleting_a_subscription_stops_deliveries(db_url: str) -> None:
    """After DELETE nothing more is sent; the subscription is gone from the list."""
    with receiver() as rcv, _service(db_url) as c:
        wid = _subscribe(c, rcv.url, ["task.created"])
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        _deliver(c, lambda: len(rcv.received) == 1)
        assert c.delete(f"/v1/webhooks/{wid}", headers=AUTH).status_code == 204
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        for _ in range(10):
            c.app.state.webhook_worker.run_due(wait=True)  # type: ignore[attr-defined]
        assert len(rcv.received) == 1
        assert c.get("/v1/webhooks", headers=READ).json() == []
        assert c.delete(f"/v1/webhooks/{wid}", headers=AUTH).status_code == 404
        assert c.get(f"/v1/webhooks/{wid}/deliveries", headers=READ).status_code == 200
        assert c.get("/v1/webhooks/wh-none/deliveries", headers=READ).status_code == 404


def test_a_task_and_a_robot_send_their_lifecycle(db_url: str) -> None:
    """created, assigned, started, completed for a task; offline and online for a
    robot taken out of service and back."""
    with receiver() as rcv, _service(db_url) as c:
        _subscribe(c, rcv.url, list(EVENT_TYPES))
        task = c.post("/v1/tasks", json=SINGLE, headers=AUTH).json()
        assert run_until(c, task["id"], {"completed"}, 600)["status"] == "completed"
        c.post("/v1/robots/r3/offline", headers=AUTH)
        advance(c, 0.2)
        c.post("/v1/robots/r3/online", headers=AUTH)
        advance(c, 0.2)
        _deliver(c, lambda: any(e["type"] == "robot.online" for e in _events(rcv)))
        types = [e["type"] for e in _events(rcv)]
        mine = [
            e["type"] for e in _events(rcv) if e["data"].get("task_id") == task["id"]
        ]
        assert mine == [
            "task.created",
            "task.assigned",
            "task.started",
            "task.completed",
        ]
        assert types.index("robot.offline") < types.index("robot.online")


def test_pending_deliveries_survive_a_restart(db_url: str) -> None:
    """What was stored and not yet sent is sent by the next process."""
    with receiver() as rcv:
        with _service(db_url) as c:
            _subscribe(c, rcv.url, ["task.created"])
            task = c.post("/v1/tasks", json=SINGLE, headers=AUTH).json()
        assert rcv.received == []
        with _service(db_url) as c:
            _deliver(c, lambda: len(rcv.received) == 1)
        assert _events(rcv)[0]["data"]["task_id"] == task["id"]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"url": "ftp://example.com/x"}, "url"),  # not http(s)
        ({"url": "http:///nohost"}, "url"),  # no host
        ({"url": "http://user:pw@example.com/"}, "url"),  # credentials would show
        ({"events": ["task.exploded"]}, "events"),  # no such event type
        ({"events": []}, "events"),  # nothing to send
        ({"events": ["task.failed", "task.failed"]}, "events"),  # twice
        ({"secret": "short"}, "secret"),  # under 16 characters
    ],
)
def test_bad_subscriptions_are_422_naming_the_field(
    client: TestClient, body: dict[str, Any], field: str
) -> None:
    """Each bad field is refused, nothing is stored."""
    good = {"url": "https://example.com/hook", "events": ["task.failed"]}
    r = client.post(
        "/v1/webhooks", json={**good, "secret": SECRET, **body}, headers=AUTH
    )
    assert r.status_code == 422, r.text
    assert any(field in e["loc"] or field in e["msg"] for e in r.json()["detail"])
    assert client.get("/v1/webhooks", headers=READ).json() == []


def test_private_addresses_need_the_setting() -> None:
    """Loopback, private and link-local hosts are refused unless allowed."""
    for url in (
        "http://127.0.0.1:9/x",
        "http://localhost/x",
        "http://10.1.2.3/x",
        "http://169.254.169.254/latest",
        "http://[::1]/x",
    ):
        assert url_problem(url, False) is not None, url
        assert url_problem(url, True) is None, url
    assert url_problem("https://wms.example.com/hook", False) is None


def test_listed_networks_and_hosts_are_allowed_and_nothing_else_private() -> None:
    """``DISPATCHER_WEBHOOK_ALLOWED_NETWORKS`` lets the on-site WMS in (its network
    or its host name) while other private addresses stay refused, the message
    naming the setting; a bad entry names the field."""
    allowed = Destinations.parse(["10.20.0.0/16", "fd00::/64", "WMS.site.local"])
    for url in (
        "http://10.20.4.5/hook",
        "http://[fd00::7]/x",
        "http://wms.site.local/h",
    ):
        assert url_problem(url, allowed) is None, url
    for url in ("http://10.30.0.1/x", "http://127.0.0.1/x", "http://169.254.169.254/"):
        problem = url_problem(url, allowed)
        assert problem is not None and "WEBHOOK_ALLOWED_NETWORKS" in problem, url
    # at delivery, a listed name may resolve privately; an unlisted one may not
    assert allowed.allows("wms.site.local", "192.168.9.9")
    assert not allowed.allows("other.example", "192.168.9.9")
    assert allowed.allows("other.example", "10.20.0.9")
    with pytest.raises(ValidationError, match="webhook_allowed_networks"):
        Settings(webhook_allowed_networks=["10.0.0.0/33"])
    env = Settings(webhook_allowed_networks="10.20.0.0/16, wms.site.local")  # type: ignore[arg-type]
    assert env.webhook_destinations() == Destinations.parse(
        ["10.20.0.0/16", "wms.site.local"]
    )


def test_a_receiver_in_an_allowed_network_gets_its_deliveries(db_url: str) -> None:
    """Private addresses refused, but loopback listed: the receiver on 127.0.0.1
    is subscribed and delivered to, the worker checking again at delivery."""
    with (
        receiver() as rcv,
        _service(
            db_url,
            webhook_allow_private=False,
            webhook_allowed_networks=["127.0.0.0/8"],
        ) as c,
    ):
        _subscribe(c, rcv.url, ["task.created"])
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        _deliver(c, lambda: len(rcv.received) >= 1)


def test_secrets_are_never_echoed_nor_logged(
    db_url: str, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    """Neither the answer to POST nor the list shows the secret, nor do logs."""
    caplog.set_level(logging.DEBUG)
    with receiver() as rcv, _service(db_url) as c:
        r = c.post(
            "/v1/webhooks",
            json={"url": rcv.url, "events": ["task.created"], "secret": SECRET},
            headers=AUTH,
        )
        listed = c.get("/v1/webhooks", headers=READ)
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        _deliver(c, lambda: len(rcv.received) == 1)
        read_only = c.post(
            "/v1/webhooks",
            json={"url": rcv.url, "events": ["task.created"], "secret": SECRET},
            headers=READ,
        )
    out = capsys.readouterr()
    seen = r.text + listed.text + caplog.text + out.out + out.err
    assert SECRET not in seen and "secret" not in r.json()
    assert read_only.status_code == 403

"""Keys, CORS and limits: what a service on a warehouse network must refuse."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

import app.api
from app.api import create_app
from app.api.ratelimit import RateLimiter
from tests.app.conftest import AUTH, OPERATOR, READ, READER, make_settings
from tests.app.test_api import SINGLE


def _client(tmp_path: Path, **kw: object) -> TestClient:
    return TestClient(
        create_app(
            make_settings(f"sqlite:///{tmp_path / 's.db'}", **kw), threaded=False
        )
    )


def test_keys_are_never_logged_or_echoed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    caplog.set_level(logging.DEBUG)
    with _client(tmp_path) as c:
        c.post("/v1/tasks", json=SINGLE, headers=AUTH)
        bad = c.get(
            "/v1/tasks", headers={"Authorization": "Bearer wrong-key-000000000"}
        )
        assert bad.status_code == 401
        c.post("/v1/tasks", json=SINGLE, headers=READ)
        app_state = c.app.state  # type: ignore[attr-defined]
        text = repr(app_state.settings) + bad.text
    out = capsys.readouterr()
    seen = caplog.text + out.out + out.err + text
    for key in (OPERATOR, READER, "wrong-key-000000000"):
        assert key not in seen
    # only hashes are held, and every one is compared in constant time
    assert all(len(h) == 64 and OPERATOR not in h for h, _ in app_state.keys)
    assert "compare_digest" in app.api.deps.caller.__code__.co_names


def test_read_only_key_cannot_write(tmp_path: Path) -> None:
    with _client(tmp_path) as c:
        for path in ("/v1/tasks", "/v1/robots/r1/offline", "/v1/robots/r1/online"):
            r = c.post(path, json=SINGLE, headers=READ)
            assert r.status_code == 403 and "read-only" in r.json()["detail"]
        assert c.get("/v1/tasks", headers=READ).json()["items"] == []


def test_cors_is_closed_unless_configured(tmp_path: Path) -> None:
    pre = {
        "Origin": "https://evil.example",
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "authorization",
    }
    with _client(tmp_path) as c:
        r = c.options("/v1/tasks", headers=pre)
        assert "access-control-allow-origin" not in r.headers
        r = c.get("/v1/tasks", headers={**AUTH, "Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers
    with _client(tmp_path, cors_origins=["https://wms.example"]) as c:
        ok = c.options("/v1/tasks", headers={**pre, "Origin": "https://wms.example"})
        assert ok.headers["access-control-allow-origin"] == "https://wms.example"
        no = c.options("/v1/tasks", headers=pre)
        assert "access-control-allow-origin" not in no.headers


def test_rate_limiter_on_a_fake_clock() -> None:
    """A burst of ``per_s`` passes and the next is refused; a fifth of a second
    later one more passes; each key has its own bucket."""
    now = [100.0]
    limiter = RateLimiter(5.0, clock=lambda: now[0])
    assert [limiter.take("a") for _ in range(6)] == [True] * 5 + [False]
    assert limiter.take("b")
    now[0] += 0.2
    assert limiter.take("a") and not limiter.take("a")
    now[0] += 10.0  # a long pause refills only up to the burst
    assert sum(limiter.take("a") for _ in range(8)) == 5
    assert RateLimiter(0.0).take("a")


def test_body_page_and_rate_limits(tmp_path: Path) -> None:
    with _client(tmp_path, rate_limit_per_s=5.0, max_page_size=10) as c:
        # the clock stands still: however slow the machine, no token comes back
        c.app.state.rates.clock = lambda: 0.0  # type: ignore[attr-defined]
        big = {**SINGLE, "labels": {f"k{i}": "x" * 250 for i in range(30)}}
        body = b'{"pickup": {"x": 1, "y": 1}, "pad": "' + b"x" * 70_000 + b'"}'
        r = c.post(
            "/v1/tasks",
            content=body,
            headers={**AUTH, "Content-Type": "application/json"},
        )
        assert r.status_code == 413 and r.json()["detail"][0]["loc"] == ["body"]
        assert c.get("/v1/tasks?limit=11", headers=READ).status_code == 422
        codes = [c.get("/v1/fleet", headers=READ).status_code for _ in range(12)]
        assert codes == [200] * 4 + [429] * 8  # the 422 above took one token
        limited = c.get("/v1/fleet", headers=READ)
        assert limited.status_code == 429 and limited.headers["Retry-After"] == "1"
        # the bucket is per key: the operator's is untouched
        assert c.post("/v1/tasks", json=big, headers=AUTH).status_code in (201, 422)
        assert c.get("/v1/fleet", headers=AUTH).status_code == 200

"""Service fixtures: a database per test (SQLite file, and PostgreSQL where a server
is reachable), an app in deterministic mode, and keys of both roles."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.api import create_app
from app.settings import Settings

OPERATOR = "operator-key-0123456789"
READER = "reader-key-0123456789ab"
AUTH = {"Authorization": f"Bearer {OPERATOR}"}
READ = {"Authorization": f"Bearer {READER}"}

SHARED_POSTGRES_URL = os.environ.get(
    "DISPATCHER_TEST_POSTGRES_URL",
    "postgresql://postgres:postgres@127.0.0.1:5432/dispatcher_test",
)
# each pytest-xdist worker resets a database of its own: dispatcher_test_gw0, ...
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
POSTGRES_URL = (
    f"{SHARED_POSTGRES_URL}_{_WORKER}" if _WORKER.isalnum() else SHARED_POSTGRES_URL
)


def _engine(url: str, **kw: Any) -> Any:
    return create_engine(url.replace("postgresql://", "postgresql+psycopg://", 1), **kw)


def _postgres_reason() -> str | None:
    """None if the test server answers (the worker's database created if need
    be), else why not."""
    try:
        if POSTGRES_URL != SHARED_POSTGRES_URL:
            shared = _engine(
                SHARED_POSTGRES_URL,
                connect_args={"connect_timeout": 3},
                isolation_level="AUTOCOMMIT",
            )
            name = POSTGRES_URL.rsplit("/", 1)[1]
            with shared.connect() as conn:
                known = conn.execute(
                    text("select 1 from pg_database where datname = :n"), {"n": name}
                ).first()
                if known is None:
                    conn.execute(text(f'CREATE DATABASE "{name}"'))
            shared.dispose()
        engine = _engine(POSTGRES_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("select 1"))
        engine.dispose()
    except Exception as exc:  # any failure to reach it is a reason to skip
        return f"no PostgreSQL at {POSTGRES_URL}: {str(exc).splitlines()[0]}"
    return None


_PG_REASON = _postgres_reason()


def _reset_postgres() -> None:
    engine = _engine(POSTGRES_URL)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh, empty database of each kind."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'dispatcher.db'}"
    if _PG_REASON is not None:
        if os.environ.get("DISPATCHER_REQUIRE_POSTGRES"):
            pytest.fail(_PG_REASON)  # CI promised a server: its absence is a failure
        pytest.skip(_PG_REASON)
    _reset_postgres()
    return POSTGRES_URL


@pytest.fixture
def pg_url() -> str:
    """A fresh, empty PostgreSQL database (what several instances share)."""
    if _PG_REASON is not None:
        if os.environ.get("DISPATCHER_REQUIRE_POSTGRES"):
            pytest.fail(_PG_REASON)
        pytest.skip(_PG_REASON)
    _reset_postgres()
    return POSTGRES_URL


def make_settings(db_url: str, **kw: Any) -> Settings:
    """Settings for a test: both keys, the demo warehouse, a 1 s batch."""
    base: dict[str, Any] = {
        "database_url": db_url,
        "api_key": OPERATOR,
        "api_keys": [{"key": READER, "role": "read-only"}],
        "batch_period_s": 1.0,
        "time_budget_s": 0.05,
        "dashboard": False,
    }
    base.update(kw)
    return Settings(**base)


@pytest.fixture
def client(db_url: str) -> Iterator[TestClient]:
    """The service on ``db_url``, its runtime driven by ``client.app.state.runtime``."""
    app = create_app(make_settings(db_url), threaded=False)
    with TestClient(app) as c:
        yield c


def advance(client: TestClient, seconds: float) -> None:
    """Run simulated time in the test's thread."""
    client.app.state.runtime.advance(seconds)  # type: ignore[attr-defined]


def run_until(
    client: TestClient, task_id: str, statuses: set[str], limit: float
) -> Any:
    """Advance a second at a time until the task reaches one of ``statuses``."""
    t = 0.0
    while t < limit:
        body = client.get(f"/v1/tasks/{task_id}", headers=AUTH).json()
        if body["status"] in statuses:
            return body
        advance(client, 1.0)
        t += 1.0
    return client.get(f"/v1/tasks/{task_id}", headers=AUTH).json()

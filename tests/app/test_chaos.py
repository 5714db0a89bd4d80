"""The crash harness, short: ``dispatcher serve`` killed with SIGKILL twice while a
client posts with idempotency keys, on SQLite and on PostgreSQL. Nothing is lost or
doubled, every task ends, the robots end idle, and every task that completed had its
``task.completed`` webhook delivered."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from tests.conftest import bench_module


def _chaos() -> ModuleType:
    return bench_module("chaos")


def test_sigkill_restarts_lose_nothing(db_url: str, tmp_path: Path) -> None:
    chaos = _chaos()
    report = chaos.run(
        db_url,
        tasks=16,
        kills=2,
        seed=1,
        rate=8.0,
        settle_s=180.0,
        log=tmp_path / "serve.log",
    )
    print("\n".join(report.lines()))
    assert report.ok, (
        "\n".join(report.lines()) + "\n" + (tmp_path / "serve.log").read_text()[-3000:]
    )
    assert report.kills == 2 and report.posted == 16 and report.stored == 16
    assert set(report.statuses) <= {"completed", "failed"}
    assert report.completed_twice == 0
    completed = report.statuses["completed"]
    assert completed > 0 and report.hooks_received >= completed

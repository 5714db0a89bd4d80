"""Two real ``dispatcher serve`` processes on the CI PostgreSQL, short: the leader
killed with SIGKILL and hung with SIGSTOP under a task load, tasks posted to both.
Each takeover happens within the lease, the hung leader steps down when it
resumes (its writes fenced), no poll of both ``/healthz`` ever sees two leaders,
and every task completes exactly once with every webhook event delivered."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import bench_module


def test_kill_and_hang_of_the_leader_lose_nothing(pg_url: str, tmp_path: Path) -> None:
    failover = bench_module("failover")
    log = tmp_path / "serve.log"
    report = failover.run(
        pg_url, kills=1, hangs=1, rate=1.0, gap_s=(3.0, 4.0), settle_s=180.0, log=log
    )
    print("\n".join(report.lines()))
    assert report.ok, "\n".join(report.lines()) + "\n" + log.read_text()[-3000:]
    assert len(report.kill_takeover_s) == 1 and len(report.hang_takeover_s) == 1
    assert max(report.kill_takeover_s + report.hang_takeover_s) < 10.0
    assert report.step_down_s and report.two_leaders == 0 and report.poll_rounds > 50
    assert report.posted > 0 and report.statuses["completed"] == report.posted
    assert report.lost == 0 and report.completed_twice == 0 and report.hooks_lost == 0
    text = log.read_text()
    assert "stands by: the lease passed to another instance" in text
    assert "Role: leader (" in text and "Role: standby (" in text

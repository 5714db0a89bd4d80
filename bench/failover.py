"""Two ``dispatcher serve`` processes on one PostgreSQL database, the leader killed
and hung in turn under a steady task load: how long a takeover takes, and whether
anything is lost, done twice, or seen led by two at once.

It resets the database's ``public`` schema, starts two instances, subscribes a
loopback webhook receiver to every task event, and posts tasks at ``--rate`` per
second, each to one instance or the other (and, on any failure, to the other one
with the same ``Idempotency-Key``). Meanwhile, every few seconds, it finds the
leader and either kills it (SIGKILL, then starts it again as a standby) or hangs
it (SIGSTOP; once the other instance has taken over, SIGCONT: it must step down).
Both ``/healthz`` are polled every 0.1 s throughout.

At the end it waits for every task to end and every webhook delivery to be made,
then checks: every task that got a 201 is stored once and ended; none completed
twice; every stored webhook event reached the receiver; no poll round saw two
leaders. Takeover time is from the signal to the other instance's ``/healthz``
answering ``role: leader``. It prints the figures and exits 1 on any violation.

    python bench/failover.py [--kills 10] [--hangs 5] [--rate 0.5] [--speed 10]
                             [--database postgresql://...]
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import func, select, text

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from chaos import AUTH, KEY, Server, demo_bodies  # noqa: E402

from app.db import DeliveryRow, EventRow, TaskRow, create_engine_for  # noqa: E402
from tests.app.receiver import receiver  # noqa: E402

FINAL = {"completed", "failed", "canceled"}
DEFAULT_DB = os.environ.get(
    "DISPATCHER_TEST_POSTGRES_URL",
    "postgresql://postgres:postgres@127.0.0.1:5432/dispatcher_test",
)
HOOK_EVENTS = [
    "task.created",
    "task.assigned",
    "task.started",
    "task.completed",
    "task.failed",
    "task.requeued",
]


@dataclass
class Report:
    """What the run did and what the final check found."""

    kill_takeover_s: list[float] = field(default_factory=list)
    hang_takeover_s: list[float] = field(default_factory=list)
    step_down_s: list[float] = field(default_factory=list)
    posted: int = 0
    retries: int = 0
    stored: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    lost: int = 0
    completed_twice: int = 0
    hook_events: int = 0
    hooks_lost: int = 0
    hooks_repeated: int = 0
    poll_rounds: int = 0
    two_leaders: int = 0
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """No violation found."""
        return not self.problems

    def lines(self) -> list[str]:
        """The figures, for people."""

        def spread(xs: list[float]) -> str:
            if not xs:
                return "-"
            return (
                f"p50 {statistics.median(xs):.2f} s, max {max(xs):.2f} s "
                f"(n={len(xs)}: {', '.join(f'{x:.1f}' for x in xs)})"
            )

        both = self.kill_takeover_s + self.hang_takeover_s
        return [
            f"takeover after SIGKILL: {spread(self.kill_takeover_s)}",
            f"takeover after SIGSTOP: {spread(self.hang_takeover_s)}",
            f"takeover, all: {spread(both)}",
            f"hung leader standing by after SIGCONT: {spread(self.step_down_s)}",
            f"tasks posted (201): {self.posted}, retried on the other instance "
            f"{self.retries}; stored {self.stored}; by status: "
            + ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())),
            f"tasks lost: {self.lost}; completed twice: {self.completed_twice}",
            f"webhook events stored: {self.hook_events}, lost: {self.hooks_lost} "
            f"(repeats of one event id, at least once: {self.hooks_repeated})",
            f"health poll rounds: {self.poll_rounds}, with two leaders: "
            f"{self.two_leaders}",
            f"violations: {len(self.problems)}"
            + "".join(f"\n  - {p}" for p in self.problems[:20]),
            f"wall time: {self.seconds:.1f} s",
        ]


class Cluster:
    """Two instances on one database, and a poller of both ``/healthz``."""

    def __init__(self, database: str, speed: float, log: Path) -> None:
        self.servers = [
            Server(
                database,
                speed,
                log,
                # the default batch period: 1 s at speed 10 re-plans the queue ten
                # times a wall second, a flood of task.assigned events
                {"DISPATCHER_RETRY_BUDGET": "20", "DISPATCHER_BATCH_PERIOD_S": "5"},
            )
            for _ in range(2)
        ]
        self.roles: list[str | None] = [None, None]
        self.rounds = 0
        self.two_leaders = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def start(self) -> None:
        """Start the first instance, wait for it to lead, then the second."""
        self.servers[0].start()
        self.wait_role(0, "leader", 30)
        self.servers[1].start()
        self._thread.start()
        self.wait_role(1, "standby", 30)

    def stop(self) -> None:
        """Stop polling, then both instances."""
        self._stop.set()
        self._thread.join(5)
        for s in self.servers:
            if s.proc is not None and s.proc.poll() is None:
                os.killpg(s.proc.pid, signal.SIGCONT)
            s.stop()

    def _poll(self) -> None:
        """Ask both at once, every 0.1 s. Two answers of ``leader`` in one round
        are two leaders; so is a leader's answer sent after a newer epoch's
        leader had answered (a stale leader that did not know)."""
        newest = (0, -1.0)  # (epoch, when its leader's answer came back)
        with httpx.Client(timeout=0.3) as client:
            while not self._stop.is_set():
                answers: list[tuple[float, float, dict[str, Any] | None]] = [
                    (0.0, 0.0, None)
                ] * 2

                def ask(k: int, answers: list[Any] = answers) -> None:
                    sent = time.monotonic()
                    try:
                        body = client.get(f"{self.servers[k].base}/healthz").json()
                    except (httpx.HTTPError, ValueError):
                        body = None
                    answers[k] = (sent, time.monotonic(), body)

                threads = [threading.Thread(target=ask, args=(k,)) for k in (0, 1)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                self.roles = [a[2]["role"] if a[2] else None for a in answers]
                self.rounds += 1
                leading = [a for a in answers if a[2] and a[2]["role"] == "leader"]
                if len(leading) > 1:
                    self.two_leaders += 1
                for sent, got, body in leading:
                    assert body is not None
                    if body["epoch"] < newest[0] and sent > newest[1]:
                        self.two_leaders += 1
                    if body["epoch"] > newest[0]:
                        newest = (body["epoch"], got)
                self._stop.wait(0.1)

    def role(self, k: int) -> str | None:
        """What instance ``k`` answered at the last poll (None: no answer)."""
        try:
            r = httpx.get(f"{self.servers[k].base}/healthz", timeout=0.5)
            return str(r.json()["role"])
        except (httpx.HTTPError, ValueError, KeyError):
            return None

    def wait_role(self, k: int, role: str, limit_s: float) -> float | None:
        """Seconds until instance ``k`` answers ``role`` (None: not in time)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < limit_s:
            if self.role(k) == role:
                return time.monotonic() - t0
            time.sleep(0.05)
        return None

    def leader(self) -> int | None:
        """Which instance leads now."""
        for k in range(2):
            if self.role(k) == "leader":
                return k
        return None


def _post_all(
    cluster: Cluster,
    bodies: list[dict[str, Any]],
    rate: float,
    report: Report,
    ids: dict[str, str],
    stop: threading.Event,
) -> None:
    """The client: a task every ``1 / rate`` s, to either instance, retried on the
    other with its key until a 201."""
    rng = random.Random(7)
    with httpx.Client(timeout=3.0) as client:
        for i, body in enumerate(bodies):
            if stop.wait(1.0 / rate):
                return
            key = f"failover-{i}"
            k = rng.randrange(2)
            for _ in range(200):
                server = cluster.servers[k]
                try:
                    r = client.post(
                        f"{server.base}/v1/tasks",
                        json=body,
                        headers={**AUTH, "Idempotency-Key": key},
                    )
                except httpx.HTTPError:
                    r = None
                if r is not None and r.status_code == 201:
                    task = r.json()["id"]
                    if key in ids and ids[key] != task:
                        report.problems.append(f"key {key}: {ids[key]} then {task}")
                    ids[key] = task
                    report.posted += 1
                    break
                if r is not None and r.status_code < 500:
                    report.problems.append(f"key {key}: {r.status_code} {r.text[:200]}")
                    break
                report.retries += 1
                k = 1 - k
                time.sleep(0.1)


def _reset(database: str) -> None:
    engine = create_engine_for(database)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


def run(
    database: str = DEFAULT_DB,
    kills: int = 10,
    hangs: int = 5,
    rate: float = 0.5,
    speed: float = 10.0,
    gap_s: tuple[float, float] = (4.0, 7.0),
    settle_s: float = 600.0,
    seed: int = 0,
    log: Path | None = None,
) -> Report:
    """One failover run against ``database`` (its schema is reset first)."""
    rng = random.Random(seed)
    report = Report()
    t0 = time.monotonic()
    log = log or Path(tempfile.mkstemp(prefix="failover-", suffix=".log")[1])
    _reset(database)
    pool = demo_bodies()
    bodies = [pool[rng.randrange(len(pool))] for _ in range(100_000)]
    cluster = Cluster(database, speed, log)
    ids: dict[str, str] = {}
    stop = threading.Event()
    with receiver() as hooks:
        try:
            cluster.start()
            r = httpx.post(
                f"{cluster.servers[0].base}/v1/webhooks",
                json={"url": hooks.url, "events": HOOK_EVENTS, "secret": KEY},
                headers=AUTH,
            )
            r.raise_for_status()
            client = threading.Thread(
                target=_post_all,
                args=(cluster, bodies, rate, report, ids, stop),
                daemon=True,
            )
            client.start()
            events = ["kill"] * kills + ["hang"] * hangs
            rng.shuffle(events)
            for what in events:
                time.sleep(rng.uniform(*gap_s))
                _fail_over(cluster, what, report)
            stop.set()
            client.join(30)
            _settle(cluster, ids, settle_s, report)
            _check(database, ids, hooks, report)
        finally:
            stop.set()
            cluster.stop()
    report.poll_rounds = cluster.rounds
    report.two_leaders = cluster.two_leaders
    if cluster.two_leaders:
        report.problems.append(f"{cluster.two_leaders} poll rounds saw two leaders")
    report.seconds = time.monotonic() - t0
    return report


def _fail_over(cluster: Cluster, what: str, report: Report) -> None:
    """Kill or hang the leader, time the other's takeover, bring the first back."""
    k = cluster.leader()
    if k is None:
        report.problems.append(f"no leader before a {what}")
        return
    victim, other = cluster.servers[k], 1 - k
    assert victim.proc is not None
    if what == "kill":
        victim.kill()
    else:
        os.killpg(victim.proc.pid, signal.SIGSTOP)
    took = cluster.wait_role(other, "leader", 30)
    if took is None:
        report.problems.append(f"no takeover within 30 s after a {what}")
    else:
        (report.kill_takeover_s if what == "kill" else report.hang_takeover_s).append(
            took
        )
    if what == "kill":
        victim.start()
        if cluster.wait_role(k, "standby", 30) is None:
            report.problems.append("a restarted instance did not stand by")
    else:
        time.sleep(1.0)
        os.killpg(victim.proc.pid, signal.SIGCONT)
        down = cluster.wait_role(k, "standby", 30)
        if down is None:
            report.problems.append("a resumed leader did not stand by")
        else:
            report.step_down_s.append(down)


def _settle(
    cluster: Cluster, ids: dict[str, str], settle_s: float, report: Report
) -> None:
    """Wait until every posted task has ended."""
    deadline = time.monotonic() + settle_s
    while time.monotonic() < deadline:
        k = cluster.leader()
        if k is not None:
            base = cluster.servers[k].base
            try:
                open_ = httpx.get(f"{base}/v1/fleet", headers=AUTH, timeout=2).json()[
                    "tasks_by_status"
                ]
                if not any(v for s, v in open_.items() if s not in FINAL):
                    return
            except (httpx.HTTPError, ValueError, KeyError):
                pass
        time.sleep(1.0)
    report.problems.append(f"tasks still open {settle_s:g} s after the load stopped")


def _check(database: str, ids: dict[str, str], hooks: Any, report: Report) -> None:
    engine = create_engine_for(database)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the outbox drains
            with engine.connect() as conn:
                pending = conn.scalar(
                    select(func.count())
                    .select_from(DeliveryRow)
                    .where(DeliveryRow.status == "pending")
                )
            if not pending:
                break
            time.sleep(0.5)
        with engine.connect() as conn:
            rows = dict(conn.execute(select(TaskRow.id, TaskRow.status)).all())
            completions = Counter(
                conn.execute(
                    select(EventRow.task_id).where(EventRow.kind == "completed")
                ).scalars()
            )
            stored_hooks = set(conn.execute(select(DeliveryRow.event_id)).scalars())
            completed_hooks = {
                b
                for (b,) in conn.execute(
                    select(DeliveryRow.body).where(DeliveryRow.type == "task.completed")
                )
            }
    finally:
        engine.dispose()
    report.stored = len(rows)
    report.statuses = Counter(rows.values())
    posted = set(ids.values())
    report.lost = sum(1 for t in posted if rows.get(t) not in FINAL)
    if report.lost:
        report.problems.append(f"{report.lost} posted tasks missing or not ended")
    if len(rows) != len(posted):
        report.problems.append(f"{len(rows)} tasks stored for {len(posted)} posted")
    report.completed_twice = sum(1 for n in completions.values() if n > 1)
    if report.completed_twice:
        report.problems.append(f"{report.completed_twice} tasks completed twice")
    done = {t for t, s in rows.items() if s == "completed"}
    with_hook = {
        t for t in done if any(f'"task_id":"{t}"' in b for b in completed_hooks)
    }
    if done - with_hook:
        report.problems.append(f"{len(done - with_hook)} completions without an event")
    received = Counter(
        r.headers.get("Dispatcher-Event-Id") for r in list(hooks.received)
    )
    report.hook_events = len(stored_hooks)
    report.hooks_lost = len(stored_hooks - set(received))
    report.hooks_repeated = sum(n - 1 for n in received.values() if n > 1)
    if report.hooks_lost:
        report.problems.append(f"{report.hooks_lost} webhook events never delivered")


def main() -> int:
    """Run it and print the report; 1 on a violation."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--database", default=DEFAULT_DB)
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--hangs", type=int, default=5)
    ap.add_argument("--rate", type=float, default=0.5, help="tasks posted per second")
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    log = Path(tempfile.mkstemp(prefix="failover-", suffix=".log")[1])
    report = run(
        args.database,
        args.kills,
        args.hangs,
        args.rate,
        args.speed,
        seed=args.seed,
        log=log,
    )
    print("\n".join(report.lines()))
    print(f"servers' log: {log}")
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())

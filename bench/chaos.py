"""Kill the service at random and check that nothing is lost.

Starts ``dispatcher serve`` on a database, posts tasks from a client that retries
every request with its ``Idempotency-Key`` until it gets a 201, and meanwhile kills
the server with SIGKILL at random moments and starts it again. At the end it checks:
every task the client got a 201 for exists exactly once and reaches a final status;
none was completed twice; the robots are consistent (none holds a task, none is busy,
none is left offline); and a webhook receiver on loopback, subscribed to
``task.completed`` before the first task, got a delivery for every task that
completed (at least once: it counts the repeats). It prints the counts and exits 1 on
any violation.

    python bench/chaos.py [--tasks 60] [--kills 5] [--rate 5] [--seed 0]
                          [--database URL]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim import TaskSpec  # noqa: E402
from tests.app.receiver import Receiver, receiver  # noqa: E402

KEY = "chaos-harness-key-0123456789"
AUTH = {"Authorization": f"Bearer {KEY}"}
FINAL = {"completed", "failed", "canceled"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_bodies() -> list[dict[str, Any]]:
    """The warehouse-demo's tasks as API bodies: valid on its map, teams included."""
    scenario = json.loads((ROOT / "scenarios" / "warehouse-demo.json").read_text())
    out = []
    for t in scenario["tasks"]:
        body: dict[str, Any] = {
            "pickup": {"x": t["pickup"][0], "y": t["pickup"][1]},
            "dropoff": {"x": t["dropoff"][0], "y": t["dropoff"][1]},
            "robots_required": t.get("robots_required", 1),
            "priority": t.get("priority", 50),
        }
        for k in ("dropoff_heading", "formation"):
            if t.get(k) is not None:
                body[k] = t[k]
        out.append(body)
    return out


def spec_body(t: TaskSpec) -> dict[str, Any]:
    """A scenario task as a ``POST /v1/tasks`` body."""
    body: dict[str, Any] = {
        "pickup": {"x": t.pickup[0], "y": t.pickup[1]},
        "dropoff": {"x": t.dropoff[0], "y": t.dropoff[1]},
        "robots_required": t.robots_required,
        "priority": t.priority,
    }
    if t.dropoff_heading is not None:
        body["dropoff_heading"] = t.dropoff_heading
    if t.formation is not None:
        body["formation"] = t.formation.model_dump(exclude_none=True)
    return body


class Server:
    """``dispatcher serve`` in its own process group, restartable."""

    def __init__(
        self,
        database: str,
        speed: float,
        log: Path,
        env: dict[str, str] | None = None,
    ) -> None:
        self.env = {
            "DISPATCHER_API_KEY": KEY,
            "DISPATCHER_BATCH_PERIOD_S": "1",
            "DISPATCHER_RETRY_BUDGET": "5",
            # the harness's receiver is on loopback; retry soon after a restart
            "DISPATCHER_WEBHOOK_ALLOW_PRIVATE": "true",
            "DISPATCHER_WEBHOOK_RETRY_BASE_S": "0.2",
            "DISPATCHER_WEBHOOK_RETRY_MAX_S": "1",
            **(env or {}),
        }
        self.database = database
        self.speed = speed
        self.port = _port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self, timeout: float = 60.0) -> None:
        """Start it and wait until /healthz answers."""
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "app.cli",
                    "serve",
                    "--no-dashboard",
                    "--port",
                    str(self.port),
                    "--speed",
                    str(self.speed),
                    "--database",
                    self.database,
                ],
                cwd=ROOT,
                env={**os.environ, **self.env},
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.starts += 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            try:
                if httpx.get(f"{self.base}/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise TimeoutError("server did not come up")

    def kill(self) -> None:
        """SIGKILL, no goodbye."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        """A clean stop (SIGTERM), SIGKILL if it hangs."""
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.kill()


@dataclass
class Report:
    """What the run did and what the final check found."""

    posted: int = 0
    attempts: int = 0
    retries: int = 0
    replays: int = 0
    kills: int = 0
    stored: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    completed_twice: int = 0
    hooks_received: int = 0
    hooks_repeated: int = 0
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """No violation found."""
        return not self.problems

    def lines(self) -> list[str]:
        """The counts, for people."""
        return [
            f"tasks posted (201 received): {self.posted}, requests {self.attempts}, "
            f"retries after a failed request {self.retries}, idempotent replays "
            f"{self.replays}",
            f"server killed with SIGKILL and restarted: {self.kills} times",
            f"tasks stored: {self.stored}; by status: "
            + ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())),
            f"completed twice: {self.completed_twice}",
            f"task.completed webhooks received: {self.hooks_received} "
            f"(repeats of one event id, at least once: {self.hooks_repeated})",
            f"violations: {len(self.problems)}"
            + "".join(f"\n  - {p}" for p in self.problems[:20]),
            f"wall time: {self.seconds:.1f} s",
        ]


def _post_all(
    server: Server,
    bodies: list[dict[str, Any]],
    seed: int,
    report: Report,
    ids: dict[str, str],
    done: threading.Event,
    deadline: float,
    rate: float,
) -> None:
    """The client: a task every ``1 / rate`` s, each posted until a 201, retrying
    with its key."""
    with httpx.Client(timeout=5.0) as client:
        for i, body in enumerate(bodies):
            time.sleep(1.0 / rate)
            key = f"chaos-{seed}-{i}"
            while time.monotonic() < deadline:
                report.attempts += 1
                try:
                    r = client.post(
                        f"{server.base}/v1/tasks",
                        json=body,
                        headers={**AUTH, "Idempotency-Key": key},
                    )
                except httpx.HTTPError:
                    report.retries += 1
                    time.sleep(0.2)
                    continue
                if r.status_code == 201:
                    task = r.json()["id"]
                    if r.headers.get("Idempotent-Replayed") == "true":
                        report.replays += 1
                    if key in ids and ids[key] != task:
                        report.problems.append(
                            f"key {key} answered {ids[key]} and then {task}"
                        )
                    ids[key] = task
                    report.posted += 1
                    break
                if r.status_code >= 500:
                    report.retries += 1
                    time.sleep(0.2)
                    continue
                report.problems.append(f"key {key}: {r.status_code} {r.text[:200]}")
                break
    done.set()


def _all_tasks(base: str) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    cursor = None
    while True:
        params: dict[str, Any] = {"limit": 500}
        if cursor:
            params["cursor"] = cursor
        page = httpx.get(f"{base}/v1/tasks", params=params, headers=AUTH, timeout=10)
        page.raise_for_status()
        body = page.json()
        out += body["items"]
        cursor = body["next_cursor"]
        if not cursor:
            return out


def run(
    database: str,
    tasks: int = 60,
    kills: int = 5,
    seed: int = 0,
    speed: float = 20.0,
    rate: float = 5.0,
    settle_s: float = 300.0,
    log: Path | None = None,
) -> Report:
    """One chaos run against ``database``; the report of what it found."""
    rng = random.Random(seed)
    pool = demo_bodies()
    bodies = [pool[rng.randrange(len(pool))] for _ in range(tasks)]
    report = Report()
    t0 = time.monotonic()
    log = log or Path(tempfile.mkstemp(prefix="chaos-", suffix=".log")[1])
    server = Server(database, speed, log)
    with receiver() as hooks:
        server.start()
        r = httpx.post(
            f"{server.base}/v1/webhooks",
            json={"url": hooks.url, "events": ["task.completed"], "secret": KEY},
            headers=AUTH,
        )
        r.raise_for_status()
        _run(server, bodies, rng, seed, rate, kills, settle_s, report, hooks)
    report.seconds = time.monotonic() - t0
    return report


def _run(
    server: Server,
    bodies: list[dict[str, Any]],
    rng: random.Random,
    seed: int,
    rate: float,
    kills: int,
    settle_s: float,
    report: Report,
    hooks: Receiver,
) -> None:
    ids: dict[str, str] = {}
    done = threading.Event()
    client = threading.Thread(
        target=_post_all,
        args=(
            server,
            bodies,
            seed,
            report,
            ids,
            done,
            time.monotonic() + settle_s,
            rate,
        ),
        daemon=True,
    )
    client.start()
    try:
        for _ in range(kills):
            time.sleep(rng.uniform(0.5, 3.0))
            server.kill()
            report.kills += 1
            time.sleep(rng.uniform(0.0, 0.5))  # the client meets a dead port
            server.start()
        client.join(settle_s)
        if not done.is_set():
            report.problems.append("the client did not finish posting")
        deadline = time.monotonic() + settle_s
        try:
            stored = _all_tasks(server.base)
            while time.monotonic() < deadline and any(
                t["status"] not in FINAL for t in stored
            ):
                time.sleep(1.0)
                stored = _all_tasks(server.base)
        except httpx.HTTPStatusError as exc:  # a bug of its own: say so, with the log
            report.problems.append(
                f"GET {exc.request.url} answered {exc.response.status_code} while "
                f"the tasks settled; the server's last traceback:\n"
                + last_traceback(server.log)
            )
            return
        _check(server.base, stored, ids, report)
        _check_hooks(stored, hooks, deadline, report)
    finally:
        server.stop()


def last_traceback(log: Path) -> str:
    """The last traceback the server wrote to its log, or its last lines."""
    text = log.read_text(errors="replace") if log.exists() else ""
    at = text.rfind("Traceback (most recent call last)")
    return text[at : at + 6000] if at >= 0 else text[-3000:]


def _check_hooks(
    stored: list[dict[str, Any]], hooks: Receiver, deadline: float, report: Report
) -> None:
    """Every completed task's ``task.completed`` reached the receiver."""
    done = {t["id"] for t in stored if t["status"] == "completed"}
    while True:
        events = [json.loads(b) for b in hooks.bodies()]
        seen = {e["data"]["task_id"] for e in events if e["type"] == "task.completed"}
        if done <= seen or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    report.hooks_received = len(events)
    report.hooks_repeated = len(events) - len({e["id"] for e in events})
    missing = done - seen
    if missing:
        report.problems.append(
            f"{len(missing)} completed tasks never delivered task.completed: "
            f"{sorted(missing)[:5]}"
        )
    if seen - done:
        report.problems.append(f"task.completed for tasks not completed: {seen - done}")


def _check(
    base: str, stored: list[dict[str, Any]], ids: dict[str, str], report: Report
) -> None:
    by_id = Counter(t["id"] for t in stored)
    report.stored = len(stored)
    report.statuses = Counter(t["status"] for t in stored)
    for key, tid in ids.items():
        if by_id[tid] != 1:
            report.problems.append(f"{key}: task {tid} stored {by_id[tid]} times")
    extra = set(by_id) - set(ids.values())
    if extra:
        report.problems.append(
            f"{len(extra)} stored tasks no 201 named: {sorted(extra)[:5]}"
        )
    for t in stored:
        if t["status"] not in FINAL:
            report.problems.append(f"task {t['id']} still {t['status']}")
        if t["status"] == "failed" and not t["reason"]:
            report.problems.append(f"task {t['id']} failed with no reason")
        events = httpx.get(
            f"{base}/v1/tasks/{t['id']}/events", headers=AUTH, timeout=10
        ).json()
        n = sum(e["kind"] == "completed" for e in events)
        if n > 1:
            report.completed_twice += 1
            report.problems.append(f"task {t['id']} completed {n} times")
        if (n == 1) != (t["status"] == "completed"):
            report.problems.append(
                f"task {t['id']} is {t['status']} with {n} completed events"
            )
    robots = httpx.get(f"{base}/v1/robots", headers=AUTH, timeout=10).json()
    for r in robots:
        # an idle robot may still be on its way to a parking place
        if (
            r["task"] is not None
            or r["queue"]
            or r["state"] not in ("idle", "moving_aside")
        ):
            report.problems.append(
                f"robot {r['id']} is {r['state']} with task {r['task']} and queue "
                f"{r['queue']} after every task ended"
            )
        if not r["online"]:
            report.problems.append(f"robot {r['id']} came back offline")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=60)
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=5.0, help="tasks posted per second")
    ap.add_argument("--database", help="database URL (default: a new SQLite file)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = args.database or f"sqlite:///{tmp}/chaos.db"
        print(f"database {url.split('@')[-1]}; {args.tasks} tasks, {args.kills} kills")
        report = run(url, args.tasks, args.kills, args.seed, args.speed, args.rate)
    print("\n".join(report.lines()))
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

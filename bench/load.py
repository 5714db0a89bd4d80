"""Sustained load: 10,000 tasks posted at 200 per second to a running service.

Starts ``dispatcher serve`` (warehouse-demo, simulation at ``--speed``, SQLite, a small
event retention so pruning shows), posts tasks open-loop at ``--rate`` from client
threads in this process, and every few seconds prints the server's resident memory,
the database's event count and file size. At the end it prints the POST latency
percentiles and checks that every task that got a 201 is stored, once, with a status.

    python bench/load.py [--tasks 10000] [--rate 200] [--speed 20] [--retention 20000]
                         [--robots N] [--traffic reactive|planned]

``--robots N`` serves a generated warehouse of N robots (cross aisles, a block of
racks per 125 robots) instead of warehouse-demo, and posts its task points; then
run it at ``--speed 1`` to see whether the service keeps real time under the load.
It also prints what the client threads cost (this process's CPU time) and what
the server used, both as shares of one core.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from chaos import AUTH, Server, demo_bodies, spec_body  # noqa: E402

sys.path.insert(0, str(ROOT))
from sim import generate_scenario  # noqa: E402


def generated(robots: int, path: Path) -> list[dict[str, Any]]:
    """Write a generated warehouse of ``robots`` robots (no tasks) to ``path``;
    its tasks as API bodies."""
    sc = generate_scenario(
        robots,
        4 * robots,
        0.1,
        seed=0,
        cross_aisle_m=3.5,
        team_spacing_m=5.0,
        blocks=max(2, -(-robots // 125)),
    )
    doc = sc.model_dump(mode="json", exclude_none=True)
    doc["tasks"] = []
    path.write_text(json.dumps(doc))
    return [spec_body(t) for t in sc.tasks]


def post_histogram(base: str) -> dict[float, float]:
    """The server's own timing of POST /v1/tasks: cumulative counts by bucket
    bound (s), from ``/metrics``."""
    out: dict[float, float] = {}
    for line in httpx.get(f"{base}/metrics", timeout=10).text.splitlines():
        if (
            line.startswith("dispatcher_http_request_duration_seconds_bucket")
            and 'method="POST"' in line
            and 'route="/v1/tasks"' in line
        ):
            le = line.split('le="')[1].split('"')[0]
            bound = math.inf if le == "+Inf" else float(le)
            out[bound] = out.get(bound, 0.0) + float(line.rsplit(" ", 1)[1])
    return out


def tick_histogram(base: str) -> dict[float, float]:
    """The runtime's tick durations: cumulative counts by bucket bound (s), from
    ``/metrics`` (empty where the tree has no such histogram)."""
    out: dict[float, float] = {}
    for line in httpx.get(f"{base}/metrics", timeout=10).text.splitlines():
        if line.startswith("dispatcher_tick_duration_seconds_bucket"):
            le = line.split('le="')[1].split('"')[0]
            bound = math.inf if le == "+Inf" else float(le)
            out[bound] = float(line.rsplit(" ", 1)[1])
    return out


def tick_summary(before: dict[float, float], after: dict[float, float]) -> str:
    """How many ticks ran past the control period, and the longest's bucket."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    if not counts or counts[-1] <= 0:
        return "no ticks counted"
    total = counts[-1]
    late = total - next((c for b, c in zip(bounds, counts, strict=True) if b >= 0.05))
    longest = next(b for b, c in zip(bounds, counts, strict=True) if c >= total)
    return (
        f"{total:.0f} ticks, {late:.0f} past 50 ms, the longest <= "
        f"{'inf' if math.isinf(longest) else f'{1000 * longest:g} ms'}"
    )


def task_writes(base: str) -> tuple[float, float]:
    """(tasks created, transactions that stored them) from ``/metrics``; zeros
    where the tree counts no such transactions."""
    got = {"dispatcher_tasks_created_total": 0.0, "dispatcher_task_writes_total": 0.0}
    for line in httpx.get(f"{base}/metrics", timeout=10).text.splitlines():
        name, _, value = line.partition(" ")
        if name in got:
            got[name] = float(value)
    return got["dispatcher_tasks_created_total"], got["dispatcher_task_writes_total"]


def server_p99(before: dict[float, float], after: dict[float, float]) -> str:
    """The bucket the 99th percentile of the server-side times falls in."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    if not counts or counts[-1] <= 0:
        return "no samples"
    for b, c in zip(bounds, counts, strict=True):
        if c >= 0.99 * counts[-1]:
            share = (
                100
                * next(
                    (c2 for b2, c2 in zip(bounds, counts, strict=True) if b2 >= 0.05),
                    counts[-1],
                )
                / counts[-1]
            )
            return f"<= {1000 * b:g} ms ({share:.1f}% within 50 ms)"
    return "over the largest bucket"


def cpu_s(pid: int) -> float:
    """User and system CPU seconds a process has used, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mib(pid: int) -> float:
    """Resident memory of a process (MiB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _events(db: Path) -> tuple[int, int]:
    """(events stored, highest event id) read straight from the file."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
        n, top = conn.execute("select count(*), max(id) from events").fetchone()
    return int(n), int(top or 0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=10_000)
    ap.add_argument("--rate", type=float, default=200.0, help="tasks per second")
    ap.add_argument("--speed", type=float, default=20.0, help="simulation speed")
    ap.add_argument("--retention", type=int, default=20_000, help="events kept")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument(
        "--access-log", action="store_true", help="keep uvicorn's per-request log on"
    )
    ap.add_argument("--every", type=float, default=5.0, help="s between samples")
    ap.add_argument("--robots", type=int, default=0, help="a generated fleet")
    ap.add_argument("--traffic", choices=["reactive", "planned"], default="reactive")
    args = ap.parse_args()

    pool = demo_bodies()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "load.db"
        env = {
            # the service's own batch period (5 s), events kept as asked
            "DISPATCHER_BATCH_PERIOD_S": "5",
            "DISPATCHER_EVENT_RETENTION": str(args.retention),
            "DISPATCHER_ACCESS_LOG": "true" if args.access_log else "false",
        }
        if args.traffic != "reactive":  # older trees know no such setting
            env["DISPATCHER_TRAFFIC"] = args.traffic
        if args.robots:
            site = Path(tmp) / "site.json"
            pool = generated(args.robots, site)
            env["DISPATCHER_SCENARIO"] = str(site)
            # the site has more robots than open tasks can keep busy otherwise
            env["DISPATCHER_MAX_OPEN_TASKS"] = str(max(10_000, args.tasks))
        server = Server(f"sqlite:///{db}", args.speed, Path(tmp) / "serve.log", env)
        server.start()
        assert server.proc is not None
        server_cpu0 = cpu_s(server.proc.pid)
        hist0 = post_histogram(server.base)
        writes0 = task_writes(server.base)
        ticks0 = tick_histogram(server.base)
        client_cpu0 = time.process_time()
        latencies: list[float] = []
        ids: list[str] = []
        errors: Counter[str] = Counter()
        lock = threading.Lock()
        t_start = time.monotonic() + 0.5
        per_client = args.rate / args.clients

        finished: list[float] = []

        def client(k: int) -> None:
            with httpx.Client(timeout=10.0) as http:
                for i in range(k, args.tasks, args.clients):
                    at = t_start + (i // args.clients) / per_client
                    delay = at - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    t0 = time.perf_counter()
                    try:
                        r = http.post(
                            f"{server.base}/v1/tasks",
                            json=pool[i % len(pool)],
                            headers={**AUTH, "Idempotency-Key": f"load-{i}"},
                        )
                    except httpx.HTTPError as exc:
                        with lock:
                            errors[type(exc).__name__] += 1
                        continue
                    dt = time.perf_counter() - t0
                    with lock:
                        latencies.append(dt)
                        if r.status_code == 201:
                            ids.append(r.json()["id"])
                        else:
                            errors[str(r.status_code)] += 1
            with lock:
                finished.append(time.monotonic())

        threads = [
            threading.Thread(target=client, args=(k,), daemon=True)
            for k in range(args.clients)
        ]
        for t in threads:
            t.start()
        print(" wall s | posted | RSS MiB | events kept | max event id | db MiB")
        samples: list[float] = []
        sim0 = httpx.get(f"{server.base}/healthz").json()["sim_time_s"]
        next_at = t_start + args.every
        while any(t.is_alive() for t in threads):
            for t in threads:
                t.join(max(0.0, next_at - time.monotonic()))
            if time.monotonic() < next_at and any(t.is_alive() for t in threads):
                continue
            next_at += args.every
            n, top = _events(db)
            rss = rss_mib(server.proc.pid)
            samples.append(rss)
            print(
                f"{time.monotonic() - t_start:7.1f} | {len(ids):6d} | {rss:7.1f} | "
                f"{n:11d} | {top:12d} | {db.stat().st_size / 2**20:6.1f}",
                flush=True,
            )
        wall = max(finished) - t_start
        sim_s = httpx.get(f"{server.base}/healthz").json()["sim_time_s"] - sim0
        sim_wall = time.monotonic() - t_start
        server_cpu = cpu_s(server.proc.pid) - server_cpu0
        hist1 = post_histogram(server.base)
        writes1 = task_writes(server.base)
        ticks1 = tick_histogram(server.base)
        client_cpu = time.process_time() - client_cpu0
        time.sleep(2.0)  # the last commands reach the runtime
        stored: Counter[str] = Counter()
        statuses: Counter[str] = Counter()
        cursor = None
        with httpx.Client(timeout=30.0) as http:
            while True:
                params: dict[str, object] = {"limit": 500}
                if cursor:
                    params["cursor"] = cursor
                page = http.get(
                    f"{server.base}/v1/tasks", params=params, headers=AUTH
                ).json()
                for t in page["items"]:
                    stored[t["id"]] += 1
                    statuses[t["status"]] += 1
                cursor = page["next_cursor"]
                if not cursor:
                    break
        rss_end = rss_mib(server.proc.pid)
        n, top = _events(db)
        server.stop()
    lat = sorted(latencies)
    print(
        f"{args.robots or 'warehouse-demo'} robots, {args.traffic} traffic; CPU over "
        f"the posting: server {server_cpu / sim_wall:.2f} of a core, client threads "
        f"{client_cpu / sim_wall:.2f} of a core (they share this 2-vCPU machine)"
    )
    print(
        f"simulation ran {sim_s:.1f} s in {sim_wall:.1f} s: {sim_s / sim_wall:.2f}x "
        f"real time (asked {args.speed:g}x)"
    )
    if ticks1:
        print(f"runtime ticks over the posting: {tick_summary(ticks0, ticks1)}")
    missing = [i for i in ids if stored[i] != 1]
    print(
        f"posted {len(ids)} of {args.tasks} in {wall:.1f} s "
        f"({len(ids) / wall:.0f}/s; target {args.rate:.0f}/s); errors {dict(errors)}"
    )
    print(
        f"POST latency p50 {1000 * lat[len(lat) // 2]:.1f} ms, "
        f"p99 {1000 * lat[int(0.99 * (len(lat) - 1))]:.1f} ms, "
        f"max {1000 * lat[-1]:.1f} ms, mean {1000 * statistics.fmean(lat):.1f} ms"
    )
    print(
        "POST latency as the server timed it (arrival to last byte sent): p99 "
        + server_p99(hist0, hist1)
    )
    made, writes = (b - a for a, b in zip(writes0, writes1, strict=True))
    if writes:
        print(
            f"tasks stored per transaction: {made / writes:.2f} "
            f"({made:.0f} tasks in {writes:.0f} transactions)"
        )
    print(
        f"stored {sum(stored.values())} tasks, {len(stored)} distinct; 201s not "
        f"stored exactly once: {len(missing)}; by status {dict(statuses)}"
    )
    print(
        f"RSS: first sample {samples[0]:.1f} MiB, last {samples[-1]:.1f} MiB, "
        f"max {max(samples):.1f} MiB, after the listing {rss_end:.1f} MiB"
    )
    print(
        f"events kept {n} (retention {args.retention}) of {top} written: "
        f"{'pruned' if top > n else 'none pruned yet'}"
    )
    return 0 if not missing and len(ids) == args.tasks else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""API benchmark: POST /v1/tasks throughput and latency on SQLite, beside a bare
FastAPI endpoint on the same server (the ceiling), and urgent-task assignment time.

The server (``dispatcher``'s app under uvicorn on loopback, the simulation running at
real time) is one process; the load comes from this one, with ``--clients`` threads
each holding a keep-alive connection.

    python bench/api.py [--requests N] [--clients C]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import httpx

KEY = "bench-key-0123456789abcdef"
BODY = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}

SERVER = textwrap.dedent(
    """
    import sys
    import uvicorn
    from fastapi import Response
    from app.api import create_app
    from app.schemas import TaskIn
    from app.settings import Settings

    settings = Settings(database_url=sys.argv[1], api_key=sys.argv[2], dashboard=False)
    app = create_app(settings)

    @app.post("/bench/bare", status_code=201)
    async def bare(body: TaskIn) -> dict:
        return {"ok": True}

    uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[3]), log_level="warning")
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _load(
    url: str, n: int, clients: int, headers: dict[str, str]
) -> tuple[float, list[float], int]:
    """``n`` POSTs from ``clients`` threads; (seconds, latencies, non-201 count)."""
    per = [n // clients + (1 if k < n % clients else 0) for k in range(clients)]
    lat: list[list[float]] = [[] for _ in range(clients)]
    bad = [0] * clients
    start = threading.Barrier(clients + 1)

    def worker(k: int) -> None:
        with httpx.Client(headers=headers, timeout=30) as c:
            start.wait()
            for _ in range(per[k]):
                t0 = time.perf_counter()
                r = c.post(url, json=BODY)
                lat[k].append(time.perf_counter() - t0)
                if r.status_code != 201:
                    bad[k] += 1

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    return time.perf_counter() - t0, [x for xs in lat for x in xs], sum(bad)


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def _report(name: str, secs: float, lat: list[float], bad: int) -> float:
    rate = len(lat) / secs
    print(
        f"{name}: {len(lat)} requests in {secs:.2f} s = {rate:.0f}/s; latency p50 "
        f"{statistics.median(lat) * 1e3:.1f} ms, p99 {_pct(lat, 0.99) * 1e3:.1f} ms; "
        f"non-201: {bad}"
    )
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=3000)
    parser.add_argument("--clients", type=int, default=8)
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        db = f"sqlite:///{Path(tmp) / 'bench.db'}"
        env = {**os.environ, "PYTHONPATH": str(root)}
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, db, KEY, str(port)], env=env, cwd=tmp
        )
        base = f"http://127.0.0.1:{port}"
        headers = {"Authorization": f"Bearer {KEY}"}
        try:
            for _ in range(100):
                try:
                    if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.2)
            _load(f"{base}/bench/bare", 200, args.clients, headers)  # warm up
            ceiling = _report(
                "bare FastAPI endpoint (ceiling)",
                *_load(f"{base}/bench/bare", args.requests, args.clients, headers),
            )
            rate = _report(
                "POST /v1/tasks (SQLite)",
                *_load(f"{base}/v1/tasks", args.requests, args.clients, headers),
            )
            verdict = "ok" if rate >= 500 else "MISSED"
            print(
                f"  ratio to the ceiling: {rate / ceiling:.2f}; "
                f"target >= 500 tasks/s: {verdict}"
            )
            ticks = []
            with httpx.Client(headers=headers, timeout=10) as c:
                for _ in range(20):
                    tid = c.post(
                        f"{base}/v1/tasks", json={**BODY, "priority": 95}
                    ).json()["id"]
                    for _ in range(100):
                        evs = c.get(f"{base}/v1/tasks/{tid}/events").json()
                        kinds = {e["kind"]: e for e in evs}
                        if "assigned" in kinds:
                            break
                        time.sleep(0.01)
                    if "created" in kinds and "assigned" in kinds:
                        ticks.append(
                            round(
                                (
                                    kinds["assigned"]["sim_time"]
                                    - kinds["created"]["sim_time"]
                                )
                                / 0.05
                            )
                        )
            print(
                f"urgent task, POST to assigned: {ticks.count(0)} of {len(ticks)} "
                f"in the same tick, worst {max(ticks) if ticks else '-'} ticks "
                "(target: within one)"
            )
        finally:
            proc.terminate()
            proc.wait(10)


if __name__ == "__main__":
    main()

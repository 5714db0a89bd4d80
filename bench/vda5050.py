"""50 VDA 5050 vehicles through a real broker: what they cost the service.

It starts a mosquitto of its own, a ``dispatcher serve`` whose scenario has
``--vehicles`` robots driven over VDA 5050 (2.1.0) and none simulated, and measures
the server process's CPU (``/proc``, every thread) in two windows of the same
length: first with no vehicle connected (the service ticking its offline
robots), then with ``--vehicles`` of our ``dispatcher agv`` vehicles (the same
:class:`app.agv.SimulatedAgv`, all stepped by one thread of this process) online
and working: whenever some vehicle stands idle, an urgent task is posted between
two named places. The difference is what the vehicles cost the service.

Printed: state messages the service took per second (its own counter), CPU
in cores for both windows and per vehicle, the time from a task's start to its
order on the broker (the service's histogram, interpolated as Prometheus'
``histogram_quantile`` does), and from the POST of an urgent task to its first
order message seen by a subscriber of this process (p50 / p99), tasks done.
Goals (issue 23): under 0.2 of a core for 50 vehicles at about 1 state per
second each, and start-to-order p99 under 100 ms.

    python bench/vda5050.py [--vehicles 50] [--seconds 60] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import paho.mqtt.client as mqtt

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from chaos import AUTH, Server  # noqa: E402

from app.agv import AgvParams, SimulatedAgv  # noqa: E402
from app.settings import MqttEndpoint  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, every thread."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def scenario(n: int) -> dict[str, Any]:
    """An open floor with ``n`` vehicles in rows, docks along the bottom and
    stations along the top."""
    cols = 10
    robots = []
    for i in range(n):
        x, y = 4.0 + 3.0 * (i % cols), 8.0 + 3.0 * (i // cols)
        robots.append(
            {
                "id": f"v{i}",
                "pose": [x, y, 0.0],
                "driver": {
                    "kind": "vda5050",
                    "manufacturer": "bench",
                    "serial_number": f"v{i}",
                },
            }
        )
    height = 8.0 + 3.0 * ((n - 1) // cols + 1) + 8.0
    places = [
        {"name": f"dock-{k}", "kind": "dock", "x": 3.0 + 3.0 * k, "y": 3.0}
        for k in range(10)
    ] + [
        {"name": f"station-{k}", "kind": "station", "x": 3.0 + 3.0 * k, "y": height - 3}
        for k in range(10)
    ]
    return {
        "name": "vda-bench",
        "map": {"width": 36.0, "height": height, "resolution": 0.5},
        "robots": robots,
        "locations": places,
    }


def quantile(q: float, buckets: list[tuple[float, float]]) -> float | None:
    """Prometheus' histogram_quantile over cumulative ``(le, count)`` buckets."""
    total = buckets[-1][1]
    if total == 0:
        return None
    rank = q * total
    prev_le, prev_n = 0.0, 0.0
    for le, n in buckets:
        if n >= rank:
            if le == float("inf"):
                return prev_le
            return prev_le + (le - prev_le) * (rank - prev_n) / max(n - prev_n, 1e-9)
        prev_le, prev_n = le, n
    return None


def metrics(base: str) -> tuple[float, list[tuple[float, float]]]:
    """State messages taken so far, and the order latency histogram's buckets."""
    states = 0.0
    buckets = []
    for line in httpx.get(f"{base}/metrics", timeout=5).text.splitlines():
        if line.startswith('dispatcher_vda5050_messages_total{subtopic="state"}'):
            states = float(line.split()[-1])
        elif line.startswith("dispatcher_vda5050_order_latency_seconds_bucket"):
            le = line.split('le="')[1].split('"')[0]
            buckets.append((float(le), float(line.split()[-1])))
    return states, buckets


class Fleet:
    """The vehicles, stepped together at their control rate by one thread."""

    def __init__(self, agvs: list[SimulatedAgv]) -> None:
        self.agvs = agvs
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        dt = self.agvs[0].params.dt
        t0 = time.monotonic()
        next_at = t0
        while not self._stop.is_set():
            now = time.monotonic() - t0
            for a in self.agvs:
                a.now = now
                a.step()
            next_at += dt
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def start(self) -> None:
        for a in self.agvs:
            a.link.start()
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)
        for a in self.agvs:
            a.link.stop()

    def idle(self) -> list[SimulatedAgv]:
        return [
            a
            for a in self.agvs
            if a.order is None or (not a.order.nodes and not a._busy(a.order))
        ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0, help="each window")
    ap.add_argument("--state-period", type=float, default=1.0)
    ap.add_argument(
        "--per-step",
        type=int,
        default=2,
        help="tasks posted at most every 0.25 s (a WMS's steady flow, not one "
        "burst for every vehicle at once)",
    )
    ap.add_argument(
        "--assign",
        action="store_true",
        help="post each task for one idle vehicle (assign_to): POST to order is "
        "then the dispatch latency alone, with no wait for a vehicle",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    tmp = Path(tempfile.mkdtemp(prefix="vda-bench-"))
    port = _port()
    conf = tmp / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
    broker = subprocess.Popen([exe, "-c", str(conf)], stderr=subprocess.DEVNULL)
    scen = tmp / "site.json"
    scen.write_text(json.dumps(scenario(args.vehicles)))
    server = Server(
        f"sqlite:///{tmp / 'bench.db'}",
        1.0,
        tmp / "serve.log",
        {
            "DISPATCHER_SCENARIO": str(scen),
            "DISPATCHER_MQTT_URL": f"mqtt://127.0.0.1:{port}",
            "DISPATCHER_ACCESS_LOG": "false",
        },
    )
    server.start()
    assert server.proc is not None
    pid = server.proc.pid
    http = httpx.Client(base_url=server.base, headers=AUTH, timeout=10)
    fleet: Fleet | None = None
    try:
        time.sleep(3.0)
        c0, w0 = cpu_s(pid), time.monotonic()
        time.sleep(args.seconds)
        idle_cores = (cpu_s(pid) - c0) / (time.monotonic() - w0)

        spec = scenario(args.vehicles)
        endpoint = MqttEndpoint("127.0.0.1", port, False, None, None)
        agvs = [
            SimulatedAgv(
                endpoint,
                r["driver"]["serial_number"],
                tuple(r["pose"]),
                "bench",
                "uagv",
                "vda-bench",
                "2.1.0",
                AgvParams(
                    speed_mps=1.5, action_s=0.5, state_period_s=args.state_period
                ),
            )
            for r in spec["robots"]
        ]
        seen: dict[str, float] = {}
        sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)

        def on_order(client: Any, userdata: Any, msg: Any) -> None:
            body = json.loads(msg.payload)
            if body.get("orderUpdateId") == 0:
                seen.setdefault(body["orderId"].split(".")[0], time.monotonic())

        sub.on_message = on_order
        sub.connect("127.0.0.1", port)
        sub.subscribe("uagv/v2/+/+/order")
        sub.loop_start()
        fleet = Fleet(agvs)
        fleet.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            robots = http.get("/v1/robots").json()
            if all(r["connection"] == "ONLINE" for r in robots):
                break
            time.sleep(0.5)
        else:
            raise RuntimeError("vehicles did not come online")
        docks = [p["name"] for p in spec["locations"] if p["kind"] == "dock"]
        stations = [p["name"] for p in spec["locations"] if p["kind"] == "station"]
        rng = random.Random(7)
        posted: dict[str, float] = {}
        states0, _ = metrics(server.base)
        c0, w0 = cpu_s(pid), time.monotonic()
        b0 = time.process_time()
        waiting: dict[str, str] = {}  # vehicle: the task posted for it
        while time.monotonic() - w0 < args.seconds:
            for serial, tid in list(waiting.items()):
                if tid in seen:
                    del waiting[serial]
            free = [a for a in fleet.idle() if a.headers.serial not in waiting]
            for agv in free[: args.per_step]:
                serial = agv.headers.serial
                t_post = time.monotonic()
                body = {
                    "pickup": {"location": rng.choice(docks)},
                    "dropoff": {"location": rng.choice(stations)},
                    "priority": 90,
                }
                if args.assign:
                    body["assign_to"] = [serial]
                r = http.post("/v1/tasks", json=body)
                if r.status_code != 201:
                    break
                tid = r.json()["id"]
                posted[tid] = t_post
                waiting[serial] = tid
            time.sleep(0.25)
        wall = time.monotonic() - w0
        busy_cores = (cpu_s(pid) - c0) / wall
        bench_cores = (time.process_time() - b0) / wall
        states1, buckets = metrics(server.base)
        page = http.get("/v1/tasks", params={"status": "completed", "limit": 500})
        done = len(page.json().get("items", []))
        lat = sorted(seen[t] - posted[t] for t in posted if t in seen)
        sub.loop_stop()
    finally:
        if fleet is not None:
            fleet.stop()
        server.stop()
        broker.terminate()
    n = args.vehicles
    rate = (states1 - states0) / wall
    extra = busy_cores - idle_cores

    def pct(q: float) -> float | None:
        if not lat:
            return None
        return 1e3 * lat[min(len(lat) - 1, round(q * (len(lat) - 1)))]

    p50 = quantile(0.5, buckets)
    p99 = quantile(0.99, buckets)
    out = {
        "vehicles": n,
        "window_s": round(wall, 1),
        "state_messages_per_s": round(rate, 1),
        "state_per_vehicle_per_s": round(rate / n, 2),
        "service_cores_no_vehicles": round(idle_cores, 3),
        "service_cores_with_vehicles": round(busy_cores, 3),
        "service_cores_for_vehicles": round(extra, 3),
        "service_ms_per_vehicle_per_s": round(1e3 * extra / n, 2),
        "bench_process_cores": round(bench_cores, 3),
        "start_to_order_ms_p50": None if p50 is None else round(1e3 * p50, 2),
        "start_to_order_ms_p99": None if p99 is None else round(1e3 * p99, 2),
        "orders": int(buckets[-1][1]) if buckets else 0,
        "post_to_order_ms_p50": None if pct(0.5) is None else round(pct(0.5), 1),
        "post_to_order_ms_p99": None if pct(0.99) is None else round(pct(0.99), 1),
        "post_to_order_median_ms": round(1e3 * statistics.median(lat), 1)
        if lat
        else None,
        "tasks_posted": len(posted),
        "tasks_completed": done,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:34s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

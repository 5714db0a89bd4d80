"""What the dashboard costs the service, measured as the service's own CPU time.

The service's runtime and dashboard run in this process (pinned to one CPU) on a
generated warehouse at real time, every robot given work. Over the same stretch of
simulated time it measures this process's CPU seconds per simulated second in three
modes: the dashboard off; on with no client; and on with a real client connected,
a websocket client in its own process on another CPU that takes every frame the
dashboard streams (what a browser is sent, without the browser's rendering, which
is not the service's cost). It prints the ratios (goal: connected / not at most
1.10) and the scene updates a second (goal: at least 10 at 200 robots).

    python bench/dashboard_cpu.py [--robots 50 200] [--seconds 30] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from dashboard import body, service_on  # noqa: E402

from app.dashboard import Dashboard  # noqa: E402
from sim import Scenario, TaskSpec, generate_scenario  # noqa: E402

CLIENT = r"""
import asyncio, sys, time, viser, websockets
async def main(url, seconds):
    n = size = 0
    async with websockets.connect(
        url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None
    ) as ws:
        print("connected", flush=True)
        end = time.monotonic() + seconds
        said = time.monotonic()
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except asyncio.TimeoutError:
                continue
            n += 1
            size += len(msg)
            if time.monotonic() - said > 0.5:  # the tally so far, for whoever stops it
                said = time.monotonic()
                print(f"{n} {size}", flush=True)
asyncio.run(main(sys.argv[1], float(sys.argv[2])))
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def workload(robots: int) -> tuple[Scenario, list[TaskSpec]]:
    """``robots`` robots on a generated layout and as many tasks as robots (a tenth
    of them team carries), all posted at the start."""
    sc = generate_scenario(
        robots,
        4 * robots,
        team_share=0.1,
        seed=3,
        cross_aisle_m=3.5,
        team_spacing_m=5.0,
        blocks=max(2, -(-robots // 125)),
    )
    return sc, list(sc.tasks[: robots * 4 // 5])


def run(robots: int, mode: str, seconds: float, client_cpus: set[int] | None) -> dict:
    """One run in ``mode`` (off, idle, client): CPU per simulated second, frames."""
    sc, tasks = workload(robots)
    with service_on(sc) as (runtime, service):
        dash = None
        client = None
        out: dict[str, Any] = {}
        try:
            if mode != "off":
                dash = Dashboard(runtime, service, sc, port=_port(), rate_hz=10.0)
                dash.start()
            if mode == "client":
                assert dash is not None
                client = subprocess.Popen(
                    [
                        sys.executable,
                        "-c",
                        CLIENT,
                        f"ws://127.0.0.1:{dash.port}",
                        str(seconds * 3 + 60),
                    ],
                    stdout=subprocess.PIPE,
                    text=True,
                    preexec_fn=(
                        (lambda: os.sched_setaffinity(0, client_cpus))
                        if client_cpus
                        else None
                    ),
                )
                assert client.stdout is not None
                assert client.stdout.readline().strip() == "connected"
            runtime.start()
            for t in tasks:
                service.submit(body(t))
            time.sleep(5.0)  # allocation of the first wave is over
            frames0 = dash.frames if dash else 0
            sim0 = runtime.snapshot.time
            cpu0 = time.process_time()
            wall0 = time.perf_counter()
            while runtime.snapshot.time - sim0 < seconds:
                time.sleep(0.2)
            cpu = time.process_time() - cpu0
            wall = time.perf_counter() - wall0
            sim = runtime.snapshot.time - sim0
            out = {
                "cpu_per_sim_s": cpu / sim,
                "rtf": sim / wall,
                "fps": ((dash.frames - frames0) / wall) if dash else 0.0,
                "frame_ms": 1000 * statistics.fmean(dash.frame_s)
                if dash and dash.frame_s
                else 0.0,
                "busy": sum(1 for r in runtime.snapshot.robots if r.task is not None),
            }
        finally:
            if client is not None:
                client.terminate()
                got, _ = client.communicate(timeout=10)
                parts = got.split()
                if len(parts) >= 2 and parts[-2].isdigit():
                    out["messages"] = int(parts[-2])
                    out["mib"] = int(parts[-1]) / 2**20
            if dash is not None:
                dash.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated s per run")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    client_cpus = None
    if len(cpus) >= 2:
        os.sched_setaffinity(0, {cpus[0]})
        client_cpus = set(cpus[1:])
        print(f"service on CPU {cpus[0]}, the client on CPUs {sorted(client_cpus)}")
    for n in args.robots:
        got: dict[str, list[dict]] = {"off": [], "idle": [], "client": []}
        for k in range(args.rounds):
            for mode in got:
                r = run(n, mode, args.seconds, client_cpus)
                got[mode].append(r)
                print(
                    f"{n} robots, round {k + 1}, dashboard {mode:6}: "
                    f"{r['cpu_per_sim_s']:.3f} CPU s per simulated s, RTF "
                    f"{r['rtf']:.2f}, {r['busy']} robots busy"
                    + (
                        f", {r['fps']:.1f} scene updates/s, frame "
                        f"{r['frame_ms']:.1f} ms"
                        if mode != "off"
                        else ""
                    )
                    + (
                        f", client got {r.get('messages', 0)} messages, "
                        f"{r.get('mib', 0.0):.1f} MiB"
                        if mode == "client"
                        else ""
                    ),
                    flush=True,
                )
        cpu = {
            m: statistics.fmean(r["cpu_per_sim_s"] for r in v) for m, v in got.items()
        }
        fps = statistics.fmean(r["fps"] for r in got["client"])
        print(
            f"== {n} robots: CPU per simulated s off {cpu['off']:.3f}, idle "
            f"{cpu['idle']:.3f}, client {cpu['client']:.3f}; connected / not "
            f"(dashboard on, no client) {cpu['client'] / cpu['idle']:.3f} (goal <= "
            f"1.10); connected / dashboard off {cpu['client'] / cpu['off']:.3f}; "
            f"{fps:.1f} scene updates/s with the client (goal >= 10 at 200 robots)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

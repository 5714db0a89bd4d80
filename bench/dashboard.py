"""What the dashboard costs the control loop.

A 50-robot warehouse runs in the service's runtime at real time with the same 40
tasks posted at the start (5 of them team carries). Each run measures the runtime's
tick time over the same stretch of simulated time in three modes, alternating: the
dashboard off; on, with headless Chromium connected and rendering it; and a control,
"frozen", where Chromium renders the page but the dashboard never updates it (what
the browser alone costs the machine). It prints tick times, the ratios on/off (goal:
under 1.10) and on/frozen, the dashboard's frame rate and what it drew.

    python bench/dashboard.py [--seconds 30] [--rounds 2] [--shared-cpus]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from allocation import DispatcherParams  # noqa: E402
from app.dashboard import Dashboard  # noqa: E402
from app.db import create_engine_for, write_lock  # noqa: E402
from app.migrate import upgrade  # noqa: E402
from app.runtime import Runtime  # noqa: E402
from app.schemas import TaskIn  # noqa: E402
from app.service import TaskService  # noqa: E402
from sim import Scenario, TaskSpec, generate_scenario  # noqa: E402
from tests.chromium import Chromium  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from chaos import spec_body  # noqa: E402

BROWSER_CPUS: set[int] | None = None
WIDTH, HEIGHT = 1400, 850
SETTLE_S = 8.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def workload() -> tuple[Scenario, list[TaskSpec]]:
    """50 robots; 6 team tasks (so that 5 run at once) and 34 single ones."""
    sc = generate_scenario(
        50, 200, team_share=0.1, seed=3, cross_aisle_m=3.5, team_spacing_m=5.0
    )
    teams = [t for t in sc.tasks if t.robots_required > 1][:6]
    singles = [t for t in sc.tasks if t.robots_required == 1][:34]
    return sc, teams + singles


def body(t: TaskSpec) -> TaskIn:
    return TaskIn.model_validate(spec_body(t))


@contextmanager
def service_on(sc: Scenario) -> Iterator[tuple[Runtime, TaskService]]:
    """The service's runtime (real time, 20 Hz, CNP) and task service on ``sc``,
    over a fresh SQLite file; stopped and closed on the way out."""
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        engine = create_engine_for(url)
        lock = write_lock(engine)
        runtime = Runtime(
            sc,
            engine,
            DispatcherParams(method="cnp", batch_period_s=2.0),
            control_rate_hz=20.0,
            speed=1.0,
            lock=lock,
        )
        try:
            yield runtime, TaskService(runtime, lock)
        finally:
            runtime.stop()
            engine.dispose()


class Frozen(Dashboard):
    """The control: the page is served and rendered, but never updated."""

    def frame(self) -> None:
        return None


def run(dashboard: bool, seconds: float, frozen: bool = False) -> dict[str, float]:
    """One run; tick-time figures and what the dashboard did."""
    sc, tasks = workload()
    with service_on(sc) as (runtime, service):
        dash = None
        browser = None
        teams_seen = 0
        try:
            if dashboard:
                kind = Frozen if frozen else Dashboard
                dash = kind(runtime, service, sc, port=_port(), rate_hz=10.0)
                dash.start()
                browser = Chromium(cpus=BROWSER_CPUS, width=WIDTH, height=HEIGHT)
                browser.start()
                page = browser.open(dash.url)
                page.wait_for_selector("canvas", timeout=30_000)
                page.wait_for_function(
                    "document.body.innerText.includes('Robots by state')",
                    timeout=30_000,
                )
                time.sleep(SETTLE_S)  # the page's start-up (bundle, shaders) is over
            runtime.start()
            for t in tasks:
                service.submit(body(t))
            start_tick = runtime.ticks
            frames0 = dash.frames if dash else 0
            t0 = time.perf_counter()
            while runtime.ticks - start_tick < seconds * 20:
                teams_seen = max(teams_seen, len(runtime.snapshot.teams))
                time.sleep(0.1)
            wall = time.perf_counter() - t0
            ticks = runtime.tick_s[-int(seconds * 20) :]
            frames = (dash.frames - frames0) if dash else 0
            frame_ms = (
                1000 * statistics.fmean(dash.frame_s) if dash and dash.frame_s else 0.0
            )
        finally:
            if browser is not None:
                browser.close()
            if dash is not None:
                dash.stop()
    ordered = sorted(ticks)
    return {
        "mean_ms": 1000 * statistics.fmean(ticks),
        "p50_ms": 1000 * ordered[len(ordered) // 2],
        "p95_ms": 1000 * ordered[int(0.95 * (len(ordered) - 1))],
        "fps": frames / wall,
        "frame_ms": frame_ms,
        "teams": teams_seen,
        "robots": len(runtime.snapshot.robots),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated s per run")
    ap.add_argument("--rounds", type=int, default=2, help="off/on pairs")
    ap.add_argument(
        "--shared-cpus",
        action="store_true",
        help="let Chromium share the service's CPUs (default: the service on CPU 0, "
        "the browser on the others, as an operator's browser runs on its own machine)",
    )
    args = ap.parse_args()
    global BROWSER_CPUS
    cpus = sorted(os.sched_getaffinity(0))
    if not args.shared_cpus and len(cpus) >= 2:
        os.sched_setaffinity(0, {cpus[0]})
        BROWSER_CPUS = set(cpus[1:])
        print(f"service on CPU {cpus[0]}, Chromium on CPUs {sorted(BROWSER_CPUS)}")
    else:
        print(f"service and Chromium share CPUs {cpus}")
    modes = {"off": (False, False), "on": (True, False), "frozen": (True, True)}
    results: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    for k in range(args.rounds):
        for mode, (on, frozen) in modes.items():
            r = run(on, args.seconds, frozen)
            results[mode].append(r)
            print(
                f"round {k + 1} dashboard {mode:6}: tick mean "
                f"{r['mean_ms']:.2f} ms, p50 {r['p50_ms']:.2f}, p95 {r['p95_ms']:.2f}"
                + (
                    f" | {r['fps']:.1f} frames/s, frame {r['frame_ms']:.2f} ms, "
                    f"{r['robots']:.0f} robots, up to {r['teams']:.0f} teams drawn"
                    if mode == "on"
                    else ""
                ),
                flush=True,
            )
    mean = {m: statistics.fmean(r["mean_ms"] for r in results[m]) for m in modes}
    p95 = {m: statistics.fmean(r["p95_ms"] for r in results[m]) for m in modes}
    print(
        f"tick mean: off {mean['off']:.2f} ms, on {mean['on']:.2f} ms, "
        f"frozen page {mean['frozen']:.2f} ms; p95 off {p95['off']:.2f}, "
        f"on {p95['on']:.2f}, frozen {p95['frozen']:.2f}"
    )
    print(
        f"on / off = {mean['on'] / mean['off']:.3f} (goal < 1.10); "
        f"on / frozen = {mean['on'] / mean['frozen']:.3f} (the dashboard's own "
        "share, with the browser's load on both sides)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""VDA 5050 end to end on a real broker: Debian's mosquitto, a real ``dispatcher
serve``, and vehicles in their own processes: vda-5050-lib's virtual AGV (2.0.0,
written by nobody here) and our ``dispatcher agv`` (2.1.0).

``.ci/run`` installs mosquitto and the npm package; elsewhere these tests skip
when either is missing (``DISPATCHER_REQUIRE_MQTT=1`` makes that a failure).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

HERE = Path(__file__).resolve().parent
KEY = "vda-test-key-0123456789"
AUTH = {"Authorization": f"Bearer {KEY}"}


def _need(what: str) -> None:
    if os.environ.get("DISPATCHER_REQUIRE_MQTT"):
        pytest.fail(f"{what} (CI promised it)")
    pytest.skip(what)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _mosquitto() -> str:
    exe = shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None
    )
    if exe is None:
        _need("no mosquitto (apt-get install mosquitto)")
    assert exe is not None
    return exe


def _node_modules() -> Path:
    path = Path(
        os.environ.get(
            "DISPATCHER_VDA5050_NODE_MODULES", HERE / "vda5050" / "node_modules"
        )
    )
    if shutil.which("node") is None or not (path / "vda-5050-lib").is_dir():
        _need(f"no node or no vda-5050-lib in {path} (npm install vda-5050-lib@1.4.0)")
    return path


class Broker:
    """A mosquitto of our own on a free port, started and stopped at will."""

    def __init__(self, tmp: Path, port: int | None = None) -> None:
        self.exe = _mosquitto()
        self.port = port or _free_port()
        self.conf = tmp / f"mosquitto-{self.port}.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\n")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> Broker:
        self.proc = subprocess.Popen(
            [self.exe, "-c", str(self.conf)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        _wait(lambda: _listening(self.port), 10, "mosquitto did not listen")
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(5)

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _wait(ok: Callable[[], Any], limit: float, why: str) -> Any:
    deadline = time.monotonic() + limit
    while True:
        got = ok()
        if got:
            return got
        assert time.monotonic() < deadline, why
        time.sleep(0.2)


SCENARIO = {
    "name": "vda-site",
    "map": {"width": 16.0, "height": 12.0, "resolution": 0.25},
    "robots": [
        {
            "id": f"agv-{i}",
            "pose": [2.0, y, 0.0],
            "driver": {
                "kind": "vda5050",
                "manufacturer": "acme",
                "serial_number": f"agv-{i}",
            },
        }
        for i, y in ((1, 2.0), (2, 5.0))
    ],
    "locations": [
        {"name": "dock-1", "kind": "dock", "x": 5.0, "y": 2.0},
        {"name": "dock-2", "kind": "dock", "x": 5.0, "y": 5.0},
        {"name": "station-1", "kind": "station", "x": 12.0, "y": 9.0},
        {"name": "station-2", "kind": "station", "x": 12.0, "y": 4.0},
    ],
}


class Site:
    """A serve process on the broker, and the vehicles' processes."""

    def __init__(self, tmp: Path, broker_url: str, version: str) -> None:
        scenario = tmp / "site.json"
        scenario.write_text(json.dumps(SCENARIO))
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tmp / "serve.log"
        self.serve = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "app.cli",
                "serve",
                "--scenario",
                str(scenario),
                "--no-dashboard",
                "--port",
                str(self.port),
                "--database",
                f"sqlite:///{tmp / 'site.db'}",
            ],
            env={
                **os.environ,
                "DISPATCHER_API_KEY": KEY,
                "DISPATCHER_MQTT_URL": broker_url,
                "DISPATCHER_VDA5050_VERSION": version,
                "DISPATCHER_BATCH_PERIOD_S": "1",
            },
            stdout=self.log.open("wb"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.vehicles: dict[str, subprocess.Popen[bytes]] = {}
        _wait(self._up, 60, "serve did not come up")

    def _up(self) -> bool:
        assert self.serve.poll() is None, self.log.read_text()
        try:
            return httpx.get(f"{self.base}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def get(self, path: str) -> Any:
        return httpx.get(f"{self.base}{path}", headers=AUTH, timeout=5).json()

    def post_task(self, pickup: str, dropoff: str) -> str:
        r = httpx.post(
            f"{self.base}/v1/tasks",
            json={
                "pickup": {"location": pickup},
                "dropoff": {"location": dropoff},
                "priority": 90,
            },
            headers=AUTH,
            timeout=5,
        )
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    def robots(self) -> dict[str, dict[str, Any]]:
        return {r["id"]: r for r in self.get("/v1/robots")}

    def task(self, tid: str) -> dict[str, Any]:
        return dict(self.get(f"/v1/tasks/{tid}"))

    def wait_done(self, tids: list[str], limit: float) -> list[dict[str, Any]]:
        def done() -> list[dict[str, Any]] | None:
            bodies = [self.task(t) for t in tids]
            if all(b["status"] == "completed" for b in bodies):
                return bodies
            bad = [b for b in bodies if b["status"] in ("failed", "canceled")]
            assert not bad, [(b["id"], b["reason"], b["robots"]) for b in bad]
            return None

        return list(
            _wait(done, limit, f"not completed: {[self.task(t) for t in tids]}")
        )

    def close(self) -> None:
        for p in self.vehicles.values():
            if p.poll() is None:
                p.terminate()
        os.killpg(self.serve.pid, signal.SIGTERM)
        self.serve.wait(15)
        for p in self.vehicles.values():
            p.wait(10)


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path).start()
    yield b
    b.stop()


def _npm_agv(
    broker: Broker, serial: str, x: float, y: float
) -> subprocess.Popen[bytes]:
    node_modules = _node_modules()
    return subprocess.Popen(
        [
            "node",
            str(HERE / "vda5050" / "virtual_agv.js"),
            broker.url,
            "uagv",
            "acme",
            serial,
            str(x),
            str(y),
            "0",
            SCENARIO["name"],
        ],
        env={**os.environ, "NODE_PATH": str(node_modules)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _our_agv(
    broker: Broker, serial: str, x: float, y: float
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "agv",
            "--serial",
            serial,
            "--manufacturer",
            "acme",
            "--pose",
            f"{x},{y},0",
            "--mqtt",
            broker.url,
            "--map-id",
            str(SCENARIO["name"]),
            "--vehicle-speed",
            "1.5",
            "--action-s",
            "0.5",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _run_fleet(site: Site, vehicles: dict[str, subprocess.Popen[bytes]]) -> None:
    """Both vehicles online, two tasks posted by place done, then a vehicle killed
    mid-task: its task done by the other."""
    site.vehicles = vehicles
    _wait(
        lambda: all(r["connection"] == "ONLINE" for r in site.robots().values()),
        30,
        f"vehicles not online: {site.robots()}",
    )
    done = site.wait_done(
        [site.post_task("dock-1", "station-1"), site.post_task("dock-2", "station-2")],
        120,
    )
    assert sorted(b["robots"][0] for b in done) == ["agv-1", "agv-2"]
    tid = site.post_task("dock-2", "station-1")
    body = _wait(
        lambda: (b := site.task(tid))["status"] == "in_progress" and b,
        30,
        "not started",
    )
    victim = body["robots"][0]
    vehicles[victim].send_signal(signal.SIGKILL)
    vehicles[victim].wait(5)
    (body,) = site.wait_done([tid], 120)
    assert body["robots"] != [victim], body
    robots = site.robots()
    assert robots[victim]["connection"] == "CONNECTIONBROKEN"
    assert robots[victim]["state"] == "offline"


@pytest.mark.slow
def test_two_virtual_agvs_of_vda_5050_lib(broker: Broker, tmp_path: Path) -> None:
    """Against vda-5050-lib's VirtualAgvAdapter (VDA 5050 2.0.0): tasks posted by
    place complete; a SIGKILL of one vehicle mid-task hands its task to the other."""
    _node_modules()
    site = Site(tmp_path, broker.url, "2.0.0")
    try:
        _run_fleet(
            site,
            {
                "agv-1": _npm_agv(broker, "agv-1", 2.0, 2.0),
                "agv-2": _npm_agv(broker, "agv-2", 2.0, 5.0),
            },
        )
    finally:
        site.close()


@pytest.mark.slow
def test_two_of_our_agvs_on_2_1_0(broker: Broker, tmp_path: Path) -> None:
    """The same with two ``dispatcher agv`` vehicles speaking 2.1.0."""
    site = Site(tmp_path, broker.url, "2.1.0")
    try:
        _run_fleet(
            site,
            {
                "agv-1": _our_agv(broker, "agv-1", 2.0, 2.0),
                "agv-2": _our_agv(broker, "agv-2", 2.0, 5.0),
            },
        )
    finally:
        site.close()


def _broker_up(site: Site) -> bool:
    text = httpx.get(f"{site.base}/metrics", timeout=5).text
    return "dispatcher_vda5050_broker_connected 1.0" in text


@pytest.mark.slow
def test_the_service_runs_with_the_broker_down_and_reconnects(tmp_path: Path) -> None:
    """Broker down at start: the service answers and its vehicles show offline;
    once the broker is up the link reconnects and a vehicle comes online; the
    broker lost again, the link says so and comes back again."""
    broker = Broker(tmp_path)
    site = Site(tmp_path, broker.url, "2.1.0")
    try:
        robots = site.robots()
        assert {r["connection"] for r in robots.values()} == {"OFFLINE"}
        assert {r["state"] for r in robots.values()} == {"offline"}
        assert not _broker_up(site)
        broker.start()
        _wait(lambda: _broker_up(site), 40, "no reconnect after the broker came up")
        site.vehicles = {"agv-1": _our_agv(broker, "agv-1", 2.0, 2.0)}
        _wait(
            lambda: site.robots()["agv-1"]["connection"] == "ONLINE",
            20,
            "agv-1 not online",
        )
        broker.stop()
        _wait(lambda: not _broker_up(site), 20, "the lost broker not seen")
        assert site.robots()["agv-1"]["state"] == "offline"
        broker.start()
        _wait(lambda: _broker_up(site), 40, "no reconnect the second time")
        _wait(
            lambda: site.robots()["agv-1"]["state"] == "idle",
            20,
            "agv-1 not back after the broker came back",
        )
    finally:
        site.close()
        broker.stop()

"""``dispatcher allocate``: JSON on stdout, clear errors and exit 2 on bad scenarios."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

import scenarios
from app.cli import main


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("method", ["cnp", "tabu", "auto"])
def test_allocate_json(capsys: pytest.CaptureFixture[str], method: str) -> None:
    """The JSON has the keys of scenario-format.md and a plan covering every task."""
    code, out, _ = _run(
        capsys,
        "allocate",
        "warehouse-demo",
        "--method",
        method,
        "--objective",
        "travel",
        "--json",
        "--time-budget",
        "0.3",
    )
    assert code == 0
    doc = json.loads(out)
    for key in (
        "scenario",
        "method",
        "objective",
        "robots",
        "tasks",
        "objective_s",
        "cnp_objective_s",
        "objectives",
        "compute_s",
        "plan",
    ):
        assert key in doc
    assert doc["scenario"] == "warehouse-demo" and doc["objective"] == "travel"
    assert set(doc["objectives"]) == {
        "travel_s",
        "completion_s",
        "makespan_s",
        "lateness_s",
    }
    assert doc["objective_s"] == doc["objectives"]["travel_s"]
    assert doc["objective_s"] <= doc["cnp_objective_s"]
    held = [t for queue in doc["plan"].values() for t in queue]
    sc = json.loads(scenarios.path("warehouse-demo").read_text())
    for task in sc["tasks"]:
        assert held.count(task["id"]) == task.get("robots_required", 1)


def test_allocate_text_output(capsys: pytest.CaptureFixture[str]) -> None:
    """Without --json a short human summary is printed."""
    code, out, _ = _run(capsys, "allocate", "thesis-sim1", "--method", "cnp")
    assert code == 0 and "thesis-sim1" in out and "r0: carry" in out


def _write(tmp_path: Path, doc: dict[str, Any]) -> str:
    f = tmp_path / "s.json"
    f.write_text(json.dumps(doc))
    return str(f)


def _demo() -> dict[str, Any]:
    return copy.deepcopy(json.loads(scenarios.path("warehouse-demo").read_text()))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        # a pickup inside the first rack
        (
            lambda d: d["tasks"][3].update(pickup=[10.0, 14.5]),
            "task t3 pickup (10, 14.5) is inside rack 0",
        ),
        # a dropoff off the map
        (
            lambda d: d["tasks"][0].update(dropoff=[99.0, 2.0]),
            "task t0 dropoff (99, 2) is off the map",
        ),
        # a team larger than the fleet
        (
            lambda d: d["tasks"][5].update(robots_required=11),
            "task 'team5': needs 11 robots but the fleet has 10",
        ),
        # a robot parked in a rack
        (lambda d: d["robots"][2].update(pose=[6.0, 14.5, 0.0]), "robot r2 pose"),
        # a malformed field
        (lambda d: d["tasks"][1].update(priority="high"), "tasks[1].priority"),
    ],
)
def test_bad_scenarios_exit_2_naming_what_is_wrong(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, edit: Any, message: str
) -> None:
    """Each bad scenario prints one error line naming the task or field, exit 2."""
    doc = _demo()
    edit(doc)
    code, out, err = _run(capsys, "allocate", _write(tmp_path, doc), "--json")
    assert code == 2 and out == ""
    assert message in err and "Traceback" not in err


def test_unreachable_pickup(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A pickup in a region no robot can reach is refused, naming the task."""
    doc = _demo()
    doc["map"]["racks"].append([0.0, 0.0, 60.0, 1.6])  # nothing: keep free border
    doc["map"]["racks"].append([40.0, 3.0, 41.0, 12.0])
    doc["map"]["racks"].append([40.0, 3.0, 60.0, 4.0])
    doc["map"]["racks"].append([40.0, 11.0, 60.0, 12.0])
    doc["tasks"][0]["pickup"] = [50.0, 7.5]
    doc["locations"] = []  # the new wall would block dock-1 first: not this test's
    code, _, err = _run(capsys, "allocate", _write(tmp_path, doc))
    assert (
        code == 2 and "task t0 pickup (50, 7.5) cannot be reached by any robot" in err
    )


def test_unknown_scenario_name(capsys: pytest.CaptureFixture[str]) -> None:
    """A name that is neither a file nor a shipped scenario lists the shipped ones."""
    code, _, err = _run(capsys, "allocate", "no-such-place")
    assert code == 2 and "warehouse-demo" in err


def test_bad_option_values(capsys: pytest.CaptureFixture[str]) -> None:
    """argparse refuses a negative budget or an unknown method, exit 2."""
    with pytest.raises(SystemExit) as info:
        main(["allocate", "warehouse-demo", "--time-budget", "-1"])
    assert info.value.code == 2
    with pytest.raises(SystemExit):
        main(["allocate", "warehouse-demo", "--method", "genetic"])
    assert "invalid choice" in capsys.readouterr().err


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_at_speed_50_starts_and_serves(tmp_path: Path) -> None:
    """Speeds past the dashboard's old slider top start (the dashboard included),
    answer, and run the simulation that much faster than real time."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import httpx

    port, dash = _free_port(), _free_port()
    key = "serve-test-key-0123456789"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--speed",
            "50",
            "--port",
            str(port),
            "--dashboard-port",
            str(dash),
            "--database",
            f"sqlite:///{tmp_path / 'fast.db'}",
        ],
        env={**os.environ, "DISPATCHER_API_KEY": key},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()  # type: ignore[union-attr]
            assert time.monotonic() < deadline, "serve did not come up"
            try:
                first = httpx.get(f"{base}/healthz", timeout=1).json()
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        t0 = time.monotonic()
        r = httpx.post(
            f"{base}/v1/tasks",
            json={"pickup": {"location": "dock-2"}, "dropoff": {"x": 22.43, "y": 13.1}},
            headers={"Authorization": f"Bearer {key}"},
        )
        assert r.status_code == 201, r.text
        time.sleep(2.0)
        later = httpx.get(f"{base}/healthz", timeout=5).json()
        wall = time.monotonic() - t0
        # past real time, with room for a loaded machine (speed 50 asks for 1,000
        # ticks a second; a busy core gives fewer)
        assert later["sim_time_s"] - first["sim_time_s"] > 2 * wall
        assert httpx.get(f"http://127.0.0.1:{dash}/", timeout=5).status_code == 200
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--speed", "5000"], "speed: at most 1000"),  # faster than it can tick
        (["--port", "8000", "--dashboard-port", "8000"], "the API's port too"),
        (["--database", "mysql://x/y"], "'mysql' is not a supported database"),
        (["--scenario", "no-such.json"], "cannot read file"),
        (["--host", "192.0.2.1"], "cannot listen on 192.0.2.1"),  # not ours
    ],
)
def test_serve_refuses_what_it_cannot_run(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, argv: list[str], words: str
) -> None:
    """Exit 2 and one line saying why, before a database file is even made."""
    db = tmp_path / "never.db"
    base = ["serve", "--database", f"sqlite:///{db}"]
    code, _, err = _run(capsys, *base, *argv)
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not db.exists()


@pytest.mark.parametrize(
    ("env", "words"),
    [
        ({"DISPATCHER_QUEUE_MOVE_GAIN": "1.5"}, "queue_move_gain: must be at least 0"),
        ({"DISPATCHER_LEASE_RENEW_S": "9"}, "lease_renew_s: 9 must be above 0 and"),
        ({"DISPATCHER_LEASE_TTL_S": "-1"}, "lease_ttl_s"),
    ],
)
def test_serve_refuses_bad_settings_naming_them(
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    env: dict[str, str],
    words: str,
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    db = tmp_path / "never.db"
    code, _, err = _run(capsys, "serve", "--database", f"sqlite:///{db}")
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not db.exists()


def test_serve_refuses_a_busy_port(capsys: pytest.CaptureFixture[str]) -> None:
    """A port something else listens on is refused up front."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        code, _, err = _run(capsys, "serve", "--no-dashboard", "--port", str(busy))
    assert code == 2 and f"--port {busy}: cannot listen" in err


def test_simulate_takes_the_deadline_switches() -> None:
    """``--objective`` and ``--replan-queued`` default to ``auto``; the bare flag
    still turns replanning on, and a wrong value is refused."""
    from app.cli import _parser

    args = _parser().parse_args(["simulate", "warehouse-demo"])
    assert (args.objective, args.replan_queued) == ("auto", "auto")
    args = _parser().parse_args(["simulate", "warehouse-demo", "--replan-queued"])
    assert args.replan_queued == "on"
    args = _parser().parse_args(["simulate", "x", "--replan-queued", "off"])
    assert args.replan_queued == "off"
    with pytest.raises(SystemExit):
        _parser().parse_args(["simulate", "x", "--replan-queued", "sometimes"])


def test_agv_refuses_a_bad_serial_pose_or_broker_naming_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """dispatcher agv: a serial that is no topic level, a pose that is not three
    numbers, a broker URL that is not mqtt://: one line each, exit 2."""
    assert main(["agv", "--serial", "a/b", "--pose", "1,2,0"]) == 2
    assert "--serial" in capsys.readouterr().err
    assert main(["agv", "--serial", "a1", "--pose", "1,2,0", "--mqtt", "http://x"]) == 2
    assert "--mqtt" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["agv", "--serial", "a1", "--pose", "1,2"])
    assert info.value.code == 2
    assert "x,y,theta" in capsys.readouterr().err

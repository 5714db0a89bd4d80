"""Whole runs: the dispatcher and the executor together, faults from scenario events."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import scenarios
from allocation import DispatcherParams
from app.cli import main
from app.simulation import Simulation
from sim import Noise, generate_scenario, load_scenario, parse_scenario
from sim.executor import ExecutorParams

_MOVING_KEYS = ("wall_time_s", "real_time_factor", "controller", "time_share")


def _floor(
    robots: list[tuple[str, list[float]]],
    tasks: list[dict[str, Any]],
    events: list[dict[str, Any]] | None = None,
) -> Any:
    return parse_scenario(
        {
            "name": "floor",
            "map": {"width": 30.0, "height": 20.0, "resolution": 0.25, "racks": []},
            "robots": [{"id": rid, "pose": pose} for rid, pose in robots],
            "tasks": tasks,
            "events": events or [],
        }
    )


def _no_collisions(metrics: dict[str, Any]) -> bool:
    return sum(metrics["collisions"].values()) == 0


@pytest.fixture(scope="module")
def demo() -> Simulation:
    """warehouse-demo run once to the end (30 tasks, 10 robots, 5 teams)."""
    sim = Simulation(load_scenario(scenarios.path("warehouse-demo")))
    sim.run(1500)
    return sim


def test_warehouse_demo_completes_every_task_without_collisions(
    demo: Simulation,
) -> None:
    m = demo.metrics(1.0)
    assert m["tasks_completed"] == m["tasks_total"] == 30
    assert _no_collisions(m)
    assert m["deadlocks"]["detected"] == m["deadlocks"]["resolved"]
    teams = {f["task"]: f for f in m["formation"]}
    assert len(teams) == 5
    for f in teams.values():
        assert f["completed"]
        assert f["carry_max_interdistance_error_m"] < 0.005
    assert m["estimates"]["tasks"] == 30
    assert m["allocation"]["decisions"] >= 1


@pytest.mark.parametrize("name", ["thesis-sim1", "thesis-sim2"])
def test_thesis_scenarios_hold_the_formation(name: str) -> None:
    """The carries of Figs. 2.19-2.23, with margin over the thesis' 7.5 / 18 mm."""
    sim = Simulation(load_scenario(scenarios.path(name)))
    m = sim.run(300).metrics
    assert m["tasks_completed"] == 1
    assert _no_collisions(m)
    (f,) = m["formation"]
    assert f["carry_max_interdistance_error_m"] < 0.003
    assert f["final_heading_error_rad"] < 0.01
    assert f["s1_converged_s"] < 10.0


def test_same_seed_same_metrics() -> None:
    """Noise is seeded: two runs with one seed agree on everything but wall time."""

    def run(seed: int) -> dict[str, Any]:
        sim = Simulation(
            load_scenario(scenarios.path("thesis-sim1")),
            seed=seed,
            noise=Noise(0.01, 0.05),
        )
        m = sim.run(120).metrics
        m["allocation"].pop("compute_s")  # a wall-clock figure
        return {k: v for k, v in m.items() if k not in _MOVING_KEYS}

    a, b, c = run(3), run(3), run(4)
    assert a == b
    assert a != c


def test_noise_keeps_the_carry_within_centimetres() -> None:
    sim = Simulation(
        load_scenario(scenarios.path("thesis-sim1")), seed=1, noise=Noise(0.01, 0.05)
    )
    m = sim.run(300).metrics
    assert m["tasks_completed"] == 1
    assert m["formation"][0]["carry_max_interdistance_error_m"] < 0.03


def test_robot_offline_on_the_way_hands_its_task_to_another() -> None:
    sc = _floor(
        [("near", [2.0, 2.0, 0.0]), ("far", [2.0, 16.0, 0.0])],
        [{"id": "t", "pickup": [20.0, 3.0], "dropoff": [20.0, 15.0]}],
        [{"time": 4.0, "robot": "near", "type": "offline"}],
    )
    sim = Simulation(sc)
    res = sim.run(300)
    rec = res.tasks["t"]
    assert rec.status == "completed"
    assert rec.robots == ("far",)
    assert rec.attempts == 2
    assert _no_collisions(res.metrics)


def test_a_team_task_no_online_fleet_can_serve_fails_saying_why() -> None:
    """With a robot gone for good, a three-robot task posted later fails at
    once with the reason; a single task still completes; with the robot due back
    the team task waits instead."""
    robots = [("a", [2.0, 2.0, 0.0]), ("b", [6.0, 2.0, 0.0]), ("c", [10.0, 2.0, 0.0])]
    tasks = [
        {
            "id": "team",
            "pickup": [15.0, 10.0],
            "dropoff": [25.0, 10.0],
            "robots_required": 3,
            "release_time": 3.0,
        },
        {
            "id": "one",
            "pickup": [5.0, 8.0],
            "dropoff": [8.0, 12.0],
            "release_time": 3.0,
        },
    ]
    gone = [{"time": 1.0, "robot": "c", "type": "offline"}]
    res = Simulation(_floor(robots, tasks, gone)).run(200)
    team = res.tasks["team"]
    assert team.status == "failed"
    assert team.reason == "needs 3 robots but only 2 are online and none is due back"
    assert res.tasks["one"].status == "completed"
    back = [*gone, {"time": 60.0, "robot": "c", "type": "online"}]
    sim = Simulation(_floor(robots, tasks, back))
    while sim.time < 30.0:
        sim.tick()
    assert sim.records["team"].status == "queued"


def test_queued_work_is_not_shuffled_between_robots_for_nothing() -> None:
    """Tasks arrive one by one while two robots work; each batch searches the
    queued work again with the new task. A queued task moves to another robot
    only if that saves more than ``queue_move_gain`` of the objective over
    keeping it where it was: with Tabu's ties, 10 tasks were assigned 18 times."""
    sc = _floor(
        [("a", [2.0, 2.0, 0.0]), ("b", [2.0, 16.0, 0.0])],
        [
            {
                "id": f"t{k}",
                "pickup": [20.0 + (k % 3), 3.0 + k],
                "dropoff": [5.0, 15.0 - (k % 4)],
                "release_time": 2.0 * k,
            }
            for k in range(10)
        ],
    )
    params = DispatcherParams(batch_period_s=1.0, replan_queued=True, method="tabu")
    sim = Simulation(sc, dispatcher=params)
    assigned: list[str] = []
    sim.listener = lambda rec, kind, detail: (
        assigned.append(rec.id) if kind == "assigned" else None
    )
    res = sim.run(600)
    assert all(r.status == "completed" for r in res.tasks.values())
    assert len(assigned) <= 12, sorted(assigned)


def test_robot_offline_with_the_load_on_it_fails_the_task_with_a_reason() -> None:
    sc = _floor(
        [("a", [2.0, 2.0, 0.0]), ("b", [2.0, 16.0, 0.0])],
        [{"id": "t", "pickup": [4.0, 2.0], "dropoff": [27.0, 2.0]}],
        [{"time": 15.0, "robot": "a", "type": "offline"}],
    )
    res = Simulation(sc).run(300)
    rec = res.tasks["t"]
    assert rec.status == "failed"
    assert "went offline while carrying" in rec.reason
    assert res.metrics["failures"] == {"t": rec.reason}


def test_team_member_offline_mid_carry_team_re_formed_with_another_robot() -> None:
    """The team stops, sets the load down, and a new team (with the spare robot)
    picks it up where it lies and finishes the carry."""
    sc = _floor(
        [
            ("a", [3.0, 8.0, 0.0]),
            ("b", [3.0, 11.0, 0.5]),
            ("c", [5.5, 9.5, -0.5]),
            ("spare", [3.0, 17.0, 0.0]),
        ],
        [
            {
                "id": "load",
                "pickup": [4.0, 9.5],
                "dropoff": [26.0, 9.5],
                "robots_required": 3,
            }
        ],
        [{"time": 25.0, "robot": "b", "type": "offline"}],
    )
    sim = Simulation(sc)
    res = sim.run(600)
    rec = res.tasks["load"]
    assert rec.status == "completed", rec
    assert rec.attempts == 2
    assert "b" not in rec.robots and "spare" in rec.robots
    phases = [p for _, p in rec.phases]
    assert phases.count("carrying") == 2
    # the second pickup is where the first team set the load down, on the way
    moved = sim.dispatcher.task("load").pickup
    assert 6.0 < moved[0] < 26.0
    released = [e for e in sim.log if e.kind == "released"]
    assert len(released) == 1 and released[0].time == pytest.approx(25.0, abs=0.06)
    assert _no_collisions(res.metrics)


def test_team_that_can_never_be_staffed_fails_with_a_reason() -> None:
    sc = _floor(
        [("a", [3.0, 8.0, 0.0]), ("b", [3.0, 12.0, 0.0])],
        [
            {
                "id": "pair",
                "pickup": [10.0, 10.0],
                "dropoff": [20.0, 10.0],
                "robots_required": 2,
                "release_time": 1.0,
            }
        ],
        [{"time": 0.0, "robot": "b", "type": "offline"}],
    )
    res = Simulation(sc).run(100)
    rec = res.tasks["pair"]
    assert rec.status == "failed"
    assert "needs 2 robots but only 1" in rec.reason


def test_team_waits_for_a_robot_due_back_online() -> None:
    sc = _floor(
        [("a", [3.0, 8.0, 0.0]), ("b", [3.0, 12.0, 0.0])],
        [
            {
                "id": "pair",
                "pickup": [10.0, 10.0],
                "dropoff": [20.0, 10.0],
                "robots_required": 2,
            }
        ],
        [
            {"time": 0.0, "robot": "b", "type": "offline"},
            {"time": 20.0, "robot": "b", "type": "online"},
        ],
    )
    res = Simulation(sc).run(300)
    rec = res.tasks["pair"]
    assert rec.status == "completed"
    assert rec.started_at is not None and rec.started_at >= 20.0


def test_time_limit_leaves_tasks_unfinished_not_lost() -> None:
    res = Simulation(load_scenario(scenarios.path("warehouse-demo"))).run(30)
    m = res.metrics
    assert m["sim_time_s"] == pytest.approx(30.0, abs=0.06)
    assert m["tasks_completed"] + m["tasks_failed"] + m["tasks_unfinished"] == 30
    assert m["tasks_unfinished"] > 0
    assert all(
        r.status in ("completed", "failed", "unfinished") for r in res.tasks.values()
    )


def test_cli_simulate_json_and_trace(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    trace = tmp_path / "run.csv"
    code = main(["simulate", "thesis-sim1", "--json", "--trace", str(trace)])
    out, _ = capsys.readouterr()
    assert code == 0
    doc = json.loads(out)
    for key in (
        "scenario",
        "tasks_total",
        "tasks_completed",
        "tasks_failed",
        "makespan_s",
        "sum_travel_s",
        "allocation",
        "collisions",
        "formation",
        "controller",
        "sim_time_s",
        "wall_time_s",
    ):
        assert key in doc
    assert doc["tasks_completed"] == 1
    lines = trace.read_text().splitlines()
    assert lines[0] == "time,robot,x,y,theta,v,omega,stage,task"
    assert len(lines) - 1 == 4 * doc["controller"]["ticks"]
    stages = {line.split(",")[7] for line in lines[1:]}
    assert {"gathering", "S1", "S2"} <= stages


def test_cli_simulate_bad_scenario_names_the_field(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    doc = json.loads(scenarios.path("thesis-sim1").read_text())
    doc["events"] = [{"time": 5.0, "robot": "ghost", "type": "offline"}]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    code = main(["simulate", str(bad), "--json"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert "ghost" in err
    doc = json.loads(scenarios.path("thesis-sim1").read_text())
    doc["tasks"][0]["pickup"] = [500.0, 1.0]
    bad.write_text(json.dumps(doc))
    code = main(["simulate", str(bad)])
    _, err = capsys.readouterr()
    assert code == 2
    assert "task carry pickup" in err and "off the map" in err
    code = main(["simulate", str(tmp_path / "missing.json")])
    _, err = capsys.readouterr()
    assert code == 2 and "missing.json" in err


def test_snapshot_paths_follow_replans_and_the_first_point_moved_in_place() -> None:
    """The snapshot's paths are the executor's: a new path replaces the old, and
    a first point moved in place (as planned traffic does) shows at once, though
    the rest of a path is converted once."""
    from app.runtime.snapshot import SnapshotBuilder

    sim = Simulation(
        _floor(
            [("a", [2.0, 2.0, 0.0])],
            [{"id": "t", "pickup": [20.0, 3.0], "dropoff": [20.0, 15.0]}],
        )
    )
    snaps = SnapshotBuilder(sim)
    sim.tick()
    path = sim.executor.path_of("a")
    assert path is not None and len(path) >= 2
    shown = snaps.build(1).paths["a"]
    assert shown == tuple((float(x), float(y)) for x, y in path)
    path[0] = (3.5, 2.5)
    assert snaps.build(2).paths["a"][0] == (3.5, 2.5)
    assert snaps.build(2).paths["a"][1:] == shown[1:]
    new = np.array([[3.0, 2.0], [9.0, 9.0], [20.0, 3.0]])
    sim.executor.fleet.robot("a").path = new  # planned again
    assert snaps.build(3).paths["a"] == ((3.0, 2.0), (9.0, 9.0), (20.0, 3.0))


def test_the_dispatcher_hears_where_free_robots_stand() -> None:
    """Done with their work, robots move aside and park away from their last
    dropoff; the dispatcher is told where they stand (every second, and before a
    batch), so it prices new work from there."""
    sc = generate_scenario(6, 6, 0.0, seed=3, rows=3, blocks=2, cross_aisle_m=3.5)
    sim = Simulation(sc, seed=0, executor=ExecutorParams(traffic="pibt"))
    m = sim.run(400.0).metrics
    assert m["tasks_completed"] == m["tasks_total"] == 6
    drop = {t.id: t.dropoff for t in sc.tasks}
    last_drop = {
        rid: drop[rec.id] for rec in sim.records.values() for rid in rec.robots
    }
    for _ in range(2000):  # until every robot is idle (moved aside, parked)
        if all(r.goal is None for r in sim.executor.fleet.robots):
            break
        sim.tick()
    for _ in range(300):  # settled, and past the next second
        sim.tick()
    moved = 0
    for rid in sim.dispatcher.online():
        believed = np.array(sim.dispatcher._robots[rid].position)
        here = np.array(sim.executor.position(rid))
        assert np.allclose(believed, here, atol=0.02), rid
        if rid in last_drop:
            moved += np.hypot(*(here - np.array(last_drop[rid]))) > 1.0
    assert moved, "some robot should have left its last dropoff"

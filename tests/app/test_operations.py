"""Operations in whole runs: charging as planned work, charger queues and outages,
parking, deadlines with their at-risk warnings, and their bad input."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from app.simulation import Simulation, TaskRecord
from app.world import build_world
from sim import MapError, ScenarioError, parse_scenario

BATTERY = {
    "capacity_wh": 20.0,
    "idle_w": 10.0,
    "moving_w": 60.0,
    "carrying_w": 100.0,
    "charge_w": 2000.0,  # a full charge in 36 s
}


def _doc(**extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "name": "ops",
        "map": {"width": 40.0, "height": 20.0, "resolution": 0.5, "racks": []},
        "robot_model": {"battery": dict(BATTERY)},
        "robots": [
            {"id": "r1", "pose": [10.0, 10.0, 0.0], "battery": 0.2},
            {"id": "r2", "pose": [12.0, 13.0, 0.0], "battery": 0.2},
        ],
        "locations": [
            {"name": "charger-1", "kind": "charger", "x": 4.0, "y": 10.0},
            {"name": "charger-2", "kind": "charger", "x": 36.0, "y": 10.0},
            {"name": "park-1", "kind": "parking", "x": 20.0, "y": 18.0},
        ],
        "tasks": [],
    }
    doc.update(extra)
    return doc


def _advance(sim: Simulation, until: float) -> None:
    """Tick to ``until`` simulated seconds (``run`` stops once no task is open)."""
    while sim.time < until - 1e-9:
        sim.tick()


def _watch(sim: Simulation) -> list[tuple[str, str, float]]:
    seen: list[tuple[str, str, float]] = []

    def listen(rec: TaskRecord, kind: str, detail: str) -> None:
        seen.append((rec.id, str(kind), sim.time))

    sim.listener = listen
    return seen


def test_two_robots_queue_for_one_charger() -> None:
    """Both robots are low and one charger is in service: one charges while the
    other waits in the queue; then the second one charges. Never two at once."""
    doc = _doc()
    doc["events"] = [{"time": 0.0, "type": "charger_offline", "charger": "charger-2"}]
    sim = Simulation(parse_scenario(doc))
    ch, ex = sim.charging, sim.executor
    assert ch is not None and ex.batteries is not None
    queued_at = None
    both = False
    for _ in range(int(200 / sim.world.dt)):
        sim.tick()
        if ch.queue and queued_at is None:
            queued_at = sim.time
        both |= ex.charging("r1") and ex.charging("r2")
    assert queued_at is not None and queued_at < 5.0
    assert not both
    assert ex.batteries.report.charges >= 2
    assert min(ex.charge("r1") or 0, ex.charge("r2") or 0) > 0.9


def test_a_charger_going_offline_sends_its_robot_to_another() -> None:
    """r1 charges at the nearer charger; it goes out of service and r1 drives on to
    the other one and charges there."""
    doc = _doc(robots=[{"id": "r1", "pose": [8.0, 10.0, 0.0], "battery": 0.15}])
    doc["events"] = [{"time": 15.0, "type": "charger_offline", "charger": "charger-1"}]
    sim = Simulation(parse_scenario(doc))
    ch = sim.charging
    assert ch is not None
    _advance(sim, 14.0)
    assert ch.charger_of("r1") == "charger-1" and sim.executor.charging("r1")
    _advance(sim, 16.0)
    assert ch.charger_of("r1") == "charger-2"
    _advance(sim, 60.0)
    assert sim.executor.charging("r1")
    assert sim.executor.position("r1")[0] > 30.0


def test_a_robot_short_of_charge_charges_before_a_long_task() -> None:
    """r1 has too little charge for the long carry: it is not given the task but
    goes to charge, then takes it; it never runs flat."""
    doc = _doc(
        robots=[{"id": "r1", "pose": [8.0, 10.0, 0.0], "battery": 0.15}],
        tasks=[{"id": "long", "pickup": [6.0, 4.0], "dropoff": [36.0, 4.0]}],
    )
    sim = Simulation(parse_scenario(doc))
    seen = _watch(sim)
    res = sim.run(max_time=400.0)
    assert res.metrics["tasks_completed"] == 1
    assert res.metrics["battery"]["ran_flat"] == 0
    assert res.metrics["battery"]["charges"] >= 1
    assigned = next(t for tid, kind, t in seen if kind == "assigned")
    assert assigned > 10.0  # not before it had charged
    # what it would have been given at once without the check
    blind = copy.deepcopy(doc)
    del blind["robot_model"]["battery"]
    sim2 = Simulation(parse_scenario(blind))
    seen2 = _watch(sim2)
    sim2.run(max_time=30.0)
    assert any(kind == "assigned" and t < 1.0 for _, kind, t in seen2)


def test_an_idle_robot_parks() -> None:
    """With nothing to do and a full battery, a robot drives to the parking place."""
    doc = _doc(robots=[{"id": "r1", "pose": [8.0, 10.0, 0.0], "battery": 1.0}])
    sim = Simulation(parse_scenario(doc))
    _advance(sim, 60.0)
    x, y = sim.executor.position("r1")
    assert abs(x - 20.0) < 1.0 and abs(y - 18.0) < 1.0


def test_at_risk_fires_once_before_the_deadline_then_late() -> None:
    """A task due sooner than it can be done raises task.at_risk once, before its
    deadline; it is completed late, and the metrics count it."""
    doc = _doc(
        robots=[{"id": "r1", "pose": [4.0, 4.0, 0.0]}],
        tasks=[
            {"id": "t", "pickup": [6.0, 4.0], "dropoff": [36.0, 4.0], "deadline": 20.0}
        ],
    )
    del doc["robot_model"]
    sim = Simulation(parse_scenario(doc))
    seen = _watch(sim)
    res = sim.run(max_time=200.0)
    risk = [t for tid, kind, t in seen if kind == "at_risk"]
    assert len(risk) == 1 and risk[0] < 20.0
    assert [kind for _, kind, _ in seen].count("late") == 1
    d = res.metrics["deadlines"]
    assert d["tasks"] == 1 and d["late"] == 1 and d["on_time"] == 0
    assert d["max_lateness_s"] > 0 and d["warned"] == 1


def test_a_task_that_slips_past_a_tight_deadline_is_warned_before_it() -> None:
    """A deadline just after the free-flow estimate but before the real finish (a
    box nobody mapped makes the robot go round): the warning comes before the
    deadline, not once the deadline has passed."""
    doc = _doc(
        robots=[{"id": "r1", "pose": [4.0, 4.0, 0.0]}],
        tasks=[{"id": "t", "pickup": [6.0, 4.0], "dropoff": [36.0, 4.0]}],
        obstacles=[{"type": "circle", "center": [20.0, 4.0], "radius": 0.6}],
    )
    del doc["robot_model"]
    free = Simulation(parse_scenario(doc)).run(max_time=200.0).tasks["t"]
    assert free.started_at is not None and free.ended_at is not None
    estimated_end = free.started_at + (free.estimated_s or 0.0)
    assert free.ended_at > estimated_end  # the estimate is a little short
    doc["tasks"][0]["deadline"] = round((free.ended_at + estimated_end) / 2, 2)
    sim = Simulation(parse_scenario(doc))
    seen = _watch(sim)
    res = sim.run(max_time=200.0)
    risk = [t for _, kind, t in seen if kind == "at_risk"]
    assert res.metrics["deadlines"]["late"] == 1
    assert len(risk) == 1 and risk[0] < doc["tasks"][0]["deadline"]


def test_a_task_on_time_raises_nothing() -> None:
    doc = _doc(
        robots=[{"id": "r1", "pose": [4.0, 4.0, 0.0]}],
        tasks=[
            {"id": "t", "pickup": [6.0, 4.0], "dropoff": [12.0, 4.0], "deadline": 300.0}
        ],
    )
    del doc["robot_model"]
    sim = Simulation(parse_scenario(doc))
    seen = _watch(sim)
    res = sim.run(max_time=200.0)
    assert not [k for _, k, _ in seen if k in ("at_risk", "late")]
    assert res.metrics["deadlines"]["on_time"] == 1


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda d: d["robots"][0].update(battery=1.5), "robots[0].battery"),
        (
            lambda d: d["tasks"].append(
                {
                    "id": "t",
                    "pickup": [6, 4],
                    "dropoff": [9, 4],
                    "release_time": 50,
                    "deadline": 40,
                }
            ),
            "tasks[0]",
        ),
        (
            lambda d: d["events"].append(
                {"time": 1, "type": "charger_offline", "charger": "park-1"}
            ),
            "events[0].charger",
        ),
        (
            lambda d: d["events"].append({"time": 1, "type": "charger_offline"}),
            "events[0]",
        ),
    ],
)
def test_bad_operations_input_names_the_field(change: Any, field: str) -> None:
    """A charge outside [0, 1], a deadline before the release, a charger event on
    something that is no charger: the error names the field."""
    doc = _doc(events=[])
    change(doc)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(doc)
    assert field in str(exc.value)


def test_a_charger_inside_a_rack_is_refused() -> None:
    doc = _doc()
    doc["map"]["racks"] = [[2.0, 8.0, 6.0, 12.0]]
    with pytest.raises(MapError) as exc:
        build_world(parse_scenario(doc))
    assert "charger-1" in str(exc.value)


def test_a_robot_stuck_on_its_way_to_a_charger_sets_off_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A robot booked on a charger that gets stuck on the way (in a shift, a
    robot moving off the charger stood in its path) sets off for it again: it
    does not stand booked and draining in front of a free charger."""
    from sim.executor import core

    doc = _doc(robots=[{"id": "r1", "pose": [12.0, 10.0, 0.0], "battery": 0.2}])
    doc["events"] = [{"time": 0.0, "type": "charger_offline", "charger": "charger-2"}]
    sim = Simulation(parse_scenario(doc))
    ch = sim.charging
    assert ch is not None
    _advance(sim, 3.0)
    assert ch.charger_of("r1") == "charger-1"
    real = core.watch_progress
    blocked = {"r1"}

    def watch(ctx: Any, r: Any, p: Any, rem: float | None = None) -> None:
        real(ctx, r, p, rem)
        if r.id in blocked:  # what the watch concludes when something blocks it
            r.stuck = True

    monkeypatch.setattr(core, "watch_progress", watch)
    sim.tick()
    blocked.clear()
    run = sim.executor.fleet.by_id["r1"]
    assert run.goal is not None and abs(run.goal[0] - 4.0) < 0.6
    _advance(sim, 40.0)
    assert (sim.executor.charge("r1") or 0.0) > 0.9  # it got there and charged


def test_a_robot_charged_past_make_way_leaves_for_one_below_charge_below() -> None:
    """One charger: r2 tops up on it, past ``make_way`` but far from the top-up
    level. r1 ends an urgent carry below ``charge_below``: r2 gives it the
    charger at once, rather than after the minutes it takes to top up."""
    doc = _doc(
        robots=[
            {"id": "r1", "pose": [20.0, 10.0, 0.0], "battery": 0.32},
            {"id": "r2", "pose": [4.0, 10.0, 0.0], "battery": 0.55},
        ],
        tasks=[
            {"id": "t", "pickup": [30.0, 16.0], "dropoff": [36.0, 4.0], "priority": 90}
        ],
    )
    doc["robot_model"]["battery"]["charge_w"] = 40.0  # 0.55 to 0.8 takes 7 minutes
    doc["events"] = [{"time": 0.0, "type": "charger_offline", "charger": "charger-2"}]
    sim = Simulation(parse_scenario(doc))
    ch, ex = sim.charging, sim.executor
    assert ch is not None
    _advance(sim, 2.0)
    assert ch.charger_of("r2") == "charger-1" and ex.charging("r2")
    _advance(sim, 130.0)  # r1 was done, at 0.28, after about 40 s
    assert sim.records["t"].status == "completed"
    assert ch.charger_of("r1") == "charger-1" and ex.charging("r1")
    assert ch.charger_of("r2") is None and (ex.charge("r2") or 0.0) < 0.8


def test_the_allocation_keeps_a_charger_wait_back_with_the_reserve() -> None:
    """The energy model a run plans with holds back the idle draw of the longest
    wait for a charger, so a robot that queues still has its reserve."""
    sim = Simulation(parse_scenario(_doc()))
    energy = sim.dispatcher.energy
    assert energy is not None
    p = sim.charging.policy if sim.charging is not None else None
    assert p is not None
    wait = (p.make_way - p.reserve) * BATTERY["capacity_wh"] * 3600 / 2000.0
    assert energy.charger_wait_s == pytest.approx(wait)
    held = BATTERY["idle_w"] * wait / 3600.0
    assert energy.usable_wh(0.5) == pytest.approx(
        (0.5 - p.reserve) * BATTERY["capacity_wh"] - held
    )

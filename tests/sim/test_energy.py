"""Batteries: drain and charge computed by hand; a robot that runs flat stops and
hands its work back; scenarios without a battery model are as before."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from sim import ScenarioError, World, parse_scenario
from sim.energy import Batteries
from sim.executor import Executor, Job, RobotState
from sim.scenario import BatterySpec

SPEC = BatterySpec(
    capacity_wh=100.0, idle_w=10.0, moving_w=60.0, carrying_w=100.0, charge_w=200.0
)
NOWHERE = np.array([[100.0, 100.0]] * 3)


def _batteries(soc: list[float], chargers: list[tuple[float, float]] = ()) -> Batteries:  # type: ignore[assignment]
    return Batteries(SPEC, np.array(soc), np.array(chargers, dtype=float))


def test_drain_by_hand() -> None:
    """An hour standing takes idle_w; driving moving_w; carrying a whole load
    carrying_w; a team member of two carries half the extra."""
    b = _batteries([1.0, 1.0, 1.0])
    moving = np.array([False, True, True])
    b.step(3600.0, NOWHERE, moving, np.array([0.0, 0.0, 1.0]))
    assert b.soc == pytest.approx([1 - 10 / 100, 1 - 60 / 100, 1 - 100 / 100 + 1e-12])
    b = _batteries([1.0, 1.0, 1.0])
    b.step(1800.0, NOWHERE, np.array([True] * 3), np.array([0.5, 1 / 3, 0.0]))
    # 60 + 0.5 * 40 = 80 W and 60 + 40 / 3 W, for half an hour, of 100 Wh
    assert b.soc[0] == pytest.approx(1 - 80 * 0.5 / 100)
    assert b.soc[1] == pytest.approx(1 - (60 + 40 / 3) * 0.5 / 100)
    assert b.report.min_soc == pytest.approx(1 - 80 * 0.5 / 100)  # the lowest


def test_charging_by_hand_one_robot_per_charger() -> None:
    """On a charger, standing still, a robot gains charge_w (up to full); a second
    robot at the same charger waits, and a driving one does not charge."""
    b = _batteries([0.2, 0.2, 0.2], chargers=[(1.0, 1.0)])
    at = np.array([[1.0, 1.0], [1.2, 1.0], [1.0, 1.1]])
    moving = np.array([False, False, True])
    b.step(900.0, at, moving, np.zeros(3))  # a quarter hour
    assert b.soc[0] == pytest.approx(0.2 + 200 * 0.25 / 100)
    assert b.soc[1] == pytest.approx(0.2 - 10 * 0.25 / 100)  # queued: idles
    assert b.soc[2] == pytest.approx(0.2 - 60 * 0.25 / 100)
    assert b.charging(0) and not b.charging(1)
    b.step(3600.0, at, moving, np.zeros(3))
    assert b.soc[0] == 1.0  # never past full
    assert b.report.charges == 1 and b.report.charging_s == pytest.approx(4500.0)


def test_running_flat_is_reported_once_and_not_on_a_charger() -> None:
    """A robot whose charge reaches 0 off a charger counts as ran flat, once."""
    b = _batteries([0.01, 0.5, 0.5])
    moving = np.array([True, False, False])
    assert list(b.step(30.0, NOWHERE, moving, np.zeros(3))) == []
    assert list(b.step(31.0, NOWHERE, moving, np.zeros(3))) == [0]  # 1 Wh in 60 s
    assert list(b.step(10.0, NOWHERE, moving, np.zeros(3))) == []
    assert b.flat(0) and b.report.ran_flat == 1 and b.report.min_soc == 0.0


DOC: dict[str, Any] = {
    "name": "energy",
    "map": {"width": 30.0, "height": 10.0, "resolution": 0.25},
    "robot_model": {"battery": SPEC.model_dump()},
    "robots": [
        {"id": "low", "pose": [2.0, 5.0, 0.0], "battery": 0.002},
        {"id": "full", "pose": [2.0, 2.0, 0.0]},
    ],
    "locations": [{"name": "charger-1", "kind": "charger", "x": 28.0, "y": 8.0}],
}


def test_a_robot_that_runs_flat_stops_and_hands_its_task_back() -> None:
    """0.2 Wh at 60 W lasts 12 s: the robot stops where it is, goes offline, and
    its task is released naming why."""
    world = World(parse_scenario(DOC))
    ex = Executor(world)
    ex.assign(Job("far", ("low",), (25.0, 5.0), (5.0, 5.0)))
    events = []
    while ex.time < 30.0:
        events += ex.step()
    kinds = [e.kind for e in events]
    assert "flat" in kinds and "released" in kinds
    assert kinds.index("flat") < kinds.index("released")  # the robot goes first
    released = next(e for e in events if e.kind == "released")
    assert "ran flat" in released.detail and released.task == "far"
    assert ex.robot_state("low") is RobotState.OFFLINE
    stopped = ex.position("low")
    for _ in range(20):
        ex.step()
    assert ex.position("low") == stopped
    assert ex.batteries is not None and ex.batteries.report.ran_flat == 1


def test_whole_run_reassigns_and_reports_the_battery() -> None:
    """In a run, the flat robot's task is done by the other robot, and the simulate
    metrics carry the battery figures; without a model they carry none."""
    from app.simulation import Simulation

    doc = copy.deepcopy(DOC)
    doc["tasks"] = [
        {"id": "t1", "pickup": [25.0, 5.0], "dropoff": [5.0, 8.0], "priority": 90}
    ]
    doc["robots"][1]["pose"] = [2.0, 8.5, 0.0]  # farther: the low one bids first
    # the urgent auction at t=0 comes before the first charge report; with queued
    # work kept where it is, the low robot sets off and runs flat on the way
    from allocation import DispatcherParams

    params = DispatcherParams(replan_queued=False)
    m = Simulation(parse_scenario(doc), dispatcher=params).run(600).metrics
    assert m["tasks_completed"] == 1
    assert m["battery"]["ran_flat"] == 1 and m["battery"]["min_soc"] == 0.0
    plain = copy.deepcopy(doc)
    del plain["robot_model"]
    assert "battery" not in Simulation(parse_scenario(plain)).run(600).metrics


@pytest.mark.parametrize(
    ("path", "value", "words"),
    [
        (("robots", 0, "battery"), 1.5, "robots[0].battery"),  # over full
        (("robots", 0, "battery"), -0.1, "robots[0].battery"),  # below empty
        (("robot_model", "battery", "idle_w"), 90.0, "idle_w <= moving_w"),
        (("robot_model", "battery", "capacity_wh"), 0.0, "capacity_wh"),
    ],
)
def test_bad_battery_input_names_the_field(
    path: tuple[Any, ...], value: float, words: str
) -> None:
    doc = copy.deepcopy(DOC)
    node: Any = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(
        ScenarioError, match=words.replace("[", r"\[").replace("]", r"\]")
    ):
        parse_scenario(doc)

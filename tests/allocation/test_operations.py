"""Deadlines (the ``lateness`` objective, urgency by slack) and battery-feasible
allocation, on straight-line travel at 1 m/s."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    Dispatcher,
    DispatcherParams,
    EuclideanOracle,
    Objective,
    Problem,
    Robot,
    Schedule,
    Task,
    allocate,
    contract_net,
    tabu_search,
)
from allocation.energy import EnergyBudget, EnergyModel
from allocation.errors import InvalidInput

ORACLE = EuclideanOracle(1.0)
# 36 W driving: 0.01 Wh per second; standing costs nothing, loads cost double
MODEL = EnergyModel(
    capacity_wh=100.0, idle_w=0.0, moving_w=36.0, carrying_w=72.0, reserve=0.1
)


def test_lateness_objective_orders_by_deadline() -> None:
    """Under ``completion`` the robot takes the near task first; under ``lateness``
    the one due soon first, and its tardiness is what the plan reports."""
    robots = [Robot("r", (0.0, 0.0))]
    tasks = [
        Task("near", (-3.0, 0.0), (-4.0, 0.0), deadline=500.0),
        Task("far", (10.0, 0.0), (11.0, 0.0), deadline=12.0),
    ]
    problem = Problem.build(robots, tasks, ORACLE)
    by_completion = allocate(problem, "cnp", Objective.COMPLETION)
    assert by_completion.plan.queue("r") == ("near", "far")
    assert by_completion.objectives.lateness_s > 0  # "far" ends at 19 s, due 12 s
    for method in ("cnp", "tabu"):
        res = allocate(problem, method, Objective.LATENESS)
        assert res.plan.queue("r") == ("far", "near")
        assert res.objectives.lateness_s == pytest.approx(0.0)


def test_tabu_lowers_lateness_from_a_bad_seed() -> None:
    """Seeded with the deadline-blind order, the search finds the on-time one."""
    robots = [Robot("r", (0.0, 0.0))]
    tasks = [
        Task("a", (-5.0, 0.0), (-6.0, 0.0)),
        Task("b", (-7.0, 0.0), (-8.0, 0.0)),
        Task("c", (10.0, 0.0), (11.0, 0.0), deadline=15.0),
    ]
    problem = Problem.build(robots, tasks, ORACLE)
    res = tabu_search(problem, Objective.LATENESS, [[0, 1, 2]])
    assert res.seed_objectives.lateness_s > 0
    assert res.objectives.lateness_s == pytest.approx(0.0)
    assert res.plan.queue("r")[0] == "c"


def test_incremental_lateness_matches_a_full_evaluation() -> None:
    """The lateness a change would give equals that of the changed plan built
    afresh."""
    rng = np.random.default_rng(3)
    robots = [Robot(f"r{i}", tuple(rng.uniform(0, 20, 2))) for i in range(3)]
    tasks = [
        Task(
            f"t{j}",
            tuple(rng.uniform(0, 20, 2)),
            tuple(rng.uniform(0, 20, 2)),
            priority=int(rng.integers(0, 101)),
            deadline=float(rng.uniform(10, 120)),
        )
        for j in range(9)
    ]
    problem = Problem.build(robots, tasks, ORACLE)
    sched = Schedule(problem, [[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    change = {0: [0, 5, 2, 1], 1: [3, 4]}
    incremental = sched.evaluate(change)
    fresh = Schedule(problem, [[0, 5, 2, 1], [3, 4], [6, 7, 8]]).objectives
    assert incremental is not None
    assert incremental.lateness_s == pytest.approx(fresh.lateness_s)
    assert fresh.lateness_s > 0


def _budget(problem_robots: list[Robot], tasks: list[Task], socs: list[float]):
    return EnergyBudget.of(
        MODEL,
        [MODEL.usable_wh(s) for s in socs],
        [t.dropoff for t in tasks],
        [r.position for r in problem_robots],
        [(0.0, 0.0)],
        ORACLE,
    )


def test_energy_of_a_queue_by_hand() -> None:
    """Drive 3 s to the pickup, carry 4 s alone, drive 7 s to the charger at the
    origin: 0.03 + 0.08 + 0.07 Wh."""
    robots = [Robot("r", (3.0, 0.0))]
    tasks = [Task("t", (6.0, 0.0), (6.0, 4.0))]
    energy = _budget(robots, tasks, [1.0])
    problem = Problem.build(robots, tasks, ORACLE, energy)
    sched = Schedule(problem, [[0]])
    to_charger = float(np.hypot(6.0, 4.0))
    assert sched.energy_wh[0] == pytest.approx(0.03 + 0.08 + 0.01 * to_charger)


def test_robot_low_on_charge_is_not_given_a_long_task() -> None:
    """The robot next to a long task has too little charge for it: the other one
    takes it, and the short task goes to the low one."""
    robots = [Robot("low", (0.0, 0.0)), Robot("full", (5.0, 0.0))]
    tasks = [
        Task("long", (1.0, 0.0), (80.0, 0.0)),
        Task("short", (1.0, 1.0), (2.0, 1.0)),
    ]
    # "low" may spend 0.5 Wh: the long carry alone is 1.58 Wh
    energy = _budget(robots, tasks, [0.105, 1.0])
    problem = Problem.build(robots, tasks, ORACLE, energy)
    for method in ("cnp", "tabu"):
        res = allocate(problem, method, Objective.COMPLETION)
        assert "long" not in res.plan.queue("low")
        assert res.plan.queue("full")[0] == "long" or "long" in res.plan.queue("full")
    blind = allocate(Problem.build(robots, tasks, ORACLE), "cnp")
    assert "long" in blind.plan.queue("low")  # what it would do without the check


def test_task_nobody_can_afford_is_left_out() -> None:
    """Work beyond every robot's charge is not planned; the dispatcher keeps it
    pooled until a robot has charged."""
    robots = [Robot("r", (0.0, 0.0))]
    tasks = [Task("t", (1.0, 0.0), (90.0, 0.0))]
    energy = _budget(robots, tasks, [0.12])
    res = contract_net(Problem.build(robots, tasks, ORACLE, energy))
    assert res.unassigned == ("t",)
    assert res.plan.queue("r") == ()
    d = Dispatcher(robots, ORACLE, DispatcherParams(), MODEL, [(0.0, 0.0)])
    d.set_charge("r", 0.12)
    d.submit(tasks[0], 0.0)
    assert d.batch(0.0) is None
    assert d.pool == ("t",)
    d.set_charge("r", 0.9)
    decision = d.batch(1.0)
    assert decision is not None and decision.assignments == {"t": ("r",)}


def test_congestion_shrinks_what_a_robot_may_spend() -> None:
    """A task that fits the charge at free-flow times is left pooled when work
    takes twice as long as planned (the pace): it would eat into the reserve."""
    robots = [Robot("r", (0.0, 0.0))]
    # 1 s to the pickup, 40 s carrying, 41 s back: 0.01 + 0.8 + 0.41 Wh = 1.22 Wh
    task = Task("t", (1.0, 0.0), (41.0, 0.0))
    for pace, given in ((1.0, True), (2.0, False)):
        d = Dispatcher(robots, ORACLE, DispatcherParams(), MODEL, [(0.0, 0.0)])
        d.set_charge("r", 0.115)  # 1.5 Wh above the reserve
        d.set_pace(pace)
        d.submit(task, 0.0)
        d.batch(0.0)
        assert (d.queue("r") == ("t",)) is given, pace


def test_the_wait_for_a_charger_is_kept_back_with_the_reserve() -> None:
    """``charger_wait_s`` of standing at the idle draw is not spent on work."""
    model = EnergyModel(100.0, 36.0, 36.0, 72.0, reserve=0.1, charger_wait_s=600.0)
    assert model.usable_wh(0.5) == pytest.approx(40.0 - 6.0)
    with pytest.raises(InvalidInput, match="charger_wait_s"):
        EnergyModel(100.0, 0.0, 1.0, 2.0, charger_wait_s=-1.0)


def test_team_member_low_on_charge_is_not_picked() -> None:
    """Of three robots for a two-robot load, the nearest one is nearly flat: the
    team is the other two."""
    robots = [
        Robot("near_low", (1.0, 0.0)),
        Robot("a", (4.0, 0.0)),
        Robot("b", (6.0, 0.0)),
    ]
    tasks = [Task("team", (2.0, 0.0), (60.0, 0.0), robots_required=2)]
    energy = _budget(robots, tasks, [0.11, 1.0, 1.0])
    problem = Problem.build(robots, tasks, ORACLE, energy)
    res = contract_net(problem)
    assert set(res.plan.robots_of("team")) == {"a", "b"}
    blind = contract_net(Problem.build(robots, tasks, ORACLE))
    assert "near_low" in blind.plan.robots_of("team")


def test_search_keeps_every_queue_within_its_budget() -> None:
    """Random fleets with tight budgets: no robot's plan exceeds what it may spend."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        robots = [Robot(f"r{i}", tuple(rng.uniform(0, 30, 2))) for i in range(4)]
        tasks = [
            Task(f"t{j}", tuple(rng.uniform(0, 30, 2)), tuple(rng.uniform(0, 30, 2)))
            for j in range(12)
        ]
        socs = list(rng.uniform(0.11, 0.2, 4))
        problem = Problem.build(robots, tasks, ORACLE, _budget(robots, tasks, socs))
        res = tabu_search(problem, Objective.COMPLETION)
        for r in range(4):
            assert res.schedule.feasible(r)


def test_slack_makes_a_task_urgent() -> None:
    """A normal-priority task due soon is auctioned at once (level 1); one due
    later waits for the batch."""
    d = Dispatcher([Robot("r", (0.0, 0.0))], ORACLE, DispatcherParams())
    soon = d.submit(Task("soon", (1.0, 0.0), (2.0, 0.0), deadline=60.0), 0.0)
    assert soon is not None and soon.level == 1 and "slack" in soon.reason
    assert d.submit(Task("later", (1.0, 0.0), (2.0, 0.0), deadline=900.0), 0.0) is None
    assert d.pool == ("later",)


def test_bad_energy_input_is_refused() -> None:
    """A reserve outside [0, 1) or a charge outside [0, 1] names the field."""
    with pytest.raises(InvalidInput, match="reserve"):
        EnergyModel(100.0, 0.0, 1.0, 2.0, reserve=1.5)
    d = Dispatcher([Robot("r", (0.0, 0.0))], ORACLE, DispatcherParams(), MODEL)
    with pytest.raises(InvalidInput, match="charge"):
        d.set_charge("r", 1.2)
    with pytest.raises(InvalidInput, match="deadline"):
        Task("t", (0.0, 0.0), (1.0, 0.0), deadline=float("nan"))


def test_an_unaffordable_urgent_task_is_not_auctioned_every_second() -> None:
    """A task due soon that no robot has the charge for stays pooled; its urgent
    auction (which prices every robot's queue) is tried again once robots have
    charged a batch period, not every second: an 8-hour shift with a starved pool
    spent most of its time in these auctions."""
    robots = [Robot("r", (0.0, 0.0))]
    d = Dispatcher(
        robots, ORACLE, DispatcherParams(batch_period_s=5.0), MODEL, [(0.0, 0.0)]
    )
    d.set_charge("r", 0.101)
    tried: list[float] = []
    auction = d._auction

    def counting(task: Task, now: float):  # type: ignore[no-untyped-def]
        tried.append(now)
        return auction(task, now)

    d._auction = counting  # type: ignore[method-assign]
    d.submit(Task("t", (1.0, 0.0), (60.0, 0.0), deadline=100.0), 0.0)
    for k in range(1, 21):
        d.tick(float(k))
    assert d.pool == ("t",)
    assert 3 <= len(tried) <= 6, tried  # once on submit, then every 5 s
    d.set_charge("r", 1.0)
    for k in range(21, 27):
        d.tick(float(k))
    assert d.pool == () and d.queue("r") == ("t",)

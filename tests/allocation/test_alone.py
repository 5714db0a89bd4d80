"""Robots that work alone (VDA 5050 vehicles): never in a team, however good it
looks."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    Dispatcher,
    DispatcherParams,
    EuclideanOracle,
    InfeasibleTask,
    InvalidInput,
    InvalidPlan,
    MaxIterations,
    Objective,
    Problem,
    Robot,
    Schedule,
    Task,
    allocate,
    contract_net,
    queues_of,
    tabu_search,
)


def _problem(seed: int, n: int = 6, m: int = 14) -> Problem:
    rng = np.random.default_rng(seed)
    robots = [
        Robot(f"r{i}", tuple(rng.uniform(0, 40, 2)), teams=i % 2 == 1) for i in range(n)
    ]
    tasks = [
        Task(
            f"t{j}",
            tuple(rng.uniform(0, 40, 2)),
            tuple(rng.uniform(0, 40, 2)),
            robots_required=2 if j % 3 == 0 else 1,
        )
        for j in range(m)
    ]
    return Problem.build(robots, tasks, EuclideanOracle(1.0))


def _teams_of_alone(problem: Problem, plan_queues: list[list[int]]) -> list[str]:
    out = []
    for r, q in enumerate(plan_queues):
        if problem.solo[r]:
            out += [
                problem.tasks[t].id for t in q if problem.tasks[t].robots_required > 1
            ]
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("objective", [Objective.COMPLETION, Objective.MAKESPAN])
def test_no_plan_puts_a_robot_that_works_alone_in_a_team(
    seed: int, objective: Objective
) -> None:
    """CNP, Tabu and the two-level allocate: team tasks go to robots that can join
    teams only; robots that work alone still take single tasks."""
    problem = _problem(seed)
    cnp = contract_net(problem, objective)
    queues = queues_of(problem, cnp.plan)
    assert _teams_of_alone(problem, queues) == []
    res = tabu_search(problem, objective, stop=MaxIterations(200), seed=seed)
    queues = queues_of(problem, res.plan)
    assert _teams_of_alone(problem, queues) == []
    alone_busy = [q for r, q in enumerate(queues) if problem.solo[r] and q]
    assert alone_busy, "robots that work alone should still get single tasks"
    out = allocate(problem, "tabu", objective, time_budget_s=0.2, seed=seed)
    queues = queues_of(problem, out.plan)
    assert _teams_of_alone(problem, queues) == []


def test_a_plan_with_one_in_a_team_is_no_plan() -> None:
    """Schedule refuses it outright; evaluate prices a move into one as None."""
    robots = [Robot("a", (0, 0), teams=False), Robot("b", (5, 0)), Robot("c", (9, 0))]
    tasks = [Task("t", (1, 1), (4, 4), robots_required=2), Task("s", (2, 2), (3, 3))]
    problem = Problem.build(robots, tasks, EuclideanOracle(1.0))
    with pytest.raises(InvalidPlan, match="works alone"):
        Schedule(problem, [[0], [0], [1]])
    sched = Schedule(problem, [[1], [0], [0]])
    assert sched.evaluate({0: [0, 1], 2: []}) is None
    assert sched.evaluate({0: [], 2: [0, 1]}) is not None


def test_a_team_larger_than_those_who_can_join_is_infeasible_and_says_why() -> None:
    robots = [Robot("a", (0, 0), teams=False), Robot("b", (5, 0)), Robot("c", (9, 0))]
    with pytest.raises(InfeasibleTask, match=r"only 2 can join one \(a work alone\)"):
        Problem.build(
            robots, [Task("t", (1, 1), (4, 4), robots_required=3)], EuclideanOracle(1.0)
        )


def test_the_dispatcher_explains_it_and_refuses_to_book_one_in_a_team() -> None:
    """Both levels leave the robot out of teams and say so in the decision's
    reason; assign_to naming it for a team task is refused, naming it."""
    robots = [
        Robot("vda", (0.0, 0.0), teams=False),
        Robot("b", (10.0, 0.0)),
        Robot("c", (20.0, 0.0)),
    ]
    d = Dispatcher(robots, EuclideanOracle(1.0), DispatcherParams(urgent_threshold=80))
    urgent = Task("u", (0.5, 0.5), (5.0, 5.0), robots_required=2, priority=90)
    dec = d.submit(urgent, 0.0)
    assert dec is not None and set(dec.assignments["u"]) == {"b", "c"}
    assert "vda work alone" in dec.reason
    single = Task("s", (0.5, 0.5), (5.0, 5.0), priority=90)
    dec = d.submit(single, 0.0)
    assert dec is not None and dec.assignments["s"] == ("vda",)
    assert "work alone" not in dec.reason
    with pytest.raises(InvalidInput, match="'vda' works alone"):
        d.assign(Task("x", (1, 1), (2, 2), robots_required=2), 0.0, ["vda", "b"])

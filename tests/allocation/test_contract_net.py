"""Contract Net Protocol: announcement order, bids, team selection, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    EuclideanOracle,
    Objective,
    Problem,
    Robot,
    Task,
    announcement_order,
    contract_net,
)
from tests.conftest import random_problem


def test_announced_by_priority_then_release_time() -> None:
    """Higher priority first; equal priorities by release time, then input order."""
    tasks = [
        Task("low", (0, 0), (1, 0), priority=10, release_time=0.0),
        Task("late", (0, 0), (1, 0), priority=50, release_time=9.0),
        Task("early", (0, 0), (1, 0), priority=50, release_time=1.0),
        Task("urgent", (0, 0), (1, 0), priority=95, release_time=5.0),
    ]
    p = Problem.build([Robot("r", (0, 0))], tasks, EuclideanOracle())
    assert [tasks[j].id for j in announcement_order(p)] == [
        "urgent",
        "early",
        "late",
        "low",
    ]


def test_single_task_goes_to_the_lowest_bid() -> None:
    """The nearest robot wins; the runner-up is the next bid."""
    robots = [Robot("far", (10, 0)), Robot("near", (1, 0)), Robot("mid", (4, 0))]
    p = Problem.build(robots, [Task("t", (0, 0), (0, 1))], EuclideanOracle())
    res = contract_net(p, Objective.TRAVEL)
    award = res.awards[0]
    assert award.robots == ("near",)
    assert award.cost == pytest.approx(2.0)  # 1 s to the pickup, 1 s to carry
    assert award.runner_up == ("mid", pytest.approx(5.0))


def test_team_chooses_members_by_arrival_not_only_distance() -> None:
    """The slowest member sets everyone's wait: a close but busy robot loses to two
    farther idle ones under completion, as the team can start sooner without it."""
    robots = [
        Robot("busy", (0, 1), available_at=100.0),
        Robot("a", (5, 0)),
        Robot("b", (-5, 0)),
        Robot("c", (0, 30)),
    ]
    task = Task("lift", (0, 0), (0, 2), robots_required=2)
    p = Problem.build(robots, [task], EuclideanOracle())
    res = contract_net(p, Objective.COMPLETION)
    assert set(res.awards[0].robots) == {"a", "b"}
    assert res.awards[0].start_s == pytest.approx(5.0)
    assert res.objectives.completion_s == pytest.approx(7.0)


def test_every_task_is_served_by_its_team(rng: np.random.Generator) -> None:
    """Each task is in exactly robots_required distinct queues, for each objective."""
    p = random_problem(rng, 7, 40, team_share=0.3)
    for objective in Objective:
        plan = contract_net(p, objective).plan
        for t in p.tasks:
            holders = plan.robots_of(t.id)
            assert len(holders) == t.robots_required == len(set(holders))


def test_deterministic(rng: np.random.Generator) -> None:
    """The same input gives the same plan."""
    p = random_problem(rng, 5, 25, team_share=0.2)
    assert contract_net(p).plan == contract_net(p).plan


def test_initial_queues_are_kept() -> None:
    """Tasks already queued are not announced again and stay first in their queue."""
    robots = [Robot("r1", (0, 0)), Robot("r2", (9, 0))]
    tasks = [Task("kept", (8, 0), (8, 1)), Task("new", (0, 1), (0, 2))]
    p = Problem.build(robots, tasks, EuclideanOracle())
    res = contract_net(p, Objective.TRAVEL, initial=[[0], []])
    assert res.plan.queue("r1")[0] == "kept"
    assert [a.task_id for a in res.awards] == ["new"]

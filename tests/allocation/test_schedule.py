"""Plan timelines: team waiting, deadlock, invalid plans, incremental evaluation."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from allocation import (
    InvalidPlan,
    Problem,
    Schedule,
    contract_net,
    evaluate,
    priority_weight,
)
from tests.conftest import random_problem


def test_team_waits_for_its_last_member(two_robots_three_tasks: Problem) -> None:
    """Hand-computed: 'a' does 'solo' first, so 'b' waits for it at the team pickup."""
    p = two_robots_three_tasks  # tasks: solo=0, team=1, far=2
    s = Schedule(p, [[0, 1], [1, 2]])
    # a: (0,0)->(0,1) 1 s, carry 1 s, free at 2 at (0,2); to (5,0) sqrt(29) s
    arrive_a = 2.0 + math.sqrt(29.0)
    # b: (10,0)->(5,0) 5 s: waits for a
    assert s.start[1] == pytest.approx(arrive_a)
    assert s.finish[1] == pytest.approx(arrive_a + 5.0)
    assert s.waiting() == pytest.approx(arrive_a - 5.0)
    # b then drives (5,5)->(20,0) and carries 3 s
    end_b = arrive_a + 5.0 + math.hypot(15.0, 5.0) + 3.0
    assert s.end[1] == pytest.approx(end_b)
    # travel (Eq. 3.4) counts both robots' busy time, waiting included
    assert s.travel == pytest.approx(s.end[0] + end_b)
    assert s.makespan == pytest.approx(end_b)
    w = [priority_weight(50), priority_weight(50), priority_weight(90)]
    assert s.completion == pytest.approx(w[0] * 2.0 + w[1] * s.finish[1] + w[2] * end_b)


def test_crossed_team_order_is_a_deadlock() -> None:
    """Two team tasks in opposite orders on their two robots can never start."""
    from allocation import EuclideanOracle, Robot, Task

    robots = [Robot("a", (0, 0)), Robot("b", (1, 0))]
    tasks = [
        Task("x", (0, 1), (0, 2), robots_required=2),
        Task("y", (1, 1), (1, 2), robots_required=2),
    ]
    p = Problem.build(robots, tasks, EuclideanOracle())
    with pytest.raises(InvalidPlan, match="wait forever"):
        Schedule(p, [[0, 1], [1, 0]])
    ok = Schedule(p, [[0, 1], [0, 1]])
    assert ok.evaluate({1: [1, 0]}) is None


@pytest.mark.parametrize(
    "queues",
    [
        [
            [0, 2],
            [2],
        ],  # team task held by two robots is fine, but 'team' (1) is missing
        [[0, 1, 1], [2]],  # the team task twice in one queue, not on two robots
        [[0, 1, 2], [1, 5]],  # an index that is no task
        [[0, 1, 2]],  # one queue for two robots
    ],
)
def test_invalid_plans_are_refused(
    two_robots_three_tasks: Problem, queues: list
) -> None:
    """A plan must hold each task on exactly robots_required distinct robots."""
    with pytest.raises(InvalidPlan):
        Schedule(two_robots_three_tasks, queues)


def _random_change(s: Schedule, rnd: random.Random, n: int) -> dict | None:
    """A random relocate, intra-queue move, swap or tail exchange, or None."""
    a, b = rnd.sample(range(n), 2)
    qa, qb = list(s.queues[a]), list(s.queues[b])
    kind = rnd.randrange(4)
    if kind == 0 and qa:
        t = qa.pop(rnd.randrange(len(qa)))
        if t in qb:
            return None
        qb.insert(rnd.randrange(len(qb) + 1), t)
        return {a: qa, b: qb}
    if kind == 1 and len(qa) > 1:
        t = qa.pop(rnd.randrange(len(qa)))
        qa.insert(rnd.randrange(len(qa) + 1), t)
        return {a: qa}
    if kind == 2 and qa and qb:
        i, j = rnd.randrange(len(qa)), rnd.randrange(len(qb))
        if qa[i] in qb or qb[j] in qa:
            return None
        qa[i], qb[j] = qb[j], qa[i]
        return {a: qa, b: qb}
    if kind == 3:
        i, j = rnd.randrange(len(qa) + 1), rnd.randrange(len(qb) + 1)
        na, nb = qa[:i] + qb[j:], qb[:j] + qa[i:]
        if len(set(na)) == len(na) and len(set(nb)) == len(nb):
            return {a: na, b: nb}
    return None


@pytest.mark.parametrize("seed", range(4))
def test_incremental_evaluation_matches_full_evaluation(seed: int) -> None:
    """Over random moves of every kind with many team tasks, evaluate() equals
    re-evaluating the whole plan, deadlocks included, and apply() keeps the stored
    timeline equal to a fresh one."""
    rng, rnd = np.random.default_rng(seed), random.Random(seed)
    n = (3, 4, 6, 5)[seed]
    p = random_problem(
        rng, n, (8, 15, 25, 20)[seed], team_share=(0.3, 0.6, 0.4, 0.5)[seed]
    )
    s = Schedule(p, contract_net(p, "completion").schedule.queues)
    checked = deadlocks = 0
    for _ in range(800):
        changes = _random_change(s, rnd, n)
        if changes is None:
            continue
        incremental = s.evaluate(changes)
        try:
            full = Schedule(
                p, [changes.get(r, s.queues[r]) for r in range(n)]
            ).objectives
        except InvalidPlan:
            full = None
        assert (incremental is None) == (full is None)
        if full is None:
            deadlocks += 1
            continue
        assert incremental.as_dict() == pytest.approx(full.as_dict())
        checked += 1
        if rnd.random() < 0.4:
            s.apply(changes)
            fresh = Schedule(p, s.queues)
            assert s.start == pytest.approx(fresh.start)
            assert s.end == pytest.approx(fresh.end)
    assert checked > 100 and deadlocks > 0


def test_evaluate_by_ids(two_robots_three_tasks: Problem) -> None:
    """evaluate() takes a Plan of ids and agrees with the index form."""
    from allocation import Plan

    plan = Plan({"a": ("solo", "team"), "b": ("team", "far")})
    assert (
        evaluate(two_robots_three_tasks, plan)
        == Schedule(two_robots_three_tasks, [[0, 1], [1, 2]]).objectives
    )
    with pytest.raises(InvalidPlan, match="unknown task 'nope'"):
        evaluate(two_robots_three_tasks, Plan({"a": ("nope",)}))


def test_queue_costs_time_queues_like_the_full_matrix() -> None:
    """Timing fixed queues from their legs alone gives the full matrix's timeline,
    team waits included."""
    from allocation import EuclideanOracle
    from allocation.cost import QueueCosts

    rng = np.random.default_rng(5)
    for _ in range(10):
        full = random_problem(rng, 4, 14, team_share=0.3)
        queues = contract_net(full).schedule.queues
        legs = QueueCosts.along(full.robots, full.tasks, queues, EuclideanOracle(1.0))
        sparse = Problem(full.robots, full.tasks, legs)
        a, b = Schedule(full, queues), Schedule(sparse, queues)
        assert b.end == pytest.approx(a.end) and b.start == pytest.approx(a.start)
        # one entry per leg (team-mates share legs), not the m x m matrix
        assert sum(len(row) for row in legs.from_node_rows) <= sum(map(len, queues))

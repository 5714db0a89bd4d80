"""Lower bounds: below every plan's objective, tight where the instance allows, and in
the allocation's explanation."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    EuclideanOracle,
    Objective,
    Problem,
    Robot,
    Task,
    allocate,
    assignment_bound,
    earliest_starts,
    lower_bound,
)
from tests.conftest import brute_force, random_problem

_BOUNDED = [Objective.TRAVEL, Objective.COMPLETION, Objective.MAKESPAN]


@pytest.mark.parametrize("objective", _BOUNDED)
@pytest.mark.parametrize(
    ("seed", "n", "m", "teams"),
    [(1, 2, 5, 0.0), (2, 3, 5, 0.3), (3, 3, 4, 0.5), (4, 3, 5, 0.6)],
)
def test_no_plan_beats_the_bound(
    objective: Objective, seed: int, n: int, m: int, teams: float
) -> None:
    """On instances small enough to enumerate, the optimum is at or above the bound."""
    p = random_problem(np.random.default_rng(seed), n, m, team_share=teams)
    assert lower_bound(p, objective) <= brute_force(p, objective) + 1e-9


def _staggered_team() -> Problem:
    """Three robots side by side, free at 0, 50 and 100 s, and one task for all."""
    robots = [Robot(f"r{i}", (float(i), 0.0), 50.0 * i) for i in range(3)]
    task = Task("lift", (1.0, 10.0), (1.0, 20.0), robots_required=3)
    return Problem.build(robots, [task], EuclideanOracle(1.0))


def test_the_team_bound_counts_waiting_for_the_last_member() -> None:
    """The robots free early wait for the last one: the team bound prices that wait
    exactly (here it is the optimum), where the plain assignment ignores it."""
    p = _staggered_team()
    plain = assignment_bound(p, np.full(1, -np.inf))
    team = assignment_bound(p)
    optimum = brute_force(p, Objective.TRAVEL)
    assert earliest_starts(p)[0] == pytest.approx(100.0 + np.hypot(1.0, 10.0))
    assert plain < optimum - 100.0  # 150 s of waiting left out
    assert team == pytest.approx(optimum)


def test_completion_bound_is_far_tighter_than_earliest_ends(
    rng: np.random.Generator,
) -> None:
    """With many tasks per robot, sharing the fleet's time (Smith's order) bounds the
    weighted completion well above each task's earliest end alone."""
    p = random_problem(rng, 4, 40, team_share=0.2)
    alone = float(p.weights @ (earliest_starts(p) + p.costs.carry))
    bound = lower_bound(p, Objective.COMPLETION)
    res = allocate(p, "tabu", Objective.COMPLETION, time_budget_s=0.2)
    assert 2.0 * alone < bound <= res.objectives.completion_s


def test_the_allocation_says_how_far_from_optimal_it_may_be(
    rng: np.random.Generator,
) -> None:
    """allocate() returns the bound, the gap, and says it in its reason."""
    p = random_problem(rng, 5, 30, team_share=0.2)
    res = allocate(p, "auto", Objective.TRAVEL, time_budget_s=0.1)
    assert res.bound_s is not None and res.gap is not None
    assert res.bound_s <= res.objectives.travel_s
    assert res.gap == pytest.approx(res.objectives.travel_s / res.bound_s - 1)
    assert f"{100 * res.gap:.1f}% above optimal" in res.reason

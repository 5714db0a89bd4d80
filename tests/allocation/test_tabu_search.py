"""Tabu search: never worse than its seed, valid plans, optimal on small instances."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    InvalidInput,
    MaxIterations,
    Objective,
    Schedule,
    TabuParams,
    contract_net,
    local_search,
    tabu_search,
)
from tests.conftest import brute_force, random_problem


@pytest.mark.parametrize("objective", list(Objective))
@pytest.mark.parametrize(
    ("seed", "n", "m", "teams"), [(1, 2, 5, 0.0), (2, 3, 5, 0.3), (3, 3, 4, 0.5)]
)
def test_reaches_the_brute_force_optimum(
    objective: Objective, seed: int, n: int, m: int, teams: float
) -> None:
    """On instances small enough to enumerate, Tabu finds the optimum."""
    problem = random_problem(np.random.default_rng(seed), n, m, team_share=teams)
    optimum = brute_force(problem, objective)
    res = tabu_search(problem, objective, stop=MaxIterations(300), seed=seed)
    assert res.objectives.of(objective) == pytest.approx(optimum, rel=1e-9)


@pytest.mark.parametrize("objective", list(Objective))
def test_never_worse_than_its_seed(
    objective: Objective, rng: np.random.Generator
) -> None:
    """From CNP or a deliberately bad seed, the result is never worse than the seed."""
    p = random_problem(rng, 6, 40, team_share=0.15)
    cnp = contract_net(p, objective)
    res = tabu_search(p, objective, cnp.plan, stop=MaxIterations(60))
    assert res.objectives.of(objective) <= cnp.objectives.of(objective) + 1e-9
    assert res.seed_objectives == cnp.objectives
    bad = [[] for _ in p.robots]
    for j, t in enumerate(p.tasks):
        for r in range(t.robots_required):
            bad[r].append(j)
    seed_value = Schedule(p, bad).value(objective)
    res = tabu_search(p, objective, bad, stop=MaxIterations(60))
    assert res.objectives.of(objective) < seed_value


def test_every_plan_visited_stays_valid(rng: np.random.Generator) -> None:
    """After every iteration the schedule still holds each task on L_j distinct robots,
    and its incrementally kept objectives equal a fresh evaluation."""
    from allocation.tabu_search import _Neighbourhood

    p = random_problem(rng, 5, 30, team_share=0.3)
    sched = Schedule(p, contract_net(p, "travel").schedule.queues)
    nb = _Neighbourhood(p, 64, np.random.default_rng(3))
    tabu = np.zeros((len(p.tasks), len(p.robots)), dtype=np.int64)
    for it in range(1, 80):
        moves = nb.step(sched, Objective.TRAVEL, tabu, it, -np.inf, 6, 2)
        for t, r_from, _ in moves:
            tabu[t, r_from] = it + 5
        fresh = Schedule(p, sched.queues)  # raises InvalidPlan if anything broke
        assert sched.objectives.as_dict() == pytest.approx(fresh.objectives.as_dict())


def test_deterministic_for_a_seed(rng: np.random.Generator) -> None:
    """Same seed and iteration budget, same plan, with neighbourhood blocks too."""
    p = random_problem(rng, 8, 60, team_share=0.1)
    params = TabuParams(block=20)
    a = tabu_search(p, "completion", params=params, stop=MaxIterations(40), seed=5)
    b = tabu_search(p, "completion", params=params, stop=MaxIterations(40), seed=5)
    assert a.plan == b.plan and a.iterations == b.iterations == 40


def test_local_search_is_one_iteration(rng: np.random.Generator) -> None:
    """The simplified local search (§3.3.4) runs exactly one iteration."""
    p = random_problem(rng, 4, 20)
    res = local_search(p, "travel")
    assert res.iterations == 1
    assert res.objectives.travel_s <= res.seed_objectives.travel_s


def test_tabu_improves_cnp_on_a_mid_size_instance(rng: np.random.Generator) -> None:
    """On 10 x 40 the search finds a plan clearly better than CNP under travel."""
    p = random_problem(rng, 10, 40)
    res = tabu_search(p, "travel", stop=MaxIterations(150))
    assert res.objectives.travel_s < 0.97 * res.seed_objectives.travel_s


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tenure": -1}, "tenure"),
        ({"candidates": 0}, "candidates"),
        ({"extra_moves": -2}, "extra_moves"),
        ({"block": 0}, "block"),
    ],
)
def test_bad_params(kwargs: dict, field: str) -> None:
    """TabuParams validates each knob, naming it."""
    with pytest.raises(InvalidInput, match=field):
        TabuParams(**kwargs)

"""The CP-SAT reference of bench/allocation.py: the brute-force optimum on instances
small enough to enumerate, plans valid on larger ones."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest

from allocation import InvalidInput, Objective, Schedule
from tests.conftest import bench_module, brute_force, random_problem


def _reference() -> ModuleType:
    return bench_module("cpsat_reference")


@pytest.mark.parametrize(
    "objective", [Objective.TRAVEL, Objective.COMPLETION, Objective.MAKESPAN]
)
@pytest.mark.parametrize(("seed", "teams"), [(2, 0.3), (3, 0.5), (4, 0.6)])
def test_proves_the_brute_force_optimum(
    objective: Objective, seed: int, teams: float
) -> None:
    """Team-mates start together, waiting is priced: the same optimum as enumeration."""
    p = random_problem(np.random.default_rng(seed), 3, 4, team_share=teams)
    res = _reference().cpsat_reference(p, objective, 20.0, scale=1000.0)
    assert res.optimal
    assert res.objectives.of(objective) == pytest.approx(
        brute_force(p, objective), rel=1e-3
    )


def test_plans_hold_every_task_on_distinct_robots(rng: np.random.Generator) -> None:
    """A larger instance within a short limit still yields a valid plan."""
    p = random_problem(rng, 4, 12, team_share=0.3)
    res = _reference().cpsat_reference(p, Objective.TRAVEL, 2.0)
    assert res.queues is not None
    assert Schedule(p, res.queues).objectives == res.objectives
    assert res.bound <= res.objectives.travel_s + 1e-6


def test_refuses_what_the_model_leaves_out(rng: np.random.Generator) -> None:
    """Lateness is not in the model: it says so, naming the field."""
    p = random_problem(rng, 2, 3)
    with pytest.raises(InvalidInput, match="objective"):
        _reference().cpsat_reference(p, Objective.LATENESS, 1.0)

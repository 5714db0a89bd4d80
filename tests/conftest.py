"""Shared fixtures: small named problems, a seeded random generator, and the optimum
of an instance small enough to enumerate."""

from __future__ import annotations

import importlib.util
import itertools
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from allocation import (
    EuclideanOracle,
    InvalidPlan,
    Objective,
    Problem,
    Robot,
    Schedule,
    Task,
)


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, so every random test is repeatable."""
    return np.random.default_rng(12345)


def random_problem(
    rng: np.random.Generator,
    n: int,
    m: int,
    team_share: float = 0.0,
    size: float = 50.0,
) -> Problem:
    """``n`` robots, ``m`` tasks uniform in a ``size`` square, straight-line travel."""
    robots = [
        Robot(f"r{i}", tuple(rng.uniform(0, size, 2)), float(rng.uniform(0, 3)))
        for i in range(n)
    ]
    tasks = []
    for j in range(m):
        team = n >= 2 and rng.random() < team_share
        tasks.append(
            Task(
                f"t{j}",
                tuple(rng.uniform(0, size, 2)),
                tuple(rng.uniform(0, size, 2)),
                robots_required=int(rng.integers(2, min(3, n) + 1)) if team else 1,
                priority=int(rng.integers(0, 101)),
            )
        )
    return Problem.build(robots, tasks, EuclideanOracle(1.0))


@pytest.fixture
def two_robots_three_tasks() -> Problem:
    """Two robots on a line and three tasks, one of them for both robots."""
    robots = [Robot("a", (0.0, 0.0)), Robot("b", (10.0, 0.0))]
    tasks = [
        Task("solo", (0.0, 1.0), (0.0, 2.0)),
        Task("team", (5.0, 0.0), (5.0, 5.0), robots_required=2),
        Task("far", (20.0, 0.0), (20.0, 3.0), priority=90),
    ]
    return Problem.build(robots, tasks, EuclideanOracle(1.0))


def brute_force(problem: Problem, objective: Objective) -> float:
    """The optimum by enumerating every assignment and every queue order."""
    m, n = len(problem.tasks), len(problem.robots)
    choices = [
        list(itertools.combinations(range(n), t.robots_required)) for t in problem.tasks
    ]
    best = np.inf
    for teams in itertools.product(*choices):
        held: list[list[int]] = [[] for _ in range(n)]
        for j, team in enumerate(teams):
            for r in team:
                held[r].append(j)
        for orders in itertools.product(*(itertools.permutations(h) for h in held)):
            try:
                value = Schedule(problem, [list(o) for o in orders]).value(objective)
            except InvalidPlan:
                continue
            best = min(best, value)
    assert m == 0 or np.isfinite(best)
    return float(best)


def bench_module(name: str) -> ModuleType:
    """``bench/<name>.py`` as a module (bench/ is not a package), loaded once."""
    key = f"bench_{name}"
    if key in sys.modules:
        return sys.modules[key]
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(key, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[key] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module

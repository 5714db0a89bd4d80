"""Shared fixtures: small named problems and a seeded random generator."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import EuclideanOracle, Problem, Robot, Task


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

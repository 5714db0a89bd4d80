"""Values of the allocation problem refuse malformed input, naming the field."""

from __future__ import annotations

import math

import pytest

from allocation import (
    EuclideanOracle,
    InfeasibleTask,
    InvalidInput,
    Objective,
    Plan,
    Problem,
    Robot,
    Task,
    priority_weight,
)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"id": ""}, "task.id"),  # empty id
        ({"pickup": (1.0,)}, "pickup: expected two numbers"),  # one coordinate
        ({"dropoff": (math.nan, 1.0)}, "dropoff: coordinates must be finite"),  # NaN
        ({"robots_required": 0}, "robots_required: must be at least 1"),  # no robots
        ({"robots_required": 1.5}, "robots_required: must be an integer"),  # fraction
        ({"priority": 101}, "priority: must be between 0 and 100"),  # above range
        ({"priority": True}, "priority: must be an integer"),  # bool is not a priority
        ({"release_time": -1.0}, "release_time"),  # before the clock starts
    ],
)
def test_bad_task_fields(kwargs: dict, message: str) -> None:
    """Each malformed field raises InvalidInput naming it."""
    fields = {"id": "t", "pickup": (0.0, 0.0), "dropoff": (1.0, 1.0), **kwargs}
    with pytest.raises(InvalidInput, match=message):
        Task(**fields)


def test_bad_robot_fields() -> None:
    """A robot needs an id, a finite position and a finite free time."""
    with pytest.raises(InvalidInput, match=r"robot\.id"):
        Robot("", (0.0, 0.0))
    with pytest.raises(InvalidInput, match="position"):
        Robot("r", (math.inf, 0.0))
    with pytest.raises(InvalidInput, match="available_at"):
        Robot("r", (0.0, 0.0), math.nan)


def test_team_larger_than_the_fleet_is_infeasible() -> None:
    """A task needing more robots than exist names the task and both numbers."""
    robots = [Robot("a", (0, 0)), Robot("b", (1, 0))]
    with pytest.raises(
        InfeasibleTask, match="task 'big': needs 3 robots but the fleet has 2"
    ):
        Problem.build(
            robots, [Task("big", (0, 0), (1, 1), robots_required=3)], EuclideanOracle()
        )


def test_duplicate_ids_are_refused() -> None:
    """Robot and task ids must be unique within a problem."""
    t = Task("t", (0, 0), (1, 1))
    with pytest.raises(InvalidInput, match="robots: ids must be unique"):
        Problem.build([Robot("a", (0, 0)), Robot("a", (1, 1))], [t], EuclideanOracle())
    with pytest.raises(InvalidInput, match="tasks: ids must be unique"):
        Problem.build([Robot("a", (0, 0))], [t, t], EuclideanOracle())


def test_priority_weight_is_monotone_and_anchored() -> None:
    """Weight 1 at the default priority, doubling towards 100 and halving towards 0."""
    assert priority_weight(50) == 1.0
    assert priority_weight(100) == 2.0 and priority_weight(0) == 0.5
    assert all(priority_weight(p) < priority_weight(p + 1) for p in range(100))


def test_plan_is_immutable_and_compares_by_queues() -> None:
    """Plans with the same queues are equal; their queues cannot be changed."""
    a = Plan({"r1": ("t1", "t2"), "r2": ()})
    assert a == Plan({"r1": ["t1", "t2"], "r2": []})
    assert a.robots_of("t2") == ("r1",)
    with pytest.raises(TypeError):
        a.queues["r1"] = ()  # type: ignore[index]


def test_objective_names() -> None:
    """The four objectives are selectable by name."""
    assert {o.value for o in Objective} == {
        "travel",
        "makespan",
        "completion",
        "lateness",
    }

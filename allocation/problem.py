"""Values of the allocation problem (thesis §3.2): robots, tasks, plans, objectives."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from types import MappingProxyType

from allocation.errors import InvalidInput

__all__ = [
    "LATENESS_TIE",
    "Objective",
    "Objectives",
    "Plan",
    "Robot",
    "Task",
    "priority_weight",
]

LATENESS_TIE = 1e-3
"""Weight of completion time in the ``lateness`` objective: it breaks ties only."""

Point = tuple[float, float]


def _point(value: Iterable[float], name: str) -> Point:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name}: expected two numbers") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InvalidInput(f"{name}: coordinates must be finite")
    return (x, y)


def priority_weight(priority: int) -> float:
    """Weight of a task in the ``completion`` objective: 0.5 at 0, 1 at 50, 2 at 100."""
    return float(2.0 ** ((priority - 50) / 50.0))


@dataclass(frozen=True)
class Robot:
    """A robot as the allocator sees it: where it is free next, and from when (s);
    ``teams`` False for one that only works alone (a vehicle another controller
    drives cannot hold a formation)."""

    id: str
    position: Point
    available_at: float = 0.0
    teams: bool = True

    def __post_init__(self) -> None:
        if not self.id:
            raise InvalidInput("robot.id: must not be empty")
        object.__setattr__(
            self, "position", _point(self.position, f"robot {self.id}.position")
        )
        if not math.isfinite(self.available_at):
            raise InvalidInput(f"robot {self.id}.available_at: must be finite")


@dataclass(frozen=True)
class Task:
    """A pick-and-drop task needing ``robots_required`` robots (L_j in Eq. 3.2)."""

    id: str
    pickup: Point
    dropoff: Point
    robots_required: int = 1
    priority: int = 50
    release_time: float = 0.0
    deadline: float | None = None

    def __post_init__(self) -> None:
        if not self.id:
            raise InvalidInput("task.id: must not be empty")
        if self.deadline is not None and not math.isfinite(self.deadline):
            raise InvalidInput(f"task {self.id}.deadline: must be finite")
        object.__setattr__(
            self, "pickup", _point(self.pickup, f"task {self.id}.pickup")
        )
        object.__setattr__(
            self, "dropoff", _point(self.dropoff, f"task {self.id}.dropoff")
        )
        if isinstance(self.robots_required, bool) or not isinstance(
            self.robots_required, int
        ):
            raise InvalidInput(f"task {self.id}.robots_required: must be an integer")
        if self.robots_required < 1:
            raise InvalidInput(f"task {self.id}.robots_required: must be at least 1")
        if isinstance(self.priority, bool) or not isinstance(self.priority, int):
            raise InvalidInput(f"task {self.id}.priority: must be an integer")
        if not 0 <= self.priority <= 100:
            raise InvalidInput(f"task {self.id}.priority: must be between 0 and 100")
        if not (math.isfinite(self.release_time) and self.release_time >= 0):
            raise InvalidInput(f"task {self.id}.release_time: must be finite and >= 0")

    @property
    def weight(self) -> float:
        """Weight of this task in the ``completion`` objective (priority_weight)."""
        return priority_weight(self.priority)


class Objective(StrEnum):
    """What a plan minimises.

    ``travel``: Eq. 3.4, the sum over robots of travel to each pickup, carry to its
    dropoff, and waiting for team-mates. ``makespan``: when the last task ends.
    ``completion``: the priority-weighted sum of task completion times.
    ``lateness``: the priority-weighted tardiness (how far each task ends past its
    deadline), with completion times as the tie-break (``LATENESS_TIE``).
    """

    TRAVEL = "travel"
    MAKESPAN = "makespan"
    COMPLETION = "completion"
    LATENESS = "lateness"


@dataclass(frozen=True)
class Objectives:
    """The objectives of one plan, in seconds (times from the plan's origin);
    ``lateness_s`` is the weighted tardiness alone."""

    travel_s: float
    completion_s: float
    makespan_s: float
    lateness_s: float = 0.0

    def of(self, objective: Objective) -> float:
        """The value of ``objective``."""
        objective = Objective(objective)
        if objective is Objective.LATENESS:
            return self.lateness_s + LATENESS_TIE * self.completion_s
        return {
            Objective.TRAVEL: self.travel_s,
            Objective.COMPLETION: self.completion_s,
            Objective.MAKESPAN: self.makespan_s,
        }[objective]

    def as_dict(self) -> dict[str, float]:
        """``{"travel_s": ..., "completion_s": ..., "makespan_s": ...,
        "lateness_s": ...}``."""
        return {
            "travel_s": self.travel_s,
            "completion_s": self.completion_s,
            "makespan_s": self.makespan_s,
            "lateness_s": self.lateness_s,
        }


@dataclass(frozen=True)
class Plan:
    """Each robot's ordered queue of task ids; a team task is in every member's."""

    queues: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        frozen = {r: tuple(q) for r, q in self.queues.items()}
        object.__setattr__(self, "queues", MappingProxyType(frozen))

    def queue(self, robot_id: str) -> tuple[str, ...]:
        """The queue of ``robot_id`` (empty if it has none)."""
        return self.queues.get(robot_id, ())

    def robots_of(self, task_id: str) -> tuple[str, ...]:
        """The robots whose queues hold ``task_id``."""
        return tuple(r for r, q in self.queues.items() if task_id in q)

    def as_dict(self) -> dict[str, list[str]]:
        """Plain ``{robot: [task, ...]}`` for JSON."""
        return {r: list(q) for r, q in self.queues.items()}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Plan) and dict(self.queues) == dict(other.queues)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self.queues.items())))

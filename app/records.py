"""What a run keeps of each task (its status, robots, times, deadline and
warnings) and the pace it learns from them."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

__all__ = ["FINAL", "OPEN", "Pace", "TaskRecord", "TaskStatus"]


class TaskStatus(StrEnum):
    """Where a task stands: ``pending`` until its release time (scenario runs only),
    then queued, assigned, in progress, and one of the final three (or, in a scenario
    run that hit its time limit, ``unfinished``)."""

    PENDING = "pending"
    QUEUED = "queued"
    ASSIGNED = "assigned"
    IN_PROGRESS = "in_progress"
    COMPLETED = "completed"
    FAILED = "failed"
    CANCELED = "canceled"
    UNFINISHED = "unfinished"  # a scenario run's time limit passed first


FINAL = (TaskStatus.COMPLETED, TaskStatus.FAILED, TaskStatus.CANCELED)
"""Statuses a task never leaves."""


OPEN = (TaskStatus.QUEUED, TaskStatus.ASSIGNED)  # released, waiting to start


@dataclass
class TaskRecord:
    """One task's life in a run."""

    id: str
    status: TaskStatus = TaskStatus.PENDING
    robots: tuple[str, ...] = ()
    started_at: float | None = None
    ended_at: float | None = None
    estimated_s: float | None = None
    free_flow_s: float | None = None
    reason: str = ""
    attempts: int = 0
    phase: str | None = None
    phases: list[tuple[float, str]] = field(default_factory=list)
    deadline: float | None = None
    at_risk_since: float | None = None  # when task.at_risk last fired, if it holds
    at_risk_first: float | None = None  # when it first fired

    @property
    def lateness_s(self) -> float | None:
        """How far past its deadline it ended (0 on time; None: no deadline or
        not ended)."""
        if self.deadline is None or self.ended_at is None:
            return None
        return max(0.0, self.ended_at - self.deadline)

    @property
    def actual_s(self) -> float | None:
        """Seconds from the start of its last attempt to its end."""
        if self.started_at is None or self.ended_at is None:
            return None
        return self.ended_at - self.started_at


@dataclass
class Pace:
    """How much longer tasks take than the free-flow oracle says, learned from the
    tasks completed lately (an exponential average of actual / free-flow time): the
    congestion the estimates then allow for. ``weight`` is a new task's share."""

    factor: float = 1.0
    weight: float = 0.1
    low: float = 0.5
    high: float = 4.0

    def learn(self, actual_s: float, free_flow_s: float) -> None:
        """One completed task's actual and free-flow seconds."""
        if free_flow_s > 0 and actual_s > 0:
            ratio = min(self.high, max(self.low, actual_s / free_flow_s))
            self.factor += self.weight * (ratio - self.factor)

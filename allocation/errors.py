"""Errors of the allocation library: one root, subclasses that say what and why."""

from __future__ import annotations


class AllocationError(ValueError):
    """Root of every error raised by ``allocation``."""


class InvalidInput(AllocationError):
    """A robot, task or parameter value that is malformed (names the field)."""


class InfeasibleTask(AllocationError):
    """A task no plan can serve, e.g. a team larger than the fleet."""

    def __init__(self, task_id: str, reason: str) -> None:
        self.task_id = task_id
        self.reason = reason
        super().__init__(f"task {task_id!r}: {reason}")


class InvalidPlan(AllocationError):
    """A plan whose queues do not serve every task with its robots, or deadlock."""

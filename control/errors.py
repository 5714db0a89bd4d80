"""Errors of the control library: one root, subclasses that say why."""

from __future__ import annotations


class ControlError(ValueError):
    """Root of every error raised by ``control``."""


class InvalidShape(ControlError):
    """A formation graph that is flexible, or distances no shape can have."""


class SolverFailure(ControlError):
    """The QP solver could not produce a usable command (the status says why)."""

    def __init__(self, level: str, status: str) -> None:
        self.level = level
        self.status = status
        super().__init__(f"level {level!r}: solver status {status}")

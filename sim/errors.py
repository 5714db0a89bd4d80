"""Errors of the simulated world: one root, subclasses that carry what went wrong."""

from __future__ import annotations


class SimError(ValueError):
    """Root of every error raised by ``sim``."""


class ScenarioError(SimError):
    """A scenario file that cannot be read or is malformed.

    ``problems`` lists ``(field, reason)`` pairs, the field as a dotted path such as
    ``tasks[2].pickup``.
    """

    def __init__(self, source: str, problems: list[tuple[str, str]]) -> None:
        self.source = source
        self.problems = problems
        lines = "; ".join(
            f"{field}: {reason}" if field else reason for field, reason in problems
        )
        super().__init__(f"{source}: {lines}")


class MapError(SimError):
    """A point that is off the map, inside a rack, too close to one, or unreachable."""

    def __init__(
        self, point: tuple[float, float], reason: str, what: str = "point"
    ) -> None:
        self.point = (float(point[0]), float(point[1]))
        self.reason = reason
        self.what = what
        super().__init__(f"{what} ({self.point[0]:g}, {self.point[1]:g}) {reason}")

"""Which parking place each idle robot holds (see :mod:`~.parking`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.scenario import Scenario

__all__ = ["Parking"]


@dataclass
class Parking:
    """The parking places ``(k, 2)`` and which robot (by index) holds each."""

    places: np.ndarray
    claims: dict[int, int] = field(default_factory=dict)  # robot -> place
    idle_since: dict[int, float] = field(default_factory=dict)
    sent_at: dict[int, float] = field(default_factory=dict)  # last drive there

    @classmethod
    def of(cls, scenario: Scenario) -> Parking:
        """The scenario's parking places."""
        pts = [(loc.x, loc.y) for loc in scenario.locations if loc.kind == "parking"]
        return cls(np.array(pts, dtype=float).reshape(-1, 2))

    def place_of(self, robot: int, here: np.ndarray) -> np.ndarray | None:
        """The robot's place: the one it holds, else the nearest free one (now
        its); None when every place is taken."""
        mine = self.claims.get(robot)
        if mine is None and len(self.places):
            used = set(self.claims.values())
            d = np.hypot(*(self.places - here).T)
            for k in np.argsort(d):
                if int(k) not in used:
                    mine = self.claims[robot] = int(k)
                    break
        return None if mine is None else self.places[mine]

    def release(self, robot: int) -> None:
        """The robot has work: its place is free for others."""
        self.claims.pop(robot, None)
        self.idle_since.pop(robot, None)

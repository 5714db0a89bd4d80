"""What is near each robot this tick, found once for the whole fleet: other robots
through a k-d tree, rack faces through the map's grid hash (:mod:`sim.neighbours`).
The fleet step, the teams and recovery all read it instead of all-pairs distances."""

from __future__ import annotations

import numpy as np

from sim.neighbours import RackIndex, pairs_within, within

__all__ = ["Surroundings"]


class Surroundings:
    """Robot pairs closer than ``reach`` (centre to centre) and racks closer than the
    index's reach to each control point, as flat arrays sorted by robot."""

    def __init__(
        self,
        centres: np.ndarray,
        points: np.ndarray,
        racks: RackIndex,
        reach: float,
    ) -> None:
        self.centres = centres
        self.points = points
        self.reach = reach
        self.robot_i, self.robot_j, self.robot_d = pairs_within(centres, reach)
        self.rack_owner, _, self.rack_pts, self.rack_d = racks.near(points)
        n = len(centres)
        self._robot_at = np.searchsorted(self.robot_i, np.arange(n + 1))
        self._rack_at = np.searchsorted(self.rack_owner, np.arange(n + 1))

    def robots_within(self, k: int, radius: float) -> np.ndarray:
        """Other robots whose centre is closer than ``radius`` to robot ``k``'s."""
        if radius > self.reach:
            found = within(self.centres, self.centres[k], radius)
            return found[found != k]
        a, b = self._robot_at[k], self._robot_at[k + 1]
        return self.robot_j[a:b][self.robot_d[a:b] < radius]

    def racks_of(self, k: int, radius: float) -> np.ndarray:
        """The closest points ``(m, 2)`` of racks closer than ``radius`` to robot
        ``k``'s control point (``radius`` at most the index's reach)."""
        a, b = self._rack_at[k], self._rack_at[k + 1]
        return self.rack_pts[a:b][self.rack_d[a:b] < radius]

    def robots_near(
        self, pts: np.ndarray, radius: float, rows: list[int]
    ) -> np.ndarray:
        """Robots not in ``rows`` whose centre is closer than ``radius`` to one of
        ``pts`` ``(m, 2)`` (a team's control points), ascending."""
        q = np.asarray(pts, dtype=float).reshape(-1, 2)
        c = self.centres
        d = np.hypot(c[:, None, 0] - q[:, 0], c[:, None, 1] - q[:, 1])
        hit = (d < radius).any(axis=1)
        hit[rows] = False
        return np.flatnonzero(hit)

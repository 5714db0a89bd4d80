"""What robots have sensed, drawn into the planners' grids: the fleet's and one per
team footprint, each an inflated copy of the map (thesis "future work": a planner
that knows the formation's footprint)."""

from __future__ import annotations

import numpy as np

from control import Formation, offset_points
from sim.executor.state import Fleet, reach
from sim.planning import Planner, team_warehouse
from sim.sensing import closest_points
from sim.warehouse import Warehouse

__all__ = ["SensedMap"]


class SensedMap:
    """The fleet planner, the team planners, and every obstacle point drawn in them.

    ``obstacles`` holds the indices of the scenario's unmapped obstacles some robot
    has come within sensing range of.
    """

    def __init__(self, warehouse: Warehouse) -> None:
        self.warehouse = warehouse
        self.planner = Planner(warehouse)
        self.obstacles: set[int] = set()
        self._team_planners: dict[float, Planner] = {}
        self._point_cells: dict[float, set[int]] = {}  # by inflation, cells drawn
        self._seen_points: list[np.ndarray] = []

    def sense(self, fleet: Fleet, range_m: float) -> list[np.ndarray]:
        """Closest obstacle points per robot within ``range_m``, in the robot's own
        (estimated) frame; what is new is drawn into every planner."""
        world = fleet.world
        out = [np.zeros((0, 2))] * len(fleet.robots)
        if not world.obstacles:
            return out
        true_pts = world.points
        if not world.shapes.within(true_pts, range_m).any():
            return out
        closest, dist = closest_points(true_pts, world.shapes)
        near = dist < range_m
        seeing = np.flatnonzero(near.any(axis=1)).tolist()
        if not seeing:
            return out
        shift = offset_points(fleet.estimate, fleet.model.offset) - true_pts
        for k in seeing:
            out[k] = closest[k][near[k]] + shift[k]
        self._draw(np.vstack([out[k] for k in seeing]))
        self.obstacles.update(np.flatnonzero(near.any(axis=0)).tolist())
        return out

    def _draw(self, pts: np.ndarray) -> None:
        planners = [self.planner, *self._team_planners.values()]
        for pl in planners:
            res = pl.warehouse.resolution / 2
            inflation = pl.warehouse.inflation
            cells = (
                (pts[:, 0] / res).astype(np.int64) * 100000
                + (pts[:, 1] / res).astype(np.int64)
            ).tolist()
            drawn = self._point_cells.setdefault(inflation, set())
            if drawn.issuperset(cells):
                continue  # the usual tick: robots see what they saw
            new = []
            for k, cell in enumerate(cells):
                if cell not in drawn:
                    drawn.add(cell)
                    new.append(k)
            if new:
                pl.add_points(pts[new])
                if pl is self.planner:
                    self._seen_points.append(pts[new])

    def team_planner(self, formation: Formation) -> Planner:
        """The planner for a shape's footprint (one per reach, made on first use with
        everything sensed so far)."""
        key = round(reach(formation), 3)
        pl = self._team_planners.get(key)
        if pl is None:
            wh = team_warehouse(
                self.warehouse, formation.offsets, self.warehouse.inflation
            )
            pl = Planner(wh)
            if self._seen_points:
                pl.add_points(np.vstack(self._seen_points))
            self._team_planners[key] = pl
        return pl

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """How far each point is inside free space of the fleet grid (negative:
        blocked)."""
        return np.where(self.free(points), 0.0, -1.0)

    def free(self, points: np.ndarray) -> np.ndarray:
        """Whether each point lies in free space of the fleet grid, sensed obstacles
        included ``(m,)`` bool."""
        return self.planner.free_at(points)

"""The floor as a graph for planning in space and time.

Vertices are the free cells of the planning grid (``iy * nx + ix``, as
:class:`sim.warehouse.Warehouse` numbers them); a step moves to one of the four
neighbours or waits. One-way lanes drop the moves against their direction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim.warehouse import Warehouse

__all__ = ["FloorGraph", "Footprint", "corner_cells"]

Rect = tuple[float, float, float, float]
Footprint = float | tuple[tuple[int, int], ...]
"""What an agent covers about its cell: a disc of that many cells' radius, or the
cells at those ``(dx, dy)`` offsets (a team's shape)."""


@dataclass(frozen=True, eq=False)
class FloorGraph:
    """Free cells of a ``(ny, nx)`` grid of ``resolution`` m, 4-connected (with
    ``diagonal``, 8-connected where both cells beside a diagonal are free too),
    less the directed moves in ``blocked``."""

    free: np.ndarray
    resolution: float
    blocked: frozenset[tuple[int, int]] = frozenset()
    diagonal: bool = False
    _adjacent: tuple[tuple[int, ...], ...] = field(init=False, repr=False)
    _into: tuple[tuple[int, ...], ...] = field(init=False, repr=False)
    _reverse: csr_matrix = field(init=False, repr=False)
    _distances: dict[int, np.ndarray] = field(init=False, repr=False)
    _distance_lists: dict[int, list[float]] = field(init=False, repr=False)
    _nx: int = field(init=False, repr=False)
    _ny: int = field(init=False, repr=False)
    _flat: tuple[bool, ...] = field(init=False, repr=False)
    _centres: tuple[tuple[float, float], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        ny, nx = self.free.shape
        flat = self.free.ravel()
        adjacent: list[tuple[int, ...]] = []
        for u in range(nx * ny):
            if not flat[u]:
                adjacent.append(())
                continue
            iy, ix = divmod(u, nx)
            out = []
            steps = _STEPS8 if self.diagonal else _STEPS4
            for dx, dy in steps:
                jx, jy = ix + dx, iy + dy
                if 0 <= jx < nx and 0 <= jy < ny:
                    v = jy * nx + jx
                    if not flat[v] or (u, v) in self.blocked:
                        continue
                    if dx and dy and not (flat[iy * nx + jx] and flat[jy * nx + ix]):
                        continue  # no cutting a corner past a blocked cell
                    out.append(v)
            adjacent.append(tuple(out))
        into: list[list[int]] = [[] for _ in range(nx * ny)]
        for u, outs in enumerate(adjacent):
            for v in outs:
                into[v].append(u)
        object.__setattr__(self, "_adjacent", tuple(adjacent))
        object.__setattr__(self, "_into", tuple(tuple(u) for u in into))
        # the moves reversed, as a sparse matrix: breadth first search from a goal
        # in it (in C) gives every cell's moves to the goal
        src = [v for v, us in enumerate(into) for _ in us]
        dst = [u for us in into for u in us]
        object.__setattr__(
            self,
            "_reverse",
            csr_matrix((np.ones(len(src)), (src, dst)), shape=(nx * ny, nx * ny)),
        )
        object.__setattr__(self, "_distances", {})
        object.__setattr__(self, "_distance_lists", {})
        # read on every move the planner and executor look at: kept as plain Python
        object.__setattr__(self, "_nx", nx)
        object.__setattr__(self, "_ny", ny)
        object.__setattr__(self, "_flat", tuple(bool(f) for f in flat))
        res = self.resolution
        object.__setattr__(
            self,
            "_centres",
            tuple(
                ((u % nx + 0.5) * res, (u // nx + 0.5) * res) for u in range(nx * ny)
            ),
        )

    @classmethod
    def from_warehouse(cls, warehouse: Warehouse) -> FloorGraph:
        """The warehouse's grid (cells a robot's centre may occupy)."""
        return cls(np.array(warehouse.free, dtype=bool), warehouse.resolution)

    @property
    def nx(self) -> int:
        """Cells across."""
        return self._nx

    @property
    def ny(self) -> int:
        """Cells up."""
        return self._ny

    def is_free(self, cell: int) -> bool:
        """Whether ``cell`` is a vertex."""
        return self._flat[cell]

    def corners(self, u: int, v: int) -> tuple[int, ...]:
        """The two cells beside a diagonal move ``u -> v`` (:func:`corner_cells`)."""
        return corner_cells(u, v, self.nx)

    @property
    def adjacency(self) -> tuple[tuple[int, ...], ...]:
        """Every cell's :meth:`neighbours`, indexed by cell (for hot loops)."""
        return self._adjacent

    def neighbours(self, cell: int) -> tuple[int, ...]:
        """Cells one move away."""
        return self._adjacent[cell]

    def center(self, cell: int) -> tuple[float, float]:
        """The cell's centre (m)."""
        return self._centres[cell]

    def cell_at(self, point: Sequence[float]) -> int | None:
        """The free cell holding ``point`` (m), None off the map or on a blocked one."""
        ix = int(point[0] / self.resolution)
        iy = int(point[1] / self.resolution)
        if not (0 <= ix < self.nx and 0 <= iy < self.ny):
            return None
        cell = iy * self.nx + ix
        return cell if self.is_free(cell) else None

    def disc(self, cell: int, radius: Footprint) -> tuple[int, ...]:
        """The cells an agent at ``cell`` covers: those whose centres lie within
        ``radius`` cells of its centre, or at the offsets ``radius`` lists."""
        if isinstance(radius, tuple):
            return _shape(self.nx, self.ny, cell, radius)
        return _disc(self.nx, self.ny, cell, radius)

    def distances_to(self, goal: int) -> np.ndarray:
        """Moves from every cell to ``goal`` (``inf`` where it cannot be reached),
        along the moves the graph allows (breadth first, backwards; cached)."""
        cache = self._distances
        if goal not in cache:
            if len(cache) > 256:
                cache.clear()
            cache[goal] = dijkstra(
                self._reverse, directed=True, indices=goal, unweighted=True
            )
        return cache[goal]

    def distance_list(self, goal: int) -> list[float]:
        """:meth:`distances_to` as a plain list, for searches that read it cell by
        cell (cached with it)."""
        cache = self._distance_lists
        got = cache.get(goal)
        if got is None:
            if len(cache) > 256:
                cache.clear()
            got = cache[goal] = self.distances_to(goal).tolist()
        return got

    def one_way(self, rect: Rect, direction: tuple[int, int]) -> FloorGraph:
        """The same floor with moves against ``direction`` (``(1, 0)`` is +x) removed
        for cells whose centre lies in ``rect`` ``[x_min, y_min, x_max, y_max]``."""
        dx, dy = direction
        if (abs(dx), abs(dy)) not in ((1, 0), (0, 1)):
            raise ValueError(
                f"one-way direction must be one axis step, got {direction}"
            )
        x0, y0, x1, y1 = rect
        against = set(self.blocked)
        for u in range(self.nx * self.ny):
            x, y = self.center(u)
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                continue
            uy, ux = divmod(u, self.nx)
            for v in self.neighbours(u):
                vy, vx = divmod(v, self.nx)
                if (vx - ux) * dx + (vy - uy) * dy < 0:
                    against.add((u, v))
        return FloorGraph(self.free, self.resolution, frozenset(against), self.diagonal)


_STEPS4 = ((1, 0), (-1, 0), (0, 1), (0, -1))
_STEPS8 = (*_STEPS4, (1, 1), (1, -1), (-1, 1), (-1, -1))


def corner_cells(u: int, v: int, nx: int) -> tuple[int, ...]:
    """The two cells beside a diagonal move ``u -> v`` on a grid ``nx`` cells wide
    (none for a straight one): a robot crossing passes closer to them than a cell
    apart."""
    uy, ux = divmod(u, nx)
    vy, vx = divmod(v, nx)
    if ux == vx or uy == vy:
        return ()
    return (uy * nx + vx, vy * nx + ux)


@lru_cache(maxsize=4096)
def _disc(nx: int, ny: int, cell: int, radius: float) -> tuple[int, ...]:
    iy, ix = divmod(cell, nx)
    r = int(radius)
    out = []
    for jy in range(max(0, iy - r), min(ny, iy + r + 1)):
        for jx in range(max(0, ix - r), min(nx, ix + r + 1)):
            if (jx - ix) ** 2 + (jy - iy) ** 2 <= radius * radius + 1e-9:
                out.append(jy * nx + jx)
    return tuple(out)


@lru_cache(maxsize=16384)
def _shape(
    nx: int, ny: int, cell: int, offsets: tuple[tuple[int, int], ...]
) -> tuple[int, ...]:
    iy, ix = divmod(cell, nx)
    return tuple(
        (iy + dy) * nx + ix + dx
        for dx, dy in offsets
        if 0 <= ix + dx < nx and 0 <= iy + dy < ny
    )

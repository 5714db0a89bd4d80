"""The known warehouse map as an occupancy grid, racks inflated by a robot's radius.

Cell ``(ix, iy)`` covers ``[ix*res, (ix+1)*res) x [iy*res, (iy+1)*res)``; cells are
numbered ``iy * nx + ix``. A cell is free when a disc of the inflation radius centred on
the cell centre touches no rack and stays inside the map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from sim.errors import MapError
from sim.scenario import MapSpec

__all__ = ["Warehouse", "grid_graph"]

Rect = tuple[float, float, float, float]


def _rect_distance(x: np.ndarray, y: np.ndarray, rect: Rect) -> np.ndarray:
    """Euclidean distance from points to an axis-aligned rectangle (0 inside)."""
    x0, y0, x1, y1 = rect
    dx = np.maximum(np.maximum(x0 - x, 0.0), x - x1)
    dy = np.maximum(np.maximum(y0 - y, 0.0), y - y1)
    return np.hypot(dx, dy)


def grid_graph(free: np.ndarray, resolution: float) -> csr_matrix:
    """8-connected graph of the free cells of a ``(ny, nx)`` grid, weights in metres.

    Diagonal moves need both orthogonal neighbours free, so paths never cut a corner.
    """
    ny, nx = free.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    weights: list[np.ndarray] = []

    def link(
        a_sl: tuple[slice, slice], b_sl: tuple[slice, slice], ok: np.ndarray, w: float
    ) -> None:
        a, b = idx[a_sl][ok], idx[b_sl][ok]
        rows.extend((a, b))
        cols.extend((b, a))
        weights.extend((np.full(a.size, w), np.full(a.size, w)))

    s = slice(None)
    # right and up neighbours
    link(
        (s, slice(0, nx - 1)), (s, slice(1, nx)), free[:, :-1] & free[:, 1:], resolution
    )
    link(
        (slice(0, ny - 1), s), (slice(1, ny), s), free[:-1, :] & free[1:, :], resolution
    )
    diag = resolution * math.sqrt(2.0)
    # up-right: (iy, ix) -> (iy+1, ix+1), needs (iy, ix+1) and (iy+1, ix)
    ok = free[:-1, :-1] & free[1:, 1:] & free[:-1, 1:] & free[1:, :-1]
    link((slice(0, ny - 1), slice(0, nx - 1)), (slice(1, ny), slice(1, nx)), ok, diag)
    # up-left: (iy, ix+1) -> (iy+1, ix)
    link((slice(0, ny - 1), slice(1, nx)), (slice(1, ny), slice(0, nx - 1)), ok, diag)
    r = np.concatenate(rows) if rows else np.empty(0, dtype=np.int64)
    c = np.concatenate(cols) if cols else np.empty(0, dtype=np.int64)
    w = np.concatenate(weights) if weights else np.empty(0)
    return csr_matrix((w, (r, c)), shape=(nx * ny, nx * ny))


class GridPruner:
    """:func:`grid_graph` with some free cells shut, cut from a grid's graph
    instead of built again: every edge that ends on a shut cell, or cuts the corner
    of one (a diagonal past it), weighs ``inf``, which a search never takes. Only
    the rows round the shut cells are looked at, so a path's own things to avoid
    (a few robots) cost a copy of the weights, not a new graph."""

    def __init__(self, graph: csr_matrix, nx: int) -> None:
        self.graph = graph
        row = np.repeat(np.arange(graph.shape[0]), np.diff(graph.indptr))
        col = graph.indices.astype(np.int64)
        ux, uy = row % nx, row // nx
        dx, dy = col % nx - ux, col // nx - uy
        diag = (dx != 0) & (dy != 0)
        # a diagonal needs both cells beside it: (ux+dx, uy) and (ux, uy+dy)
        self._row, self._col = row, col
        self._corner_a = np.where(diag, uy * nx + ux + dx, row)
        self._corner_b = np.where(diag, (uy + dy) * nx + ux, row)

    def _entries(self, rows: np.ndarray) -> np.ndarray:
        """The entry indices of ``rows``."""
        ptr = self.graph.indptr
        starts, lens = ptr[rows], ptr[rows + 1] - ptr[rows]
        offsets = np.repeat(starts - np.cumsum(lens) + lens, lens)
        return np.arange(int(lens.sum())) + offsets

    def without(self, blocked: np.ndarray) -> csr_matrix:
        """The graph with the cells ``blocked`` (flat bool, one per cell) shut."""
        g = self.graph
        cells = np.flatnonzero(blocked)
        if not len(cells):
            return g
        # a dropped edge starts on a shut cell or on a neighbour of one
        rows = np.union1d(cells, self._col[self._entries(cells)])
        e = self._entries(rows)
        kill = blocked[self._row[e]] | blocked[self._col[e]]
        kill |= blocked[self._corner_a[e]] | blocked[self._corner_b[e]]
        data = g.data.copy()
        data[e[kill]] = np.inf
        out = csr_matrix((data, g.indices, g.indptr), shape=g.shape, copy=False)
        out.has_sorted_indices = True
        return out


@dataclass(eq=False)
class Warehouse:
    """Occupancy grid of a map, with racks inflated by ``inflation`` metres.

    ``free`` is a boolean array of shape ``(ny, nx)``; ``component`` labels the
    8-connected free regions (-1 for blocked cells), so reachability is one comparison.
    """

    width: float
    height: float
    resolution: float
    racks: tuple[Rect, ...]
    inflation: float
    free: np.ndarray = field(init=False, repr=False)
    component: np.ndarray = field(init=False, repr=False)

    @classmethod
    def from_spec(cls, spec: MapSpec, inflation: float) -> Warehouse:
        """Grid of a scenario's map, racks and walls inflated by ``inflation`` (m)."""
        return cls(
            spec.width,
            spec.height,
            spec.resolution,
            tuple((r[0], r[1], r[2], r[3]) for r in spec.racks),
            inflation,
        )

    def __post_init__(self) -> None:
        if self.inflation < 0:
            raise ValueError("inflation must be >= 0")
        self.nx = max(1, math.ceil(self.width / self.resolution - 1e-9))
        self.ny = max(1, math.ceil(self.height / self.resolution - 1e-9))
        self._rect_array = np.array(self.racks, dtype=float).reshape(-1, 4)
        xs, ys = self.cell_centers()
        self.free = self._clearance_ok(xs, ys).reshape(self.ny, self.nx)
        self.component = self._label_components()
        self._cells: dict[tuple[float, float], int | str] = {}

    @property
    def n_cells(self) -> int:
        """Number of grid cells, ``nx * ny``."""
        return self.nx * self.ny

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres of every cell as flat arrays ``(x, y)`` in cell-index order
        (made once: read them, do not write)."""
        return self._centers

    @cached_property
    def _centers(self) -> tuple[np.ndarray, np.ndarray]:
        ix = np.arange(self.nx)
        iy = np.arange(self.ny)
        gx, gy = np.meshgrid((ix + 0.5) * self.resolution, (iy + 0.5) * self.resolution)
        return gx.ravel(), gy.ravel()

    def center_of(self, cell: int) -> tuple[float, float]:
        """Centre ``(x, y)`` of a cell index."""
        iy, ix = divmod(int(cell), self.nx)
        return ((ix + 0.5) * self.resolution, (iy + 0.5) * self.resolution)

    def clear(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether a disc of the inflation radius fits at each point (arrays)."""
        return self._clearance_ok(
            np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        )

    def _clearance_ok(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = self.inflation
        ok = (x >= r) & (x <= self.width - r) & (y >= r) & (y <= self.height - r)
        for rect in self.racks:
            ok &= _rect_distance(x, y, rect) > r
        return ok

    def _label_components(self) -> np.ndarray:
        graph = grid_graph(self.free, self.resolution)
        _, labels = connected_components(graph, directed=False)
        labels = labels.astype(np.int64)
        labels[~self.free.ravel()] = -1
        return labels

    def why_blocked(self, point: Sequence[float]) -> str | None:
        """Why a robot of radius ``inflation`` cannot stand at ``point``, or None."""
        x, y = float(point[0]), float(point[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return "is not a finite point"
        if not (0 <= x <= self.width and 0 <= y <= self.height):
            return f"is off the map (0..{self.width:g} x 0..{self.height:g})"
        if self.racks:
            rects = self._rect_array
            dx = np.maximum(np.maximum(rects[:, 0] - x, 0.0), x - rects[:, 2])
            dy = np.maximum(np.maximum(rects[:, 1] - y, 0.0), y - rects[:, 3])
            dist = np.hypot(dx, dy)
            k = int(np.argmin(dist))
            d = float(dist[k])
            if d == 0.0:
                return f"is inside rack {k}"
            if d <= self.inflation:
                return f"is {d:.2f} m from rack {k}, closer than the robot radius"
        r = self.inflation
        if not (r <= x <= self.width - r and r <= y <= self.height - r):
            return "is closer to the map's edge than the robot radius"
        return None

    def cell_of(self, point: Sequence[float], what: str = "point") -> int:
        """The free cell a robot standing at ``point`` occupies.

        A point that is free in continuous space but whose cell centre is blocked snaps
        to the nearest free cell within two cells. Raises :class:`MapError` otherwise.
        """
        x, y = float(point[0]), float(point[1])
        got = self._cells.get((x, y))
        if got is None:
            got = self._cell(x, y)
            if len(self._cells) >= 65_536:
                self._cells.clear()
            self._cells[(x, y)] = got
        if isinstance(got, str):
            raise MapError((point[0], point[1]), got, what)
        return got

    def _cell(self, x: float, y: float) -> int | str:
        """:meth:`cell_of` worked out: the cell, or why there is none. Tasks come
        and go between a few places, so it is remembered by point (the racks and
        the grid never change)."""
        reason = self.why_blocked((x, y))
        if reason is not None:
            return reason
        ix = min(int(x / self.resolution), self.nx - 1)
        iy = min(int(y / self.resolution), self.ny - 1)
        if self.free[iy, ix]:
            return iy * self.nx + ix
        best, best_d = -1, math.inf
        for jy in range(max(0, iy - 2), min(self.ny, iy + 3)):
            for jx in range(max(0, ix - 2), min(self.nx, ix + 3)):
                if self.free[jy, jx]:
                    cx, cy = (jx + 0.5) * self.resolution, (jy + 0.5) * self.resolution
                    d = math.hypot(cx - x, cy - y)
                    if d < best_d:
                        best, best_d = jy * self.nx + jx, d
        if best < 0:
            return "has no free grid cell nearby"
        return best

    def cells_of(self, points: np.ndarray, what: str = "point") -> np.ndarray:
        """:meth:`cell_of` for many points ``(n, 2)`` at once: the clear ones on a
        free cell in one pass, the rest (snapped, or the first bad one's
        :class:`MapError`) one by one."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        x, y = p[:, 0], p[:, 1]
        r = self.inflation
        with np.errstate(invalid="ignore"):
            ok = (x >= r) & (x <= self.width - r) & (y >= r) & (y <= self.height - r)
        if self.racks and len(p):
            rects = self._rect_array
            dx = np.maximum(
                np.maximum(rects[None, :, 0] - x[:, None], 0.0),
                x[:, None] - rects[None, :, 2],
            )
            dy = np.maximum(
                np.maximum(rects[None, :, 1] - y[:, None], 0.0),
                y[:, None] - rects[None, :, 3],
            )
            ok &= np.hypot(dx, dy).min(axis=1) > r
        ix = np.minimum(np.where(ok, x, 0.0) / self.resolution, self.nx - 1).astype(
            np.int64
        )
        iy = np.minimum(np.where(ok, y, 0.0) / self.resolution, self.ny - 1).astype(
            np.int64
        )
        ok &= self.free[iy, ix]
        out = iy * self.nx + ix
        for k in np.flatnonzero(~ok):
            out[k] = self.cell_of(p[k], what)
        return out

    def nearest_free(self, point: Sequence[float], within_m: float) -> int | None:
        """The free cell whose centre is nearest ``point``, within ``within_m``."""
        x, y = float(point[0]), float(point[1])
        k = math.ceil(within_m / self.resolution)
        ix = min(max(int(x / self.resolution), 0), self.nx - 1)
        iy = min(max(int(y / self.resolution), 0), self.ny - 1)
        y0, y1 = max(0, iy - k), min(self.ny, iy + k + 1)
        x0, x1 = max(0, ix - k), min(self.nx, ix + k + 1)
        free = self.free[y0:y1, x0:x1]
        if not free.any():
            return None
        jy, jx = np.nonzero(free)
        cx = (jx + x0 + 0.5) * self.resolution
        cy = (jy + y0 + 0.5) * self.resolution
        d = np.hypot(cx - x, cy - y)
        best = int(np.argmin(d))
        if d[best] > within_m:
            return None
        return int((jy[best] + y0) * self.nx + jx[best] + x0)

    def reachable(self, a: int, b: int) -> bool:
        """Whether free cells ``a`` and ``b`` lie in the same connected region."""
        return bool(self.component[a] >= 0 and self.component[a] == self.component[b])

"""Shortest paths and travel times on the warehouse grid (thesis §3.4.1, Eq. 3.9).

One Dijkstra search per source cell gives the distance to every cell; results are cached
by cell, so a batch of cost-matrix queries never searches twice from the same cell (the
thesis' pre-estimated cost matrix, §3.4.2). The predecessor tree is kept with it, so the
path between two points comes from the same search as its travel time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim.errors import MapError
from sim.warehouse import Warehouse

__all__ = ["TravelTimes", "grid_graph", "line_is_free", "smooth", "team_warehouse"]

Point = tuple[float, float]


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


class TravelTimes:
    """Travel-time oracle over a :class:`Warehouse` at a nominal ``speed`` (m/s).

    ``times(sources, targets)`` is the interface ``allocation`` is handed; ``path``
    gives the waypoints of the same shortest path. ``searches`` counts Dijkstra runs,
    one per distinct source cell over the oracle's lifetime.
    """

    def __init__(self, warehouse: Warehouse, speed: float) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError("speed must be a positive finite number (m/s)")
        self.warehouse = warehouse
        self.speed = float(speed)
        self._graph = grid_graph(warehouse.free, warehouse.resolution)
        self._dist: dict[int, np.ndarray] = {}
        self._pred: dict[int, np.ndarray] = {}
        self.searches = 0

    def _search(self, cells: Sequence[int]) -> None:
        todo = sorted({int(c) for c in cells} - self._dist.keys())
        if not todo:
            return
        dist, pred = dijkstra(
            self._graph, directed=False, indices=todo, return_predecessors=True
        )
        for k, c in enumerate(todo):
            self._dist[c] = dist[k].astype(np.float32)
            self._pred[c] = pred[k].astype(np.int32)
        self.searches += len(todo)

    def cells(
        self, points: Sequence[Sequence[float]], what: str = "point"
    ) -> list[int]:
        """Free cells of ``points``; :class:`MapError` names the first bad one."""
        return [self.warehouse.cell_of(p, what) for p in points]

    def distances(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Shortest-path lengths in metres, shape ``(len(sources), len(targets))``.

        ``inf`` where a target is not reachable from a source.
        """
        src = np.asarray(sources, dtype=float).reshape(-1, 2)
        tgt = np.asarray(targets, dtype=float).reshape(-1, 2)
        sc = np.array(self.cells(src.tolist()), dtype=np.int64)
        tc = np.array(self.cells(tgt.tolist()), dtype=np.int64)
        self._search(sc.tolist())
        out = np.empty((len(sc), len(tc)))
        cx, cy = self.warehouse.cell_centers()
        t_off = np.hypot(tgt[:, 0] - cx[tc], tgt[:, 1] - cy[tc]) if len(tc) else tc
        for k, c in enumerate(sc):
            s_off = math.hypot(src[k, 0] - cx[c], src[k, 1] - cy[c])
            row = self._dist[int(c)][tc].astype(float) + s_off + t_off
            same = tc == c
            if same.any():
                row[same] = np.hypot(tgt[same, 0] - src[k, 0], tgt[same, 1] - src[k, 1])
            out[k] = row
        return out

    def times(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Travel times in seconds at the nominal speed, shape ``(S, T)``."""
        return self.distances(sources, targets) / self.speed

    def time(self, a: Sequence[float], b: Sequence[float]) -> float:
        """Travel time in seconds from ``a`` to ``b``."""
        return float(self.times([a], [b])[0, 0])

    def check_reachable(
        self, a: Sequence[float], b: Sequence[float], what: str = "point"
    ) -> None:
        """Raise :class:`MapError` naming ``b`` if it cannot be reached from ``a``."""
        ca, cb = self.warehouse.cell_of(a), self.warehouse.cell_of(b, what)
        if not self.warehouse.reachable(ca, cb):
            raise MapError(
                (b[0], b[1]), f"cannot be reached from ({a[0]:g}, {a[1]:g})", what
            )

    def path(self, a: Sequence[float], b: Sequence[float]) -> list[Point]:
        """Waypoints of the shortest path from ``a`` to ``b``, ends included.

        Collinear grid steps are merged, so waypoints sit where the path turns.
        """
        ca, cb = self.warehouse.cell_of(a), self.warehouse.cell_of(b)
        if not self.warehouse.reachable(ca, cb):
            raise MapError((b[0], b[1]), f"cannot be reached from ({a[0]:g}, {a[1]:g})")
        self._search([ca])
        pred = self._pred[ca]
        cells = [cb]
        while cells[-1] != ca:
            cells.append(int(pred[cells[-1]]))
        cells.reverse()
        pts = [self.warehouse.center_of(c) for c in cells[1:-1]]
        out: list[Point] = [(float(a[0]), float(a[1]))]
        for k, p in enumerate(pts):
            nxt = pts[k + 1] if k + 1 < len(pts) else (float(b[0]), float(b[1]))
            prv = out[-1]
            cross = (p[0] - prv[0]) * (nxt[1] - p[1]) - (p[1] - prv[1]) * (
                nxt[0] - p[0]
            )
            if abs(cross) > 1e-9:
                out.append(p)
        out.append((float(b[0]), float(b[1])))
        return out


def line_is_free(warehouse: Warehouse, a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether a robot of the warehouse's inflation radius can drive straight from ``a``
    to ``b``: every point of the segment, sampled at a quarter cell, is clear."""
    ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
    length = math.hypot(bx - ax, by - ay)
    steps = max(1, math.ceil(length / (0.25 * warehouse.resolution)))
    t = np.linspace(0.0, 1.0, steps + 1)
    xs, ys = ax + t * (bx - ax), ay + t * (by - ay)
    return bool(warehouse.clear(xs, ys).all())


def smooth(warehouse: Warehouse, path: Sequence[Sequence[float]]) -> list[Point]:
    """Fewer waypoints for the same route: from each kept waypoint, jump to the farthest
    later one in straight line of sight (greedy string pulling)."""
    pts = [(float(p[0]), float(p[1])) for p in path]
    if len(pts) <= 2:
        return pts
    out = [pts[0]]
    k = 0
    while k < len(pts) - 1:
        nxt = k + 1
        for j in range(len(pts) - 1, k + 1, -1):
            if line_is_free(warehouse, pts[k], pts[j]):
                nxt = j
                break
        out.append(pts[nxt])
        k = nxt
    return out


def team_warehouse(
    warehouse: Warehouse, offsets: np.ndarray, robot_radius: float
) -> Warehouse:
    """The map as a team sees it: racks inflated by the formation's footprint, the
    farthest mounting point from the load's centre plus a robot's radius (a disc that
    covers the team whatever its heading)."""
    reach = float(np.hypot(*np.asarray(offsets, dtype=float).reshape(-1, 2).T).max())
    return Warehouse(
        warehouse.width,
        warehouse.height,
        warehouse.resolution,
        warehouse.racks,
        reach + robot_radius,
    )

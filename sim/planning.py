"""Shortest paths and travel times on the warehouse grid (thesis §3.4.1, Eq. 3.9).

One Dijkstra search per source cell gives the distance to every cell; results are cached
by cell, so a batch of cost-matrix queries never searches twice from the same cell (the
thesis' pre-estimated cost matrix, §3.4.2). The predecessor tree is kept with it, so the
path between two points comes from the same search as its travel time.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim.errors import MapError
from sim.warehouse import GridPruner, Warehouse, grid_graph

__all__ = ["Planner", "TravelTimes", "team_warehouse"]

# a path search first looks no farther than this times the straight distance plus
# this many metres; only a longer way round is searched for over the whole floor
_DETOUR = 2.0
_DETOUR_M = 10.0

Point = tuple[float, float]


_SEARCH_CHUNK = 4
"""Source cells a Dijkstra call of :class:`TravelTimes` searches at most."""

_MIN_KEPT = 64
"""Searches :class:`TravelTimes` keeps however small its cache (a batch's places)."""


class TravelTimes:
    """Travel-time oracle over a :class:`Warehouse` at a nominal ``speed`` (m/s).

    ``times(sources, targets)`` is the interface ``allocation`` is handed; ``path``
    gives the waypoints of the same shortest path. ``searches`` counts Dijkstra runs,
    one per distinct source cell while its search is kept: at most ``cache_mb`` of
    searches are (each is a distance and a predecessor per cell of the grid), the
    oldest let go first, so a service that runs for weeks, its robots ending
    trips on ever new cells, does not grow without bound.
    """

    def __init__(
        self, warehouse: Warehouse, speed: float, cache_mb: float = 256.0
    ) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError("speed must be a positive finite number (m/s)")
        if not (cache_mb > 0 and math.isfinite(cache_mb)):
            raise ValueError("cache_mb must be a positive finite number")
        self.warehouse = warehouse
        self.speed = float(speed)
        self._graph = grid_graph(warehouse.free, warehouse.resolution)
        self._dist: dict[int, np.ndarray] = {}
        self._pred: dict[int, np.ndarray] = {}
        row = 8 * self._graph.shape[0]  # a float32 distance and an int32 predecessor
        self.max_searches = max(_MIN_KEPT, int(cache_mb * 2**20 // row))
        self._cell_of_point: dict[tuple[float, ...], int] = {}
        self._cell_of_target: dict[tuple[float, ...], int] = {}
        # the last call's points and cells, by how many points it asked for
        self._last_sources: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.searches = 0

    def _trim(self) -> None:
        """Let the oldest searches go past ``max_searches``: before a call reads
        the cache, never inside it (the call counts on what it found there)."""
        dist, pred = self._dist, self._pred
        over = len(dist) - self.max_searches
        if over > 0:
            for c in list(itertools.islice(dist, over)):
                del dist[c], pred[c]

    def _search(self, cells: Sequence[int]) -> None:
        known = self._dist
        todo = sorted({c for c in map(int, cells) if c not in known})
        if not todo:
            return
        # a few sources a call: scipy holds the interpreter for the whole call
        # (about 1.6 ms a source on a 13,000-cell floor), and a service's request
        # threads wait that long for it; between calls they get their turn
        for k in range(0, len(todo), _SEARCH_CHUNK):
            part = todo[k : k + _SEARCH_CHUNK]
            # grid_graph holds both directions of every edge: searching it as
            # directed is the same search without scipy's symmetrising copy (0.6x)
            dist, pred = dijkstra(
                self._graph, directed=True, indices=part, return_predecessors=True
            )
            for i, c in enumerate(part):
                self._dist[c] = dist[i].astype(np.float32)
                self._pred[c] = pred[i].astype(np.int32)
        self.searches += len(todo)

    def cells(
        self, points: Sequence[Sequence[float]], what: str = "point"
    ) -> list[int]:
        """Free cells of ``points``; :class:`MapError` names the first bad one."""
        return [self.warehouse.cell_of(p, what) for p in points]

    def _source_cell(self, p: Sequence[float]) -> int:
        """The cell of a source point; a robot pushed closer to a rack or wall
        than the grid allows starts from the nearest free cell within 2 m."""
        try:
            return self.warehouse.cell_of(p)
        except MapError:
            c = self.warehouse.nearest_free(p, 2.0)
            if c is None:
                raise
            return c

    def _source_cells(self, src: np.ndarray) -> np.ndarray:
        """:meth:`_source_cell` of each point ``(n, 2)``, remembered by point: a
        fleet's positions as the allocator knows them change only as tasks
        start and end, and are asked for on every auction. Rows equal to those
        of the last call with as many points keep its cells (an auction moves one
        robot's queue end; its shortlist and its winners ask in turn)."""
        last = self._last_sources.get(len(src))
        if last is not None:
            last_src, last_out = last
            if src.tobytes() == last_src.tobytes():
                return last_out
            rows = np.flatnonzero((src != last_src).any(axis=1))
            if not len(rows):
                return last_out
            out = last_out.copy()
        else:
            rows = np.arange(len(src))
            out = np.empty(len(src), np.int64)
        known = self._cell_of_point
        keys = list(map(tuple, src[rows].tolist()))
        got = np.fromiter((known.get(k, -1) for k in keys), np.int64, len(keys))
        miss = np.flatnonzero(got < 0)
        if len(miss):
            pts = src[rows[miss]]
            try:
                found = self.warehouse.cells_of(pts)
            except MapError:
                found = np.array(
                    [self._source_cell(p) for p in pts.tolist()], dtype=np.int64
                )
            if len(known) > 100_000:
                known.clear()
            got[miss] = found
            for k, c in zip(miss.tolist(), found.tolist(), strict=True):
                known[keys[k]] = c
        out[rows] = got
        out.flags.writeable = False  # shared with the next call that asks the same
        if len(self._last_sources) > 8:
            self._last_sources.clear()
        self._last_sources[len(src)] = (src.copy(), out)
        return out

    def _target_cells(self, tgt: np.ndarray) -> np.ndarray:
        """The cells of target points ``(n, 2)`` (:meth:`Warehouse.cells_of`, whose
        :class:`MapError` names the first bad one), remembered by point: targets
        are a floor's places, asked for again at every auction."""
        known = self._cell_of_target
        keys = list(map(tuple, tgt.tolist()))
        out = np.fromiter((known.get(k, -1) for k in keys), np.int64, len(keys))
        miss = np.flatnonzero(out < 0)
        if len(miss):
            found = self.warehouse.cells_of(tgt[miss])
            if len(known) > 100_000:
                known.clear()
            for k, c in zip(miss.tolist(), found.tolist(), strict=True):
                out[k] = c
                known[keys[k]] = c
        return out

    def distances(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Shortest-path lengths in metres, shape ``(len(sources), len(targets))``.

        ``inf`` where a target is not reachable from a source.
        """
        self._trim()
        src = np.asarray(sources, dtype=float).reshape(-1, 2)
        tgt = np.asarray(targets, dtype=float).reshape(-1, 2)
        sc = self._source_cells(src)
        tc = self._target_cells(tgt)
        if not len(sc) or not len(tc):
            return np.zeros((len(sc), len(tc)))
        known = self._dist
        # counted over the few cells asked for: ``set - dict.keys()`` walks the
        # whole cache, thousands of cells, twice an auction
        # the grid is undirected: search from the side with fewer new cells (task
        # points the cache keeps, not every robot's position), and read the rows
        # of the side with fewer cells where neither needs a search
        new_t = {c for c in tc.tolist() if c not in known}
        if not new_t and len(tc) <= len(sc):  # a fleet to known places
            by_target = True
        else:
            new_s = {c for c in sc.tolist() if c not in known}
            by_target = len(new_t) < len(new_s)
            self._search(list(new_t if by_target else new_s))
        if by_target:
            base = np.stack([known[c][sc] for c in tc.tolist()], axis=1)
        else:
            base = np.stack([known[c][tc] for c in sc.tolist()])
        cx, cy = self.warehouse.cell_centers()
        s_off = np.hypot(src[:, 0] - cx[sc], src[:, 1] - cy[sc])
        t_off = np.hypot(tgt[:, 0] - cx[tc], tgt[:, 1] - cy[tc])
        out = base.astype(float) + s_off[:, None] + t_off[None, :]
        same = sc[:, None] == tc[None, :]
        if same.any():
            i, j = np.nonzero(same)
            out[i, j] = np.hypot(tgt[j, 0] - src[i, 0], tgt[j, 1] - src[i, 1])
        return out

    def times(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Travel times in seconds at the nominal speed, shape ``(S, T)``."""
        return self.distances(sources, targets) / self.speed

    def pairwise(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Travel times in seconds from each source to its own target, shape
        ``(n,)``: one oracle call for a batch's legs. Each pair searches at most one
        new cell, the one more pairs share (the grid is undirected), all in one
        search, where ``times`` on the pairs' matrix searched every new cell of one
        side."""
        src = np.asarray(sources, dtype=float).reshape(-1, 2)
        tgt = np.asarray(targets, dtype=float).reshape(-1, 2)
        if len(src) != len(tgt):
            raise ValueError("pairwise: as many sources as targets")
        if not len(src):
            return np.zeros(0)
        self._trim()
        sc = self._source_cells(src).tolist()
        tc = self._target_cells(tgt).tolist()
        cached = self._dist
        share: dict[int, int] = {}
        for a, b in zip(sc, tc, strict=True):
            if a not in cached and b not in cached:
                share[a] = share.get(a, 0) + 1
                share[b] = share.get(b, 0) + 1
        todo: list[int] = []
        picked: set[int] = set()  # searched for an earlier pair of this call
        for a, b in zip(sc, tc, strict=True):
            if a in cached or b in cached or a in picked or b in picked:
                continue
            c = a if share[a] >= share[b] else b
            picked.add(c)
            todo.append(c)
        self._search(todo)
        dist = self._dist
        base = np.array(
            [
                dist[a][b] if a in dist else dist[b][a]
                for a, b in zip(sc, tc, strict=True)
            ],
            dtype=float,
        )
        cx, cy = self.warehouse.cell_centers()
        s, t = np.array(sc), np.array(tc)
        out = (
            base
            + np.hypot(src[:, 0] - cx[s], src[:, 1] - cy[s])
            + np.hypot(tgt[:, 0] - cx[t], tgt[:, 1] - cy[t])
        )
        same = s == t
        out[same] = np.hypot(tgt[same, 0] - src[same, 0], tgt[same, 1] - src[same, 1])
        return out / self.speed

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
        self._trim()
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


class Planner:
    """Paths on a warehouse grid that also knows what robots have sensed.

    Sensed obstacle points are drawn into the grid, inflated like the racks, so a path
    planned after a robot has seen a box goes around it. ``blocked(path)`` tells when
    a path drawn earlier now crosses something; paths are smoothed to waypoints.
    """

    def __init__(self, warehouse: Warehouse) -> None:
        self.warehouse = warehouse
        self.sensed = np.zeros_like(warehouse.free)
        self.version = 0
        self._pruner: GridPruner | None = None
        self._graph_version = -1
        self._free = warehouse.free
        self.plans = 0
        # plan_to's searches by goal cell: (map version, distances, predecessors)
        self._trees: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}

    @property
    def free(self) -> np.ndarray:
        """Cells free of racks and of what has been sensed, ``(ny, nx)``."""
        return self._free

    def free_at(self, points: np.ndarray) -> np.ndarray:
        """Whether each point ``(m, 2)`` lies in free space, sensed obstacles
        included ``(m,)`` bool."""
        wh = self.warehouse
        ok = wh.clear(points[:, 0], points[:, 1])
        ix = np.clip((points[:, 0] / wh.resolution).astype(int), 0, wh.nx - 1)
        iy = np.clip((points[:, 1] / wh.resolution).astype(int), 0, wh.ny - 1)
        return ok & self._free[iy, ix]

    def add_points(
        self,
        points: np.ndarray,
        extra: np.ndarray | None = None,
        radius: float | None = None,
    ) -> bool:
        """Draw sensed obstacle points ``(k, 2)`` into the grid; True if a cell changed.

        ``extra`` marks a private copy instead: the mask with these points blocked,
        each ``radius`` metres round (default: the grid's inflation).
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        wh = self.warehouse
        mask = np.zeros_like(wh.free) if extra is None else extra
        r = wh.inflation if radius is None else float(radius)
        span = math.ceil(r / wh.resolution) + 1
        for px, py in pts:
            ix, iy = int(px / wh.resolution), int(py / wh.resolution)
            x0, x1 = max(0, ix - span), min(wh.nx, ix + span + 1)
            y0, y1 = max(0, iy - span), min(wh.ny, iy + span + 1)
            if x0 >= x1 or y0 >= y1:
                continue
            cx = (np.arange(x0, x1) + 0.5) * wh.resolution
            cy = (np.arange(y0, y1) + 0.5) * wh.resolution
            near = np.hypot(cx[None, :] - px, cy[:, None] - py) <= r
            mask[y0:y1, x0:x1] |= near
        if extra is not None:
            return bool(mask.any())
        new = mask & ~self.sensed & wh.free
        if not new.any():
            return False
        self.sensed |= mask
        self._free = wh.free & ~self.sensed
        self.version += 1
        return True

    def _graph_for(self, free: np.ndarray) -> csr_matrix:
        """The graph of ``free``: the map's as it is now, or a mask with fewer free
        cells than it (a path's own things to avoid), cut from it."""
        if self._pruner is None or self._graph_version != self.version:
            graph = grid_graph(self._free, self.warehouse.resolution)
            self._pruner = GridPruner(graph, self.warehouse.nx)
            self._graph_version = self.version
        if free is self._free:
            return self._pruner.graph
        return self._pruner.without((self._free & ~free).ravel())

    def _cell(self, free: np.ndarray, p: Sequence[float]) -> int | None:
        """The free cell nearest ``p`` (within a few metres), or None."""
        wh = self.warehouse
        ix = min(max(int(p[0] / wh.resolution), 0), wh.nx - 1)
        iy = min(max(int(p[1] / wh.resolution), 0), wh.ny - 1)
        if free[iy, ix]:
            return iy * wh.nx + ix
        span = max(2, math.ceil(3.0 / wh.resolution))
        y0, y1 = max(0, iy - span), min(wh.ny, iy + span + 1)
        x0, x1 = max(0, ix - span), min(wh.nx, ix + span + 1)
        sub = free[y0:y1, x0:x1]
        if not sub.any():
            return None
        jy, jx = np.nonzero(sub)
        d = (jy + y0 - iy) ** 2 + (jx + x0 - ix) ** 2
        k = int(np.argmin(d))
        return int((jy[k] + y0) * wh.nx + jx[k] + x0)

    def plan(
        self,
        a: Sequence[float],
        b: Sequence[float],
        avoid: np.ndarray | None = None,
        avoid_radius: float | None = None,
        zones: Sequence[tuple[Sequence[float] | np.ndarray, float]] = (),
    ) -> list[Point] | None:
        """Smoothed waypoints from ``a`` to ``b`` around racks and what was sensed
        (and ``avoid``, points to keep ``avoid_radius`` clear of just for this path,
        such as robots in the way, and ``zones``, discs ``(centre, radius)`` reserved
        by others); None if the way
        is shut. The ends are the points themselves, so a robot standing in an
        inflated margin still gets a path out."""
        free = self._free
        if (avoid is not None and len(avoid)) or zones:
            extra = np.zeros_like(free)
            if avoid is not None and len(avoid):
                self.add_points(avoid, extra, avoid_radius)
            for centre, radius in zones:  # areas reserved by others (forming teams)
                self.add_points(np.asarray(centre, dtype=float)[None, :], extra, radius)
            free = free & ~extra
        ca, cb = self._cell(free, a), self._cell(free, b)
        if ca is None or cb is None:
            return None
        self.plans += 1
        start = (float(a[0]), float(a[1]))
        end = (float(b[0]), float(b[1]))
        if ca == cb:
            return [start, end]
        graph = self._graph_for(free)
        # search no farther than a detour of this much would take: most trips
        # are short, and Dijkstra settles cells in order of distance, so what it
        # finds within the limit is what the whole search finds
        bounded = _DETOUR * math.hypot(b[0] - a[0], b[1] - a[1]) + _DETOUR_M
        for limit in (bounded, math.inf):
            dist, pred, _ = dijkstra(  # directed: see TravelTimes._search
                graph,
                directed=True,
                indices=ca,
                return_predecessors=True,
                min_only=True,
                limit=limit,
            )
            if math.isfinite(dist[cb]):
                break
        else:
            return None
        cells = [cb]
        while cells[-1] != ca:
            cells.append(int(pred[cells[-1]]))
        cells.reverse()
        pts = [start] + [self.warehouse.center_of(c) for c in cells] + [end]
        return self._smooth(free, pts)

    def warm(self, goals: Sequence[Sequence[float]] = ()) -> None:
        """Build the grid's graph now (the first plan would: a tenth of a second
        on a big floor), and :meth:`plan_to`'s search into each of ``goals``, so
        that no later plan waits for them."""
        self._graph_for(self._free)
        for g in goals:
            cb = self._cell(self._free, g)
            if cb is not None:
                self._tree(cb)

    def _tree(self, cb: int) -> tuple[int, np.ndarray, np.ndarray]:
        """The shortest-path tree into cell ``cb`` on the map as it is now."""
        tree = self._trees.get(cb)
        if tree is None or tree[0] != self.version:
            if len(self._trees) >= 256:
                self._trees.clear()
            dist, pred = dijkstra(  # directed: see TravelTimes._search
                self._graph_for(self._free),
                directed=True,
                indices=cb,
                return_predecessors=True,
            )
            tree = self._trees[cb] = (self.version, dist, pred)
        return tree

    def plan_to(self, a: Sequence[float], b: Sequence[float]) -> list[Point] | None:
        """What :meth:`plan` gives with nothing extra to avoid, from one search
        per goal cell kept while the map is unchanged: the grid is undirected, so
        the tree of shortest paths into ``b`` serves every start. For many paths
        to a few goals (a fleet's orders to named places)."""
        free = self._free
        ca, cb = self._cell(free, a), self._cell(free, b)
        if ca is None or cb is None:
            return None
        start = (float(a[0]), float(a[1]))
        end = (float(b[0]), float(b[1]))
        if ca == cb:
            return [start, end]
        _, dist, pred = self._tree(cb)
        if not math.isfinite(dist[ca]):
            return None
        self.plans += 1
        cells = [ca]
        while cells[-1] != cb:
            cells.append(int(pred[cells[-1]]))
        pts = [start] + [self.warehouse.center_of(c) for c in cells] + [end]
        return self._smooth(free, pts)

    def _line_free(self, free: np.ndarray, a: Point, b: Point) -> bool:
        wh = self.warehouse
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        steps = max(1, math.ceil(length / (0.25 * wh.resolution)))
        t = np.linspace(0.0, 1.0, steps + 1)
        xs, ys = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
        ix = np.clip((xs / wh.resolution).astype(np.int64), 0, wh.nx - 1)
        iy = np.clip((ys / wh.resolution).astype(np.int64), 0, wh.ny - 1)
        return bool(free[iy, ix].all())

    def _lines_free(
        self, free: np.ndarray, a: np.ndarray, ends: np.ndarray
    ) -> np.ndarray:
        """:meth:`_line_free` from ``a`` to each of ``ends`` ``(m, 2)`` at once, each
        line sampled as that method samples it."""
        wh = self.warehouse
        d = ends - a
        length = np.hypot(d[:, 0], d[:, 1])
        steps = np.maximum(1, np.ceil(length / (0.25 * wh.resolution))).astype(np.int64)
        counts = steps + 1
        starts = np.cumsum(counts) - counts
        line = np.repeat(np.arange(len(ends)), counts)
        i = np.arange(int(counts.sum())) - starts[line]
        t = i * (1.0 / steps[line])  # as np.linspace spaces them, the end exact
        t[starts + steps] = 1.0
        xs = a[0] + t * d[line, 0]
        ys = a[1] + t * d[line, 1]
        ix = np.clip((xs / wh.resolution).astype(np.int64), 0, wh.nx - 1)
        iy = np.clip((ys / wh.resolution).astype(np.int64), 0, wh.ny - 1)
        return np.logical_and.reduceat(free[iy, ix], starts)

    def _smooth(self, free: np.ndarray, pts: list[Point]) -> list[Point]:
        """String pulling over the grid cells; the ends join the first and last kept
        cells straight when that line is free, else through their cell centres."""
        cells = pts[1:-1]
        out = [cells[0]]
        arr = np.array(cells, dtype=float)
        k = 0
        while k < len(cells) - 1:
            nxt = k + 1
            if k + 2 < len(cells):
                # every farther cell's line at once; the farthest free one wins
                ok = self._lines_free(free, arr[k], arr[k + 2 :])
                hits = np.flatnonzero(ok)
                if len(hits):
                    nxt = k + 2 + int(hits[-1])
            out.append(cells[nxt])
            k = nxt
        if len(out) > 1 and self._line_free(free, pts[0], out[1]):
            out = out[1:]
        if len(out) > 1 and self._line_free(free, out[-2], pts[-1]):
            out = out[:-1]
        if len(out) == 1 and self._line_free(free, pts[0], pts[-1]):
            out = []
        return [pts[0], *out, pts[-1]]

    def blocked(
        self,
        path: Sequence[Sequence[float]] | np.ndarray,
        start: int = 0,
        here: Point | None = None,
    ) -> bool:
        """Whether the path from waypoint ``start`` on (from ``here``, if given)
        crosses a blocked cell. Samples within a cell and a half of its two ends are
        not checked: a robot may stand, or a goal lie, in an inflated margin."""
        pts = [(float(p[0]), float(p[1])) for p in list(path)[start:]]
        if here is not None:
            pts = [(float(here[0]), float(here[1])), *pts[1:]]
        if len(pts) < 2:
            return False
        wh = self.warehouse
        step = 0.25 * wh.resolution
        xs, ys = [], []
        for a, b in itertools.pairwise(pts):
            n = max(1, math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / step))
            t = np.linspace(0.0, 1.0, n + 1)
            xs.append(a[0] + t * (b[0] - a[0]))
            ys.append(a[1] + t * (b[1] - a[1]))
        x, y = np.concatenate(xs), np.concatenate(ys)
        skip = 1.5 * wh.resolution
        far = (np.hypot(x - pts[0][0], y - pts[0][1]) > skip) & (
            np.hypot(x - pts[-1][0], y - pts[-1][1]) > skip
        )
        ix = np.clip((x / wh.resolution).astype(np.int64), 0, wh.nx - 1)
        iy = np.clip((y / wh.resolution).astype(np.int64), 0, wh.ny - 1)
        return bool((far & ~self._free[iy, ix]).any())

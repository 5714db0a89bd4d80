"""What is near what, without all pairs: robots through a grid hash built each
query (compiled where numba is; a :class:`scipy.spatial.cKDTree` otherwise), racks
through a grid hash built once per map.

At 500 robots the all-pairs distance matrix is 250,000 entries a tick, several times
over; the hashes find the few pairs within a few metres directly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from control.jit import compile_kernels

__all__ = ["SMALL", "RackIndex", "pairs_near", "pairs_within", "warm", "within"]

SMALL = 24  # up to this many points, all pairs is the faster way


def pairs_within(
    centres: np.ndarray, radius: float, reference: bool = False
) -> tuple[np.ndarray, ...]:
    """Every ordered pair ``(i, j)``, ``i != j``, of ``centres`` ``(n, 2)`` closer
    than ``radius``, and their distance: arrays ``i``, ``j``, ``d``, sorted by ``i``
    then ``j`` (compiled where numba is; ``reference``: the k-d tree pass)."""
    c = np.ascontiguousarray(centres, dtype=float).reshape(-1, 2)
    if len(c) < 2:
        empty = np.zeros(0, dtype=int)
        return empty, empty, np.zeros(0)
    if not reference and (found := _query(c, c, radius, True)) is not None:
        return found
    if len(c) <= SMALL:
        # a few robots: all pairs costs less than building a tree
        full = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(full, np.inf)
        i, j = np.nonzero(full < radius)
        return i, j, full[i, j]
    pairs = cKDTree(c).query_pairs(radius, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    d = np.hypot(c[i, 0] - c[j, 0], c[i, 1] - c[j, 1])
    keep = d < radius  # the tree's test is <=; every caller here means <
    i, j, d = i[keep], j[keep], d[keep]
    order = np.lexsort((j, i))
    return i[order], j[order], d[order]


_GATE_K = 12  # points a k-d tree query asks for first (more: all), in the reference


def pairs_near(
    at: np.ndarray, pts: np.ndarray, radius: float, reference: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``(k, j)`` with ``pts[j]`` closer than ``radius`` to ``at[k]``,
    sorted by ``k`` then ``j`` (compiled where numba is; ``reference``: a k-d tree
    past a few points)."""
    q = np.ascontiguousarray(at, dtype=float).reshape(-1, 2)
    p = np.ascontiguousarray(pts, dtype=float).reshape(-1, 2)
    if not len(q) or not len(p):
        empty = np.zeros(0, dtype=int)
        return empty, empty
    if not reference and (found := _query(q, p, radius, False)) is not None:
        return found[0], found[1]
    if len(p) <= SMALL:
        d = np.hypot(p[None, :, 0] - q[:, None, 0], p[None, :, 1] - q[:, None, 1])
        ks, js = np.nonzero(d < radius)
        return ks, js
    tree = cKDTree(p)
    k = min(_GATE_K, len(p))
    d, j = tree.query(q, k=k, distance_upper_bound=radius)
    d, j = d.reshape(len(q), k), j.reshape(len(q), k)
    ks, cols = np.nonzero(d < radius)
    js = j[ks, cols]
    full = np.flatnonzero(np.isfinite(d[:, -1])) if k < len(p) else ()
    if len(full):  # more points near than asked for: every one of them
        near = tree.query_ball_point(q[full], radius)
        more = np.repeat(full, [len(n) for n in near])
        extra = np.array([i for n in near for i in n], dtype=np.int64)
        keep = ~np.isin(ks, full)
        ks, js = np.concatenate([ks[keep], more]), np.concatenate([js[keep], extra])
    keep = np.hypot(*(p[js] - q[ks]).T) < radius  # the tree's test is <=
    ks, js = ks[keep], js[keep]
    order = np.lexsort((js, ks))
    return ks[order], js[order]


def _query(
    q: np.ndarray, p: np.ndarray, radius: float, skip_self: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The compiled grid query behind :func:`pairs_within` and :func:`pairs_near`
    (None where numba is not, or a point is not finite: the reference runs)."""
    run = _kernels()
    if run is None or not (np.isfinite(q).all() and np.isfinite(p).all()):
        return None  # no point off the floor's numbers reaches the grid
    cap = 16 * len(q) + 16
    while True:
        out_k, out_j = np.empty(cap, np.int64), np.empty(cap, np.int64)
        out_d = np.empty(cap)
        found = run[1](q, p, float(radius), skip_self, out_k, out_j, out_d)
        if found <= cap:
            return out_k[:found], out_j[:found], out_d[:found]
        cap = found  # more pairs than room: again, with room for all


def within(centres: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    """Indices of ``centres`` closer than ``radius`` to ``point``, ascending."""
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    d = np.hypot(c[:, 0] - point[0], c[:, 1] - point[1])
    return np.flatnonzero(d < radius)


class RackIndex:
    """Axis-aligned racks ``(R, 4)`` (x0, y0, x1, y1) and, per grid cell, the racks
    within ``reach`` of some point of it, so a point's near racks are one lookup."""

    def __init__(self, rects: np.ndarray, reach: float, cell: float = 2.0) -> None:
        self.rects = np.ascontiguousarray(rects, dtype=float).reshape(-1, 4)
        self.reach = reach
        self.cell = cell
        r = self.rects
        if not len(r):
            self._table = np.full((1, 0), -1, dtype=int)
            self._nx = self._ny = 1
            self._origin = np.zeros(2)
            return
        lo = r[:, :2].min(axis=0) - reach - cell
        hi = r[:, 2:].max(axis=0) + reach + cell
        self._origin = lo
        self._nx = max(1, math.ceil((hi[0] - lo[0]) / cell))
        self._ny = max(1, math.ceil((hi[1] - lo[1]) / cell))
        lists: list[list[int]] = [[] for _ in range(self._nx * self._ny)]
        for k, (x0, y0, x1, y1) in enumerate(r):
            # every cell with a point within reach of the rack
            ix0 = int((x0 - reach - lo[0]) // cell)
            ix1 = int((x1 + reach - lo[0]) // cell)
            iy0 = int((y0 - reach - lo[1]) // cell)
            iy1 = int((y1 + reach - lo[1]) // cell)
            for iy in range(max(0, iy0), min(self._ny, iy1 + 1)):
                for ix in range(max(0, ix0), min(self._nx, ix1 + 1)):
                    lists[iy * self._nx + ix].append(k)
        width = max(1, max(len(c) for c in lists))
        table = np.full((len(lists), width), -1, dtype=int)
        for c, ks in enumerate(lists):
            table[c, : len(ks)] = ks
        self._table = table

    def near(
        self,
        points: np.ndarray,
        reach: float | None = None,
        reference: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each rack closer than ``reach`` (at most the index's) to each of
        ``points`` ``(n, 2)``: the point's index, the rack's, the rack's closest
        point ``(m, 2)`` and its distance, sorted by point then rack (compiled
        where numba is; ``reference``: the numpy pass)."""
        reach = self.reach if reach is None else min(reach, self.reach)
        p = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        if not len(self.rects) or not len(p):
            none = np.zeros(0, dtype=int)
            return none, none, np.zeros((0, 2)), np.zeros(0)
        run = None if reference else _kernels()
        if run is not None:
            size = len(p) * self._table.shape[1]
            owner, rack = np.empty(size, np.int64), np.empty(size, np.int64)
            at, dist = np.empty((size, 2)), np.empty(size)
            k = run[0](
                p, self._origin, float(self.cell), self._nx, self._ny, self._table,
                self.rects, float(reach), owner, rack, at, dist,
            )  # fmt: skip
            return owner[:k], rack[:k], at[:k], dist[:k]
        cell = ((p - self._origin) // self.cell).astype(int)
        ix = np.clip(cell[:, 0], 0, self._nx - 1)
        iy = np.clip(cell[:, 1], 0, self._ny - 1)
        cand = self._table[iy * self._nx + ix]  # (n, width)
        owner, col = np.nonzero(cand >= 0)
        rack = cand[owner, col]
        r = self.rects[rack]
        q = p[owner]
        x = np.clip(q[:, 0], r[:, 0], r[:, 2])
        y = np.clip(q[:, 1], r[:, 1], r[:, 3])
        d = np.hypot(x - q[:, 0], y - q[:, 1])
        keep = d < reach
        return owner[keep], rack[keep], np.column_stack([x, y])[keep], d[keep]


def _near(
    p: np.ndarray,
    origin: np.ndarray,
    cell: float,
    nx: int,
    ny: int,
    table: np.ndarray,
    rects: np.ndarray,
    reach: float,
    owner: np.ndarray,
    rack: np.ndarray,
    at: np.ndarray,
    dist: np.ndarray,
) -> int:
    """:meth:`RackIndex.near` point by point, each point's grid cell's racks in
    the table's order; how many it found (the outputs' first rows)."""
    found = 0
    for i in range(p.shape[0]):
        px, py = p[i, 0], p[i, 1]
        ix = min(max(int((px - origin[0]) // cell), 0), nx - 1)
        iy = min(max(int((py - origin[1]) // cell), 0), ny - 1)
        row = table[iy * nx + ix]
        for c in range(row.shape[0]):
            k = row[c]
            if k < 0:
                continue
            x = min(max(px, rects[k, 0]), rects[k, 2])
            y = min(max(py, rects[k, 1]), rects[k, 3])
            d = math.hypot(x - px, y - py)
            if d < reach:
                owner[found], rack[found] = i, k
                at[found, 0], at[found, 1], dist[found] = x, y, d
                found += 1
    return found


def _grid(
    q: np.ndarray,
    p: np.ndarray,
    radius: float,
    skip_self: bool,
    out_k: np.ndarray,
    out_j: np.ndarray,
    out_d: np.ndarray,
) -> int:
    """Each point of ``p`` closer than ``radius`` to each point of ``q`` (not
    itself where ``skip_self``), sorted by query then point, through a grid of
    cells at least ``radius`` wide (so a query's 3 x 3 cells hold them all); how
    many there are, written only while they fit the outputs."""
    n = p.shape[0]
    lo_x, lo_y, hi_x, hi_y = p[0, 0], p[0, 1], p[0, 0], p[0, 1]
    for j in range(n):
        lo_x, hi_x = min(lo_x, p[j, 0]), max(hi_x, p[j, 0])
        lo_y, hi_y = min(lo_y, p[j, 1]), max(hi_y, p[j, 1])
    cell = max(radius, 1e-9)
    # a sparse floor: wider cells, so the grid has a few cells per point at most
    wide = math.sqrt((hi_x - lo_x + cell) * (hi_y - lo_y + cell) / (4.0 * n + 16.0))
    cell = max(cell, wide)
    nx = int((hi_x - lo_x) / cell) + 1
    ny = int((hi_y - lo_y) / cell) + 1
    start = np.zeros(nx * ny + 1, np.int64)
    key = np.empty(n, np.int64)
    for j in range(n):
        ix = min(int((p[j, 0] - lo_x) / cell), nx - 1)
        iy = min(int((p[j, 1] - lo_y) / cell), ny - 1)
        key[j] = iy * nx + ix
        start[key[j] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for j in range(n):  # by cell, each cell's points in index order
        order[fill[key[j]]] = j
        fill[key[j]] += 1
    buf_j = np.empty(n, np.int64)
    buf_d = np.empty(n)
    cap = out_k.shape[0]
    found = 0
    for k in range(q.shape[0]):
        qx, qy = q[k, 0], q[k, 1]
        cx = math.floor((qx - lo_x) / cell)
        cy = math.floor((qy - lo_y) / cell)
        m = 0
        for iy in range(max(cy - 1, 0), min(cy + 2, ny)):
            for ix in range(max(cx - 1, 0), min(cx + 2, nx)):
                c = iy * nx + ix
                for s in range(start[c], start[c + 1]):
                    j = order[s]
                    if skip_self and j == k:
                        continue
                    d = math.hypot(qx - p[j, 0], qy - p[j, 1])
                    if d < radius:
                        buf_j[m], buf_d[m] = j, d
                        m += 1
        for a in range(1, m):  # a handful each: insertion sort by index
            bj, bd = buf_j[a], buf_d[a]
            b = a - 1
            while b >= 0 and buf_j[b] > bj:
                buf_j[b + 1], buf_d[b + 1] = buf_j[b], buf_d[b]
                b -= 1
            buf_j[b + 1], buf_d[b + 1] = bj, bd
        for a in range(m):
            if found < cap:
                out_k[found], out_j[found], out_d[found] = k, buf_j[a], buf_d[a]
            found += 1
    return found


_compiled: tuple[Callable[..., int], ...] | None = None
_loaded = False


def _kernels() -> tuple[Callable[..., int], ...] | None:
    """The compiled :func:`_near` and :func:`_grid`, or None (the numpy passes
    run)."""
    global _compiled, _loaded
    if not _loaded:
        _loaded = True
        _compiled = compile_kernels(
            globals(),
            (),
            ("_near", "_grid"),
            _trial,
            "the compiled rack and robot lookups are off, the numpy passes run",
        )
    return _compiled


def warm() -> None:
    """Compile (or load) the rack and robot lookups now, not in a tick."""
    _kernels()


def _trial(near: Callable[..., int], grid: Callable[..., int]) -> None:
    """One point against one rack; two points near each other."""
    one = np.zeros(1, np.int64)
    near(
        np.zeros((1, 2)), np.zeros(2), 1.0, 1, 1, np.zeros((1, 1), np.int64),
        np.ones((1, 4)), 1.0, one, one.copy(), np.zeros((1, 2)), np.zeros(1),
    )  # fmt: skip
    two = np.zeros((2, 2))
    grid(two, two, 1.0, True, np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(2))

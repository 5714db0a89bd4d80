"""A guidance graph: costs on the floor graph's moves that steer the fleet into
orderly flows, as the LoRR 2023 winner did (WPPL's guidance weights) and as Chen et
al. (AAAI 2024, traffic-flow guide paths) and Zhang et al. (GGO, arXiv 2402.01446)
optimise.

Built from the layout: soft one-way lanes, each row of cells driven one way and the
next the other (columns likewise), a move against its lane costing ``against``
instead of 1; the scenario's hard one-way lanes are already missing from the graph.
``extra`` costs (learned ones, say) may be added per move. Cost-to-go tables are
Dijkstra's over the reversed moves, cached per goal cell: goals come from a finite
set of places and cells. The search runs compiled where numba is (a heap over the
reversed moves, skipping closed cells), else by scipy on the matrix without them.
"""

from __future__ import annotations

import math
from array import array
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix, diags
from scipy.sparse.csgraph import dijkstra

from control.jit import compile_kernels
from sim.traffic.graph import FloorGraph

__all__ = ["Guidance"]


@dataclass(eq=False)
class Guidance:
    """Move costs on ``graph``: ``costs[u][k]`` for the move to the ``k``-th cell of
    ``graph.neighbours(u)``; ``cache_size`` cost-to-go tables are kept."""

    graph: FloorGraph
    costs: tuple[tuple[float, ...], ...]
    cache_size: int = 2048
    _reverse: csr_matrix = field(init=False, repr=False)
    _tables: OrderedDict[object, array] = field(
        init=False, repr=False, default_factory=OrderedDict
    )
    _without: OrderedDict[frozenset[int], csr_matrix] = field(
        init=False, repr=False, default_factory=OrderedDict
    )

    def __post_init__(self) -> None:
        g = self.graph
        n = g.nx * g.ny
        src, dst, w = [], [], []
        for u in range(n):
            for v, c in zip(g.neighbours(u), self.costs[u], strict=True):
                src.append(v)
                dst.append(u)
                w.append(c)
        self._reverse = csr_matrix(
            (np.array(w, dtype=float), (np.array(src), np.array(dst))), shape=(n, n)
        )

    @classmethod
    def lanes(
        cls,
        graph: FloorGraph,
        against: float = 3.0,
        extra: Mapping[tuple[int, int], float] | None = None,
    ) -> Guidance:
        """Soft one-way lanes: rows of even index run +x and odd ones -x, columns of
        even index +y and odd ones -y; a move against its lane costs ``against``
        (1: no guidance), diagonals ``sqrt(2)`` times the worse of their parts."""
        if not against >= 1.0:
            raise ValueError(f"guidance: against-lane cost must be >= 1, got {against}")
        nx = graph.nx
        extra = extra or {}
        costs = []
        for u in range(nx * graph.ny):
            uy, ux = divmod(u, nx)
            row = []
            for v in graph.neighbours(u):
                vy, vx = divmod(v, nx)
                dx, dy = vx - ux, vy - uy
                cx = against if dx and (dx > 0) != (uy % 2 == 0) else 1.0
                cy = against if dy and (dy > 0) != (ux % 2 == 0) else 1.0
                c = cx if not dy else cy if not dx else 2**0.5 * max(cx, cy)
                row.append(c + extra.get((u, v), 0.0))
            costs.append(tuple(row))
        return cls(graph, tuple(costs))

    def table(self, goal: int, closed: frozenset[int] = frozenset()) -> Sequence[float]:
        """Guided cost from every cell to ``goal`` (``inf`` where it is out of
        reach) round the ``closed`` cells, read cell by cell."""
        return self._cached((goal, closed), lambda: self._dijkstra([goal], closed))

    def exit_table(self, closed: frozenset[int]) -> Sequence[float]:
        """Guided cost from every cell to the nearest free cell outside ``closed``
        (the way off a floor that closed under a robot)."""

        def build() -> np.ndarray:
            g = self.graph
            outside = [
                c for c in range(g.nx * g.ny) if g.is_free(c) and c not in closed
            ]
            return self._dijkstra(outside)

        return self._cached(("exit", closed), build)

    def _dijkstra(
        self,
        sources: list[int],
        closed: frozenset[int] = frozenset(),
        reference: bool = False,
    ) -> np.ndarray:
        """Least cost from every cell to the nearest of ``sources`` by moves that
        neither enter nor leave a ``closed`` cell (compiled where numba is;
        ``reference``: scipy's search on the matrix without them)."""
        run = None if reference else _kernels()
        if run is None:
            return np.asarray(
                dijkstra(
                    self._matrix(closed), directed=True, indices=sources, min_only=True
                ),
                dtype=float,
            )
        m = self._reverse
        shut = np.zeros(m.shape[0], dtype=np.bool_)
        if closed:
            shut[np.fromiter(closed, np.int64, len(closed))] = True
        out = np.empty(m.shape[0])
        run[0](m.indptr, m.indices, m.data, shut, np.asarray(sources, np.int64), out)
        return out

    def _matrix(self, closed: frozenset[int]) -> csr_matrix:
        """The reversed moves less those into or out of ``closed`` cells."""
        if not closed:
            return self._reverse
        m = self._without.get(closed)
        if m is None:
            keep = np.ones(self._reverse.shape[0])
            keep[list(closed)] = 0.0
            d = diags(keep)
            m = (d @ self._reverse @ d).tocsr()
            m.eliminate_zeros()
            self._without[closed] = m
            if len(self._without) > 16:
                self._without.popitem(last=False)
        return m

    def _cached(self, key: object, build: Callable[[], np.ndarray]) -> Sequence[float]:
        got = self._tables.get(key)
        if got is None:
            values = build()
            got = array("d")
            got.frombytes(np.ascontiguousarray(values, dtype=float).tobytes())
            self._tables[key] = got
            if len(self._tables) > self.cache_size:
                self._tables.popitem(last=False)
        else:
            self._tables.move_to_end(key)
        return got


def _search(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    shut: np.ndarray,
    sources: np.ndarray,
    out: np.ndarray,
) -> None:
    """Dijkstra from ``sources`` over a CSR graph's rows (a lazy binary heap):
    ``out[v]`` the least cost, ``inf`` out of reach; a ``shut`` cell is neither
    entered nor left (a shut source keeps its 0)."""
    inf = math.inf
    for v in range(out.shape[0]):
        out[v] = inf
    size = indices.shape[0] + sources.shape[0] + 1
    keys = np.empty(size)
    cells = np.empty(size, np.int64)
    n = 0
    for s in sources:
        if out[s] > 0.0:
            out[s] = 0.0
            n = _push(keys, cells, n, 0.0, s)
    while n > 0:
        d = keys[0]
        u = cells[0]
        n = _pop(keys, cells, n)
        if d > out[u] or shut[u]:
            continue
        for k in range(indptr[u], indptr[u + 1]):
            v = indices[k]
            if shut[v]:
                continue
            nd = d + weights[k]
            if nd < out[v]:
                out[v] = nd
                n = _push(keys, cells, n, nd, v)


def _push(keys: np.ndarray, cells: np.ndarray, n: int, key: float, cell: int) -> int:
    """Put ``(key, cell)`` on the heap of ``n`` entries; its new size."""
    i = n
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        cells[i] = cells[parent]
        i = parent
    keys[i] = key
    cells[i] = cell
    return n + 1


def _pop(keys: np.ndarray, cells: np.ndarray, n: int) -> int:
    """Take the least entry off the heap of ``n`` entries; its new size."""
    n -= 1
    key = keys[n]
    cell = cells[n]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= n:
            break
        if child + 1 < n and keys[child + 1] < keys[child]:
            child += 1
        if keys[child] >= key:
            break
        keys[i] = keys[child]
        cells[i] = cells[child]
        i = child
    if n > 0:
        keys[i] = key
        cells[i] = cell
    return n


_compiled: tuple[Callable[..., None], ...] | None = None
_loaded = False


def _kernels() -> tuple[Callable[..., None], ...] | None:
    """The compiled :func:`_search`, or None (numba off or unable: scipy runs)."""
    global _compiled, _loaded
    if not _loaded:
        _loaded = True
        _compiled = compile_kernels(
            globals(),
            ("_push", "_pop"),
            ("_search",),
            _trial,
            "the compiled guidance search is off, scipy's runs",
        )
    return _compiled


def warm() -> None:
    """Compile (or load) the guidance search now, not in a plan."""
    _kernels()


def _trial(search: Callable[..., None]) -> None:
    """Two cells, one move each way."""
    out = np.empty(2)
    rows = (np.array([0, 1, 2], np.int32), np.array([1, 0], np.int32), np.ones(2))
    search(*rows, np.zeros(2, np.bool_), np.zeros(1, np.int64), out)

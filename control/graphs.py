"""Formation graphs and shapes (thesis §2.2.2, Eq. 2.8-2.12, 2.38-2.40).

A shape is ``n`` mounting points in the load's frame. Its graph is complete
(n(n-1)/2 edges, Eq. 2.8) or minimally rigid (2n - 3 edges, Eq. 2.10, built by a
Henneberg construction). A shape whose rigidity matrix has rank 2n - 3 is
infinitesimally rigid and distance features hold it; a collinear shape is not (every
point can move across the line to first order), so line features hold it instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from control.errors import InvalidShape

__all__ = [
    "Formation",
    "complete_graph",
    "minimally_rigid_graph",
    "regular_polygon",
    "rigidity_matrix",
    "rigidity_rank",
]

Edge = tuple[int, int]
GraphKind = Literal["complete", "minimal"]


def complete_graph(n: int) -> tuple[Edge, ...]:
    """Every pair, ``(i, j)`` with ``i < j``."""
    return tuple((i, j) for i in range(n) for j in range(i + 1, n))


def minimally_rigid_graph(points: np.ndarray) -> tuple[Edge, ...]:
    """2n - 3 edges by Henneberg vertex additions: each new point joins the two placed
    points nearest to it that are not collinear with it, which keeps the graph
    well-conditioned at this shape."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    n = len(pts)
    if n < 2:
        return ()
    centre = pts.mean(axis=0)
    order = list(np.argsort(np.hypot(*(pts - centre).T), kind="stable"))
    # start from the two points farthest apart among the first few for a stable base
    first = order[0]
    second = max(
        (k for k in order if k != first),
        key=lambda k: -np.hypot(*(pts[k] - pts[first])),
    )
    placed = [first, second]
    edges = [tuple(sorted((int(first), int(second))))]
    for k in order:
        if k in placed:
            continue
        ranked = sorted(placed, key=lambda j: np.hypot(*(pts[j] - pts[k])))
        a = ranked[0]
        b = next(
            (
                j
                for j in ranked[1:]
                if abs(_cross(pts[a] - pts[k], pts[j] - pts[k]))
                > 1e-6 * max(1.0, np.hypot(*(pts[j] - pts[k])) ** 2)
            ),
            ranked[1],
        )
        edges.extend([tuple(sorted((int(a), int(k)))), tuple(sorted((int(b), int(k))))])
        placed.append(k)
    return tuple(sorted(edges))  # type: ignore[arg-type]


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def rigidity_matrix(points: np.ndarray, edges: tuple[Edge, ...]) -> np.ndarray:
    """Rows ``(p_i - p_j)`` at i and ``(p_j - p_i)`` at j, ``(m, 2n)`` (Eq. 2.9)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    out = np.zeros((len(edges), 2 * len(pts)))
    for r, (i, j) in enumerate(edges):
        d = pts[i] - pts[j]
        out[r, 2 * i : 2 * i + 2] = d
        out[r, 2 * j : 2 * j + 2] = -d
    return out


def rigidity_rank(
    points: np.ndarray, edges: tuple[Edge, ...], tol: float = 1e-8
) -> int:
    """Rank of the rigidity matrix; 2n - 3 means infinitesimally rigid."""
    if not edges:
        return 0
    sv = np.linalg.svd(rigidity_matrix(points, edges), compute_uv=False)
    return int((sv > tol * max(1.0, sv[0])).sum())


def regular_polygon(n: int, side: float) -> np.ndarray:
    """Vertices of a regular polygon of side ``side`` centred at the origin, its first
    edge parallel to x; two robots make a line of length ``side`` along x."""
    if n < 2:
        raise InvalidShape("a formation needs at least two robots")
    if not (side > 0 and math.isfinite(side)):
        raise InvalidShape("spacing: must be a positive number")
    if n == 2:
        return np.array([[side / 2, 0.0], [-side / 2, 0.0]])
    radius = side / (2 * math.sin(math.pi / n))
    angles = -math.pi / 2 - math.pi / n + 2 * math.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(angles), np.sin(angles)])


@dataclass(frozen=True, eq=False)
class Formation:
    """A rigid team shape: mounting offsets in the load frame, graph, desired distances.

    ``line`` is set for collinear shapes, which are held by line features (see
    :class:`control.tasks.FormationTask`). The load frame's origin is the offsets'
    centroid and its x axis the team's heading.
    """

    offsets: np.ndarray
    edges: tuple[Edge, ...]
    distances: np.ndarray
    line: bool

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.offsets)

    @classmethod
    def polygon(
        cls, n: int, spacing: float = 2.0, graph: GraphKind = "minimal"
    ) -> Formation:
        """A regular polygon of side ``spacing`` (a line for two robots)."""
        return cls.from_offsets(regular_polygon(n, spacing), graph)

    @classmethod
    def from_offsets(
        cls, offsets: np.ndarray, graph: GraphKind = "minimal"
    ) -> Formation:
        """A shape from mounting points; raises :class:`InvalidShape` if degenerate."""
        pts = np.asarray(offsets, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise InvalidShape("offsets: need at least two (x, y) points")
        if not np.isfinite(pts).all():
            raise InvalidShape("offsets: coordinates must be finite")
        pts = pts - pts.mean(axis=0)
        n = len(pts)
        gap = min(
            np.hypot(*(pts[i] - pts[j])) for i in range(n) for j in range(i + 1, n)
        )
        if gap < 1e-6:
            raise InvalidShape("offsets: two mounting points coincide")
        if graph not in ("complete", "minimal"):
            raise InvalidShape(f"graph: must be 'complete' or 'minimal', not {graph!r}")
        edges = complete_graph(n) if graph == "complete" else minimally_rigid_graph(pts)
        return cls.from_graph(pts, edges)

    @classmethod
    def from_graph(cls, offsets: np.ndarray, edges: tuple[Edge, ...]) -> Formation:
        """A shape held by the given edges; :class:`InvalidShape` if flexible."""
        pts = np.asarray(offsets, dtype=float)
        pts = pts - pts.mean(axis=0)
        n = len(pts)
        for i, j in edges:
            if not (0 <= i < n and 0 <= j < n) or i == j:
                raise InvalidShape(f"edge ({i}, {j}): not a pair of distinct robots")
        need = 2 * n - 3
        line = _collinear(pts)
        rank = rigidity_rank(pts, edges)
        if not line and rank < need:
            raise InvalidShape(
                f"graph is flexible: its rigidity matrix has rank {rank}, a rigid "
                f"shape "
                f"of {n} robots needs {need} (at least 2n-3 = {need} well-placed edges)"
            )
        if line and rank < n - 1:
            raise InvalidShape(
                f"graph is flexible: {n} collinear robots need their "
                f"{n - 1} distances along the line held"
            )
        dist = np.array([np.hypot(*(pts[i] - pts[j])) for i, j in edges])
        return cls(pts, tuple(edges), dist, line)

    @classmethod
    def from_distances(
        cls, n: int, edges: tuple[Edge, ...], distances: np.ndarray
    ) -> Formation:
        """Realise desired edge distances as a shape, or say why no shape has them.

        Points are placed one at a time on the intersection of circles about two placed
        neighbours; every other edge must then agree.
        """
        d = np.asarray(distances, dtype=float)
        if len(d) != len(edges) or not (np.isfinite(d).all() and (d > 0).all()):
            raise InvalidShape("distances: one positive number per edge")
        length = {tuple(sorted(e)): float(x) for e, x in zip(edges, d, strict=True)}
        pts: dict[int, np.ndarray] = {0: np.zeros(2)}
        nbr = {
            k: [j for (a, b) in length for j in (a, b) if k in (a, b) and j != k]
            for k in range(n)
        }
        if not nbr[0]:
            raise InvalidShape("robot 0 has no edge")
        first = nbr[0][0]
        pts[first] = np.array([length[(0, first) if first > 0 else (first, 0)], 0.0])
        progress = True
        while len(pts) < n and progress:
            progress = False
            for k in range(n):
                if k in pts:
                    continue
                known = [j for j in nbr[k] if j in pts]
                if len(known) < 2:
                    continue
                a, b = known[0], known[1]
                ra, rb = length[tuple(sorted((a, k)))], length[tuple(sorted((b, k)))]
                p = _circle_intersection(pts[a], ra, pts[b], rb)
                if p is None:
                    raise InvalidShape(
                        f"distances no shape can have: d({a},{k})={ra:g} and "
                        f"d({b},{k})={rb:g} cannot meet with d({a},{b})="
                        f"{np.hypot(*(pts[a] - pts[b])):g} (triangle inequality)"
                    )
                pts[k] = p
                progress = True
        if len(pts) < n:
            raise InvalidShape(
                "graph is flexible: some robot has fewer than two placed neighbours"
            )
        arr = np.array([pts[k] for k in range(n)])
        for (i, j), want in length.items():
            got = float(np.hypot(*(arr[i] - arr[j])))
            if abs(got - want) > 1e-6 * max(1.0, want):
                raise InvalidShape(
                    f"distances no shape can have: edge ({i}, {j}) wants "
                    f"{want:g} but the others force {got:g}"
                )
        return cls.from_graph(arr, tuple(edges))


def _collinear(pts: np.ndarray) -> bool:
    if len(pts) < 3:
        return True
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return bool(sv[1] <= 1e-9 * max(1.0, sv[0]))


def _circle_intersection(
    pa: np.ndarray, ra: float, pb: np.ndarray, rb: float
) -> np.ndarray | None:
    d = float(np.hypot(*(pb - pa)))
    if d < 1e-12 or d > ra + rb + 1e-9 or d < abs(ra - rb) - 1e-9:
        return None
    a = (ra * ra - rb * rb + d * d) / (2 * d)
    h = math.sqrt(max(ra * ra - a * a, 0.0))
    e = (pb - pa) / d
    base = pa + a * e
    return base + h * np.array([-e[1], e[0]])

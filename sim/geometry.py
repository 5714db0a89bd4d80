"""Unmapped obstacles as shapes: closest points and clearances, for many points at once.

Circles and rotated boxes (scenario-format.md ``obstacles``); racks are axis-aligned
boxes. Distances are from a point to the shape's boundary, 0 inside.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from control.jit import compile_kernels
from sim.scenario import BoxObstacle, CircleObstacle

__all__ = [
    "Box",
    "Circle",
    "Shape",
    "Shapes",
    "closest_on_rects",
    "polyline_distance",
    "polylines_distance",
    "shape_of",
    "warm",
]


@dataclass(frozen=True)
class Circle:
    """A disc of ``radius`` m about ``center``."""

    center: tuple[float, float]
    radius: float

    def closest(self, points: np.ndarray) -> np.ndarray:
        """Closest boundary-or-inside point to each of ``points`` ``(k, 2)``."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        c = np.asarray(self.center)
        d = p - c
        dist = np.hypot(d[:, 0], d[:, 1])
        scale = np.where(dist > self.radius, self.radius / np.maximum(dist, 1e-12), 1.0)
        return c + d * scale[:, None]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to the disc (0 inside), ``(k,)``."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return np.maximum(np.hypot(*(p - np.asarray(self.center)).T) - self.radius, 0.0)


@dataclass(frozen=True)
class Box:
    """A rectangle ``size = (length, width)`` about ``center``, turned by ``yaw``."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0

    def _local(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float).reshape(-1, 2) - np.asarray(self.center)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]])

    def closest(self, points: np.ndarray) -> np.ndarray:
        """Closest boundary-or-inside point to each of ``points`` ``(k, 2)``."""
        q = self._local(points)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        q = np.column_stack([np.clip(q[:, 0], -hx, hx), np.clip(q[:, 1], -hy, hy)])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        world = np.column_stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]])
        return world + np.asarray(self.center)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to the box (0 inside), ``(k,)``."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return np.hypot(*(p - self.closest(p)).T)


Shape = Circle | Box


class Shapes:
    """Many shapes packed into arrays, every point against every shape in one pass.

    Each shape is a rounded box: a box of half-sizes ``hx``, ``hy`` turned by its yaw,
    grown by ``radius`` (a circle is a box of no size, a box has no radius), so one
    formula serves both and the closest points are what each shape's own ``closest``
    gives."""

    def __init__(self, shapes: list[Shape] | tuple[Shape, ...]) -> None:
        self.shapes = tuple(shapes)
        k = len(self.shapes)
        boxes = [s if isinstance(s, Box) else None for s in self.shapes]
        self.centre = np.array([s.center for s in self.shapes], dtype=float).reshape(
            k, 2
        )
        yaw = [0.0 if b is None else b.yaw for b in boxes]
        self.cos = np.array([math.cos(a) for a in yaw])
        self.sin = np.array([math.sin(a) for a in yaw])
        self.hx = np.array([0.0 if b is None else b.size[0] / 2 for b in boxes])
        self.hy = np.array([0.0 if b is None else b.size[1] / 2 for b in boxes])
        self.radius = np.array(
            [s.radius if isinstance(s, Circle) else 0.0 for s in self.shapes]
        )
        # no point farther than this from a centre is within 0 of the shape
        self.bound = np.hypot(self.hx, self.hy) + self.radius

    def __len__(self) -> int:
        return len(self.shapes)

    def nearest(
        self, points: np.ndarray, reference: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every shape's closest point to each point, ``(n, k, 2)``, and its
        distance ``(n, k)`` (0 inside): compiled where numba is, else (and with
        ``reference``) through :meth:`closest`."""
        p = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        run = None if reference else _kernels()
        if run is None:
            closest = self.closest(p)
            d = np.hypot(
                closest[..., 0] - p[:, None, 0], closest[..., 1] - p[:, None, 1]
            )
            return closest, d
        out = np.empty((len(p), len(self.shapes), 2))
        dist = np.empty((len(p), len(self.shapes)))
        run[0](
            p, self.centre, self.cos, self.sin, self.hx, self.hy, self.radius, out, dist
        )
        return out, dist

    def _parts(
        self, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The clamped box point in each shape's frame, the offset from it, and its
        length, ``(n, k)`` each."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        dx = p[:, None, 0] - self.centre[:, 0]
        dy = p[:, None, 1] - self.centre[:, 1]
        c, s = self.cos, self.sin
        lx, ly = c * dx + s * dy, c * dy - s * dx
        qx, qy = np.clip(lx, -self.hx, self.hx), np.clip(ly, -self.hy, self.hy)
        ex, ey = lx - qx, ly - qy
        return qx, qy, ex, ey, np.hypot(ex, ey)

    def closest(self, points: np.ndarray) -> np.ndarray:
        """Every shape's closest boundary-or-inside point to each point,
        ``(n, k, 2)``."""
        qx, qy, ex, ey, dist = self._parts(points)
        r = self.radius
        scale = np.where(dist > r, r / np.maximum(dist, 1e-12), 1.0)
        qx += ex * scale
        qy += ey * scale
        c, s = self.cos, self.sin
        out = np.empty((*qx.shape, 2))
        out[..., 0] = c * qx - s * qy + self.centre[:, 0]
        out[..., 1] = s * qx + c * qy + self.centre[:, 1]
        return out

    def distance(self, points: np.ndarray, reference: bool = False) -> np.ndarray:
        """Distance from each point to each shape (0 inside), ``(n, k)``."""
        run = None if reference else _kernels()
        if run is None:
            return np.maximum(self._parts(points)[4] - self.radius, 0.0)
        p = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        out = np.empty((len(p), len(self.shapes)))
        run[1](p, self.centre, self.cos, self.sin, self.hx, self.hy, self.radius, out)
        return out

    def within(
        self, points: np.ndarray, reach: float, reference: bool = False
    ) -> np.ndarray:
        """Whether each point may be within ``reach`` of each shape, ``(n, k)``: a
        cheap test on bounding circles, true for every pair that is."""
        p = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        run = None if reference else _kernels()
        if run is None:
            d = np.hypot(
                p[:, None, 0] - self.centre[:, 0], p[:, None, 1] - self.centre[:, 1]
            )
            return d < self.bound + reach
        out = np.empty((len(p), len(self.shapes)), dtype=np.bool_)
        run[2](p, self.centre, self.bound, float(reach), out)
        return out


def _clamped(
    px: float,
    py: float,
    k: int,
    centre: np.ndarray,
    c: float,
    s: float,
    hx: np.ndarray,
    hy: np.ndarray,
) -> tuple[float, float, float, float]:
    """In shape ``k``'s frame (yaw cos ``c``, sin ``s``): the point of its box
    nearest ``(px, py)`` and the offset from it (:meth:`Shapes._parts`)."""
    dx, dy = px - centre[k, 0], py - centre[k, 1]
    lx, ly = c * dx + s * dy, c * dy - s * dx
    qx = min(max(lx, -hx[k]), hx[k])
    qy = min(max(ly, -hy[k]), hy[k])
    return qx, qy, lx - qx, ly - qy


def _nearest(
    points: np.ndarray,
    centre: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    hx: np.ndarray,
    hy: np.ndarray,
    radius: np.ndarray,
    out: np.ndarray,
    dist: np.ndarray,
) -> None:
    """:meth:`Shapes.nearest`, point by point and shape by shape (the rounded box
    of :class:`Shapes`: clamp in the shape's frame, then out to its radius)."""
    for i in range(points.shape[0]):
        px, py = points[i, 0], points[i, 1]
        for k in range(centre.shape[0]):
            c, s = cos[k], sin[k]
            qx, qy, ex, ey = _clamped(px, py, k, centre, c, s, hx, hy)
            d = math.hypot(ex, ey)
            r = radius[k]
            scale = r / max(d, 1e-12) if d > r else 1.0
            qx += ex * scale
            qy += ey * scale
            ox = c * qx - s * qy + centre[k, 0]
            oy = s * qx + c * qy + centre[k, 1]
            out[i, k, 0], out[i, k, 1] = ox, oy
            dist[i, k] = math.hypot(ox - px, oy - py)


def _clearance(
    points: np.ndarray,
    centre: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    hx: np.ndarray,
    hy: np.ndarray,
    radius: np.ndarray,
    out: np.ndarray,
) -> None:
    """:meth:`Shapes.distance`, point by point and shape by shape."""
    for i in range(points.shape[0]):
        px, py = points[i, 0], points[i, 1]
        for k in range(centre.shape[0]):
            _, _, ex, ey = _clamped(px, py, k, centre, cos[k], sin[k], hx, hy)
            out[i, k] = max(math.hypot(ex, ey) - radius[k], 0.0)


def _bounded(
    points: np.ndarray,
    centre: np.ndarray,
    bound: np.ndarray,
    reach: float,
    out: np.ndarray,
) -> None:
    """:meth:`Shapes.within`, point by point and shape by shape."""
    for i in range(points.shape[0]):
        for k in range(centre.shape[0]):
            d = math.hypot(points[i, 0] - centre[k, 0], points[i, 1] - centre[k, 1])
            out[i, k] = d < bound[k] + reach


_compiled: tuple[Callable[..., None], ...] | None = None
_loaded = False


def _kernels() -> tuple[Callable[..., None], ...] | None:
    """The compiled :func:`_nearest`, :func:`_clearance` and :func:`_bounded`, or
    None (numba off or unable: the numpy passes run)."""
    global _compiled, _loaded
    if not _loaded:
        _loaded = True
        _compiled = compile_kernels(
            globals(),
            ("_clamped",),
            ("_nearest", "_clearance", "_bounded"),
            _trial,
            "the compiled obstacle geometry is off, the numpy passes run",
        )
    return _compiled


def warm() -> None:
    """Compile (or load) the obstacle geometry now, not in a tick."""
    _kernels()


def _trial(
    nearest: Callable[..., None],
    clearance: Callable[..., None],
    bounded: Callable[..., None],
) -> None:
    """One point against one shape through each kernel."""
    p, one = np.zeros((1, 2)), np.ones(1)
    shape = (p, one, one, one, one, one)
    nearest(p, *shape, np.zeros((1, 1, 2)), np.zeros((1, 1)))
    clearance(p, *shape, np.zeros((1, 1)))
    bounded(p, p, one, 1.0, np.zeros((1, 1), np.bool_))


def shape_of(spec: CircleObstacle | BoxObstacle) -> Shape:
    """The shape of a scenario obstacle."""
    if isinstance(spec, CircleObstacle):
        return Circle((spec.center[0], spec.center[1]), spec.radius)
    return Box((spec.center[0], spec.center[1]), (spec.size[0], spec.size[1]), spec.yaw)


def closest_on_rects(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Closest point of every axis-aligned rectangle ``(R, 4)`` (x0, y0, x1, y1) to
    every point ``(n, 2)``, shape ``(n, R, 2)``: racks, all at once."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    r = np.asarray(rects, dtype=float).reshape(-1, 4)
    x = np.clip(p[:, None, 0], r[None, :, 0], r[None, :, 2])
    y = np.clip(p[:, None, 1], r[None, :, 1], r[None, :, 3])
    return np.stack([x, y], axis=-1)


def polyline_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` ``(m, 2)`` to the polyline ``path``."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    q = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(q) == 1:
        return np.hypot(*(p - q[0]).T)
    a, b = q[:-1], q[1:]
    d = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("mkj,kj->mk", p[:, None, :] - a[None], d) / length2, 0.0, 1.0)
    closest = a[None] + t[..., None] * d[None]
    return np.hypot(*(p[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)


def polylines_distance(
    points: np.ndarray, paths: Sequence[np.ndarray], chunk: int = 1 << 20
) -> np.ndarray:
    """Distance from each of ``points`` ``(m, 2)`` to each polyline of ``paths``,
    ``(m, len(paths))``: :func:`polyline_distance` for all of them in one pass over
    their segments (a single-point path is a segment of no length), ``chunk``
    point-segment pairs at a time."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if not len(paths):
        return np.zeros((len(p), 0))
    qs = [np.asarray(q, dtype=float).reshape(-1, 2) for q in paths]
    a = np.vstack([q[:-1] if len(q) > 1 else q for q in qs])
    b = np.vstack([q[1:] if len(q) > 1 else q for q in qs])
    counts = np.array([max(len(q) - 1, 1) for q in qs])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    d = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    out = np.empty((len(p), len(qs)))
    step = max(1, chunk // max(len(a), 1))
    for i in range(0, len(p), step):
        pp = p[i : i + step]
        rel = pp[:, None, :] - a[None]
        t = np.clip(np.einsum("mkj,kj->mk", rel, d) / length2, 0.0, 1.0)
        closest = a[None] + t[..., None] * d[None]
        dist = np.hypot(*(pp[:, None, :] - closest).transpose(2, 0, 1))
        out[i : i + step] = np.minimum.reduceat(dist, starts, axis=1)
    return out

"""Unmapped obstacles as shapes: closest points and clearances, for many points at once.

Circles and rotated boxes (scenario-format.md ``obstacles``); racks are axis-aligned
boxes. Distances are from a point to the shape's boundary, 0 inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.scenario import BoxObstacle, CircleObstacle

__all__ = [
    "Box",
    "Circle",
    "Shape",
    "Shapes",
    "closest_on_rects",
    "polyline_distance",
    "shape_of",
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

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to each shape (0 inside), ``(n, k)``."""
        return np.maximum(self._parts(points)[4] - self.radius, 0.0)

    def within(self, points: np.ndarray, reach: float) -> np.ndarray:
        """Whether each point may be within ``reach`` of each shape, ``(n, k)``: a
        cheap test on bounding circles, true for every pair that is."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        d = np.hypot(
            p[:, None, 0] - self.centre[:, 0], p[:, None, 1] - self.centre[:, 1]
        )
        return d < self.bound + reach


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

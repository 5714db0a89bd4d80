"""Lidar-like sensing of unmapped obstacles (thesis §2.2.4): each robot sees the closest
point of every obstacle within its range, as the thesis' robots saw carton boxes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim.geometry import Shape, Shapes

__all__ = ["closest_points", "sense", "share"]


def closest_points(
    points: np.ndarray, shapes: Sequence[Shape] | Shapes
) -> tuple[np.ndarray, np.ndarray]:
    """Every shape's closest point to every point ``(n, 2)``: ``(n, k, 2)``, and
    the distances ``(n, k)`` (0 inside a shape)."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if not len(shapes):
        return np.zeros((len(p), 0, 2)), np.zeros((len(p), 0))
    packed = shapes if isinstance(shapes, Shapes) else Shapes(list(shapes))
    return packed.nearest(p)


def sense(
    points: np.ndarray, shapes: Sequence[Shape], reach: float = 3.0
) -> list[np.ndarray]:
    """For each point ``(n, 2)``, the closest points ``(k_i, 2)`` of the shapes whose
    boundary lies within ``reach`` metres."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if not shapes:
        return [np.zeros((0, 2)) for _ in p]
    closest, dist = closest_points(p, shapes)
    return [closest[i][dist[i] < reach] for i in range(len(p))]


def share(seen: Sequence[np.ndarray]) -> np.ndarray:
    """What a team knows: all its members' sensed points (the idea of Eq. 2.30)."""
    parts = [np.asarray(s, dtype=float).reshape(-1, 2) for s in seen]
    return np.vstack(parts) if parts else np.zeros((0, 2))

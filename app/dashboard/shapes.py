"""What the scene draws with: colours by stage or charge, and the meshes of racks,
robots and loads (closed prisms over outlines)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.runtime import RobotView

__all__ = [
    "CHARGING_COLOR",
    "DROPOFF_COLOR",
    "PATH_COLOR",
    "PICKUP_COLOR",
    "STAGE_COLORS",
    "circle",
    "prism",
    "robot_colors",
    "robot_instances",
    "robot_mesh",
    "yaw_wxyz",
]

# what a robot is doing, by its stage; saturated and apart so a screenshot can tell
STAGE_COLORS: dict[str, tuple[int, int, int]] = {
    "idle": (120, 144, 156),
    "aside": (255, 214, 0),
    "to_pickup": (33, 120, 243),
    "carrying": (0, 200, 83),
    "gathering": (170, 0, 255),
    "S1": (255, 109, 0),
    "S2": (0, 184, 212),
    "offline": (213, 0, 0),
}
BUSY = (33, 120, 243)
PATH_COLOR = (84, 110, 122)
PICKUP_COLOR = (0, 137, 123)
DROPOFF_COLOR = (194, 24, 91)
NO_SHADOW: dict[str, Any] = {"cast_shadow": False, "receive_shadow": False}
BODY_H = 0.35  # robot body height (m)
LOAD_Z = 0.55  # underside of a carried load


def prism(outline: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism over a convex, counter-clockwise outline ``(K, 2)``: vertices
    and triangles for a mesh."""
    k = len(outline)
    bottom = np.column_stack([outline, np.full(k, z0)])
    top = np.column_stack([outline, np.full(k, z1)])
    vertices = np.vstack([bottom, top]).astype(np.float32)
    faces = []
    for i in range(1, k - 1):
        faces.append((0, i + 1, i))  # bottom, facing down
        faces.append((k, k + i, k + i + 1))  # top, facing up
    for i in range(k):
        j = (i + 1) % k
        faces.append((i, j, k + j))
        faces.append((i, k + j, k + i))
    return vertices, np.asarray(faces, dtype=np.uint32)


def circle(radius: float, sides: int = 20) -> np.ndarray:
    """A regular ``sides``-gon of ``radius``, counter-clockwise ``(sides, 2)``."""
    a = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def robot_mesh(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A disc body with a wedge on its nose (+x), so the heading shows from above."""
    body_v, body_f = prism(circle(radius), 0.0, BODY_H)
    nose = np.array(
        [
            [radius * 0.35, -radius * 0.45],
            [radius * 1.15, 0.0],
            [radius * 0.35, radius * 0.45],
        ]
    )
    nose_v, nose_f = prism(nose, BODY_H, BODY_H + 0.08)
    return (
        np.vstack([body_v, nose_v]),
        np.vstack([body_f, nose_f + len(body_v)]).astype(np.uint32),
    )


def yaw_wxyz(theta: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, 4)`` (w, x, y, z) of rotations by ``theta`` about +z."""
    half = np.asarray(theta, dtype=float) / 2.0
    out = np.zeros((len(half), 4), dtype=np.float32)
    out[:, 0] = np.cos(half)
    out[:, 3] = np.sin(half)
    return out


def robot_colors(robots: Sequence[RobotView], by_charge: bool = False) -> np.ndarray:
    """One colour per robot ``(N, 3)`` by what it is doing (:data:`STAGE_COLORS`),
    or, ``by_charge``, from red (empty) to green (full), charging ones blue."""
    if by_charge:
        out = []
        for r in robots:
            if r.battery is None:
                out.append(STAGE_COLORS.get(r.stage if r.online else "offline", BUSY))
            elif r.battery.charging:
                out.append(CHARGING_COLOR)
            else:
                s = min(max(r.battery.soc, 0.0), 1.0)
                out.append((int(220 * (1 - s)), int(200 * s), 40))
        return np.array(out, dtype=np.uint8).reshape(-1, 3)
    return np.array(
        [STAGE_COLORS.get(r.stage if r.online else "offline", BUSY) for r in robots],
        dtype=np.uint8,
    ).reshape(-1, 3)


CHARGING_COLOR = (30, 120, 255)
"""Robots on a charger, coloured by charge."""


def robot_instances(
    robots: Sequence[RobotView], by_charge: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``(N, 3)``, orientations ``(N, 4)`` and colours of the robots."""
    pose = np.array([(r.x, r.y, r.theta) for r in robots], dtype=float).reshape(-1, 3)
    positions = np.column_stack([pose[:, :2], np.zeros(len(pose))]).astype(np.float32)
    return positions, yaw_wxyz(pose[:, 2]), robot_colors(robots, by_charge)

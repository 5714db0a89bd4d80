"""Fixtures for the control tests: a Husky-like model and a plain integrator loop."""

from __future__ import annotations

import numpy as np
import pytest

from control import DiffDrive, FormationController, integrate, offset_points


@pytest.fixture
def husky() -> DiffDrive:
    """The thesis' robot: r = 0.165 m, b = 0.555 m, l = 0.2 m, 6 rad/s wheels."""
    return DiffDrive(0.165, 0.555, 0.2, 6.0)


def sense(
    points: np.ndarray, circles: list[tuple[float, float, float]], reach: float = 3.0
) -> list[np.ndarray]:
    """Closest point of each circular obstacle within ``reach`` of each point."""
    out = []
    for p in points:
        seen = []
        for cx, cy, r in circles:
            d = p - np.array([cx, cy])
            dist = float(np.hypot(*d))
            if dist - r < reach:
                seen.append(np.array([cx, cy]) + d / dist * r)
        out.append(np.array(seen).reshape(-1, 2))
    return out


def run(
    controller: FormationController,
    poses: np.ndarray,
    seconds: float,
    circles: list[tuple[float, float, float]] | None = None,
    dt: float = 0.05,
):
    """Integrate with exact unicycle steps; yields (poses, commands, report)."""
    for _ in range(int(seconds / dt)):
        pts = offset_points(poses, controller.model.offset)
        obstacles = sense(pts, circles) if circles else None
        commands, report = controller.step(poses, dt, obstacles)
        yield poses, commands, report
        poses = integrate(poses, commands, dt)

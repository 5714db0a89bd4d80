"""Kinematics: offset point model, J_x, wheel speeds, exact integration."""

from __future__ import annotations

import numpy as np
import pytest

from control import (
    ControlError,
    DiffDrive,
    commands_for_point_velocities,
    integrate,
    jx,
    offset_points,
    saturate,
    wheel_speeds,
)


def test_jx_gives_the_control_point_velocity(husky: DiffDrive, rng) -> None:
    """J_x u equals the finite-difference velocity of the control points (Eq. 2.5)."""
    poses = np.column_stack([rng.uniform(-5, 5, (4, 2)), rng.uniform(-3, 3, 4)])
    u = rng.uniform(-0.5, 0.5, 8)
    h = 1e-6
    moved = integrate(poses, u.reshape(4, 2), h)
    fd = (offset_points(moved, husky.offset) - offset_points(poses, husky.offset)) / h
    assert (jx(poses, husky.offset) @ u) == pytest.approx(fd.ravel(), abs=1e-5)


def test_zero_command_leaves_robots_still(rng) -> None:
    """Integrating a zero command changes nothing."""
    poses = np.column_stack([rng.uniform(-5, 5, (3, 2)), rng.uniform(-3, 3, 3)])
    assert integrate(poses, np.zeros((3, 2)), 1.0) == pytest.approx(poses)


def test_exact_integration_of_a_circle() -> None:
    """v = 1, omega = 1 for pi seconds is a half circle of radius 1."""
    end = integrate(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0]]), np.pi)
    assert end[0] == pytest.approx([0.0, 2.0, np.pi], abs=1e-9)


def test_wheel_speeds_and_saturation(husky: DiffDrive) -> None:
    """Eq. 2.52, and saturate() keeps both wheels within the limit, direction kept."""
    ws = wheel_speeds(np.array([[0.33, 0.0], [0.0, 1.0]]), husky)
    assert ws[0] == pytest.approx([2.0, 2.0])
    assert ws[1] == pytest.approx([-0.2775 / 0.165, 0.2775 / 0.165])
    u = saturate(np.array([[3.0, 2.0], [0.1, 0.0]]), husky)
    assert np.abs(wheel_speeds(u, husky)).max() <= husky.max_wheel_speed + 1e-12
    assert u[0, 1] / u[0, 0] == pytest.approx(2.0 / 3.0)
    assert u[1] == pytest.approx([0.1, 0.0])


def test_point_velocity_inverse(rng, husky: DiffDrive) -> None:
    """B^-1 gives commands whose control points move as asked."""
    poses = np.column_stack([rng.uniform(-5, 5, (3, 2)), rng.uniform(-3, 3, 3)])
    want = rng.uniform(-1, 1, (3, 2))
    u = commands_for_point_velocities(poses, want, husky.offset)
    assert jx(poses, husky.offset) @ u.ravel() == pytest.approx(want.ravel())


def test_model_validates_its_fields() -> None:
    """Every DiffDrive parameter must be positive."""
    with pytest.raises(ControlError, match="offset"):
        DiffDrive(offset=0.0)

"""Differential-drive kinematics about an offset control point (thesis §2.2.1).

Poses are ``(n, 3)`` arrays ``[x, y, theta]`` of the axle centres (m, rad); commands
``(n, 2)`` arrays ``[v, omega]`` (m/s, rad/s); the stacked command vector ``u`` is
``[v_1, omega_1, ..., v_n, omega_n]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.errors import ControlError

__all__ = [
    "DiffDrive",
    "b_matrix",
    "commands_for_point_velocities",
    "integrate",
    "jx",
    "jx_blocks",
    "offset_points",
    "points_at",
    "saturate",
    "sinc",
    "wheel_speeds",
]


@dataclass(frozen=True)
class DiffDrive:
    """A differential-drive robot: wheel radius r and base b (m), offset l (m, Eq. 2.3),
    wheel speed limit (rad/s)."""

    wheel_radius: float = 0.165
    wheel_base: float = 0.555
    offset: float = 0.2
    max_wheel_speed: float = 6.0

    def __post_init__(self) -> None:
        for name in ("wheel_radius", "wheel_base", "offset", "max_wheel_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ControlError(f"DiffDrive.{name}: must be a positive number")

    @property
    def max_speed(self) -> float:
        """Top linear speed (m/s), both wheels at the limit."""
        return self.wheel_radius * self.max_wheel_speed


def offset_points(poses: np.ndarray, offset: float) -> np.ndarray:
    """Control points ``p_i = (x + l cos theta, y + l sin theta)`` (Eq. 2.3)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    return points_at(poses, np.cos(poses[:, 2]), np.sin(poses[:, 2]), offset)


def points_at(
    poses: np.ndarray, c: np.ndarray, s: np.ndarray, offset: float
) -> np.ndarray:
    """:func:`offset_points` for headings whose ``cos`` and ``sin`` are known."""
    out = np.empty((len(poses), 2))
    out[:, 0] = poses[:, 0] + offset * c
    out[:, 1] = poses[:, 1] + offset * s
    return out


def b_matrix(theta: float, offset: float) -> np.ndarray:
    """``B(theta)`` of Eq. 2.4: control-point velocity from ``[v, omega]``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -offset * s], [s, offset * c]])


def jx(poses: np.ndarray, offset: float) -> np.ndarray:
    """Block-diagonal ``J_x`` of Eq. 2.5, ``(2n, 2n)``: ``v = J_x u``."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    return jx_blocks(np.cos(poses[:, 2]), np.sin(poses[:, 2]), offset)


def jx_blocks(c: np.ndarray, s: np.ndarray, offset: float) -> np.ndarray:
    """``J_x`` from each robot's ``cos`` and ``sin`` (scaled, for a mid-step
    heading): the 2x2 blocks ``B(theta_i)`` on the diagonal."""
    n = len(c)
    out = np.zeros((2 * n, 2 * n))
    flat = out.reshape(-1)
    a, b, cc, d = _diagonal_blocks(n)
    flat[a] = c
    flat[b] = -offset * s
    flat[cc] = s
    flat[d] = offset * c
    return out


_BLOCKS: dict[int, tuple[np.ndarray, ...]] = {}


def _diagonal_blocks(n: int) -> tuple[np.ndarray, ...]:
    """Flat indices, robot by robot, of the entries (2i, 2i), (2i, 2i+1),
    (2i+1, 2i) and (2i+1, 2i+1) of a ``(2n, 2n)`` matrix."""
    idx = _BLOCKS.get(n)
    if idx is None:
        top = np.arange(n) * (4 * n + 2)
        idx = _BLOCKS[n] = (top, top + 1, top + 2 * n, top + 2 * n + 1)
    return idx


def wheel_speeds(commands: np.ndarray, model: DiffDrive) -> np.ndarray:
    """Left and right wheel speeds (rad/s) of Eq. 2.52, ``(n, 2)``."""
    u = np.asarray(commands, dtype=float).reshape(-1, 2)
    half = (0.5 * model.wheel_base) * u[:, 1:]
    return np.concatenate((u[:, :1] - half, u[:, :1] + half), axis=1) / (
        model.wheel_radius
    )


def saturate(commands: np.ndarray, model: DiffDrive) -> np.ndarray:
    """Scale each robot's command down so neither wheel exceeds its limit."""
    u = np.asarray(commands, dtype=float).reshape(-1, 2)
    # the faster wheel turns at (|v| + b/2 |omega|) / r
    peak = (np.abs(u[:, 0]) + (0.5 * model.wheel_base) * np.abs(u[:, 1])) / (
        model.wheel_radius
    )
    over = peak > model.max_wheel_speed
    if not over.any():
        return u.copy()
    scale = np.ones(len(u))
    scale[over] = model.max_wheel_speed / peak[over]
    return u * scale[:, None]


def commands_for_point_velocities(
    poses: np.ndarray, velocities: np.ndarray, offset: float
) -> np.ndarray:
    """``u_i = B(theta_i)^-1 pdot_i``: commands moving the control points as asked."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    vel = np.asarray(velocities, dtype=float).reshape(-1, 2)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    v = c * vel[:, 0] + s * vel[:, 1]
    w = (-s * vel[:, 0] + c * vel[:, 1]) / offset
    return np.column_stack([v, w])


def sinc(h: np.ndarray) -> np.ndarray:
    """``sin(h) / h`` of each angle, 1 at 0 (and below 1e-8, where doubles give 1)."""
    small = np.abs(h) < 1e-8
    out: np.ndarray = np.sin(h) / np.where(small, 1.0, h)
    out[small] = 1.0
    return out


def integrate(poses: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
    """Exact unicycle motion (Eq. 2.2) over ``dt`` seconds at constant commands.

    The arc's chord: a robot turning at ``omega`` moves ``v dt sinc(omega dt / 2)``
    along its mid-step heading (the same as ``v / omega (sin th' - sin th)``, ...,
    and well defined at ``omega = 0``)."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    u = np.asarray(commands, dtype=float).reshape(-1, 2)
    half = (0.5 * dt) * u[:, 1]
    chord = (dt * u[:, 0]) * sinc(half)
    mid = p[:, 2] + half
    end = mid + half
    out = np.empty((len(p), 3))
    out[:, 0] = p[:, 0] + chord * np.cos(mid)
    out[:, 1] = p[:, 1] + chord * np.sin(mid)
    out[:, 2] = np.arctan2(np.sin(end), np.cos(end))
    return out

"""The consensus (flocking) formation law the thesis compares against (§2.2.3-2.2.4).

Eq. 2.28: each control point moves by the gradient of a pairwise potential towards
distance d from its neighbours (with an integral term), a saturated pull towards the
goal, and a repulsion from the obstacles it senses itself. Eq. 2.30 adds its
neighbours' obstacle terms, so the team swerves together. Gains default to Table 2.1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from control.kinematics import (
    DiffDrive,
    commands_for_point_velocities,
    offset_points,
    saturate,
)

__all__ = ["ConsensusController", "ConsensusParams", "bump", "sigma_norm"]


@dataclass(frozen=True)
class ConsensusParams:
    """Table 2.1: a, b, h, epsilon, K_p, K_i, c_1^beta, c_1^gamma, d, d', c; the
    saturation of the goal pull is +-0.3 (§2.2.5). ``shared`` selects Eq. 2.30."""

    a: float = 1.0
    b: float = 1.0
    h: float = 0.2
    epsilon: float = 0.1
    k_p: float = 0.2
    k_i: float = 0.05
    c1_beta: float = 0.3
    c1_gamma: float = 0.25
    d: float = 2.0
    d_obstacle: float = 1.5
    c: float = 2.5
    saturation: float = 0.3
    shared: bool = False

    @classmethod
    def eq_2_28(cls) -> ConsensusParams:
        """Own obstacles only, interaction range 2.5 m."""
        return cls(c=2.5, shared=False)

    @classmethod
    def eq_2_30(cls) -> ConsensusParams:
        """Neighbours' obstacles too, range 5 m (every member a neighbour)."""
        return cls(c=5.0, shared=True)


def sigma_norm(z: np.ndarray, eps: float) -> np.ndarray:
    """``||z||_sigma`` of Eq. 2.15 over the last axis."""
    return (np.sqrt(1.0 + eps * np.sum(z * z, axis=-1)) - 1.0) / eps


def bump(z: np.ndarray, h: float) -> np.ndarray:
    """``rho_h`` of Eq. 2.14."""
    z = np.asarray(z, dtype=float)
    out = np.where(z < h, 1.0, 0.5 * (1 + np.cos(np.pi * (z - h) / (1 - h))))
    return np.where(z > 1.0, 0.0, out)


def _sigma1(z: np.ndarray) -> np.ndarray:
    return z / np.sqrt(1.0 + z * z)


class ConsensusController:
    """Eq. 2.28 (or Eq. 2.30 with ``shared``) on the control points, then
    ``u = B^-1 v`` per robot, within wheel limits."""

    def __init__(self, model: DiffDrive, params: ConsensusParams | None = None) -> None:
        self.model = model
        self.p = params or ConsensusParams()
        self._integral: np.ndarray | None = None
        self.goal = np.zeros(2)

    def set_goal(self, x: float, y: float) -> None:
        """The point p_r every robot is pulled towards."""
        self.goal = np.array([x, y], dtype=float)

    def _phi_alpha(self, z: np.ndarray) -> np.ndarray:
        p = self.p
        e = abs(p.a - p.b) / math.sqrt(4 * p.a * p.b)
        d_s = sigma_norm(np.array([p.d, 0.0]), p.epsilon)
        c_s = sigma_norm(np.array([p.c, 0.0]), p.epsilon)
        phi = 0.5 * ((p.a + p.b) * _sigma1(z - d_s + e) + (p.a - p.b))
        return bump(z / c_s, p.h) * phi

    def _phi_beta(self, z: np.ndarray) -> np.ndarray:
        p = self.p
        d_s = sigma_norm(np.array([p.d_obstacle, 0.0]), p.epsilon)
        return bump(z / d_s, p.h) * (_sigma1(z - d_s) - 1.0)

    def point_velocities(
        self, points: np.ndarray, obstacles: Sequence[np.ndarray], dt: float
    ) -> np.ndarray:
        """Control-point velocities ``(n, 2)`` of Eq. 2.28 / 2.31."""
        p = self.p
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        n = len(pts)
        diff = pts[None, :, :] - pts[:, None, :]  # p_j - p_i
        dist = np.hypot(diff[..., 0], diff[..., 1])
        neighbour = (dist < p.c) & ~np.eye(n, dtype=bool)
        nij = diff / np.sqrt(1 + p.epsilon * dist**2)[..., None]
        grad = self._phi_alpha(sigma_norm(diff, p.epsilon))[..., None] * nij
        term = np.where(neighbour[..., None], grad, 0.0).sum(axis=1)
        if self._integral is None:
            self._integral = np.zeros_like(term)
        self._integral += term * dt
        own = np.zeros((n, 2))
        for i, obs in enumerate(obstacles):
            o = np.asarray(obs, dtype=float).reshape(-1, 2)
            if len(o):
                d = o - pts[i]
                n_hat = d / np.sqrt(1 + p.epsilon * np.sum(d * d, axis=1))[:, None]
                own[i] = (
                    self._phi_beta(sigma_norm(d, p.epsilon))[:, None] * n_hat
                ).sum(0)
        avoid = p.c1_beta * own
        if p.shared:
            avoid = avoid + np.where(neighbour[..., None], own[None, :, :], 0.0).sum(
                axis=1
            )
        pull = np.clip(p.c1_gamma * (pts - self.goal), -p.saturation, p.saturation)
        return p.k_p * term + p.k_i * self._integral - pull + avoid

    def step(
        self, poses: np.ndarray, dt: float, obstacles: Sequence[np.ndarray]
    ) -> np.ndarray:
        """Commands ``(n, 2)`` for a tick; ``obstacles[i]``: robot i's sensed points."""
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        v = self.point_velocities(
            offset_points(poses, self.model.offset), obstacles, dt
        )
        return saturate(
            commands_for_point_velocities(poses, v, self.model.offset), self.model
        )

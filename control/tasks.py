"""Equality tasks of the HQP (thesis §2.3.1, §2.3.3): ``A u = b`` in command space.

Each task has features ``s(p)`` of the control points, their Jacobian ``J_s`` (Eq. 2.32)
and a proportional law ``J_s J_x u = sdot* - lambda (s - s*)`` (Eq. 2.34), so
``A = J_s J_x`` and ``b = sdot* - lambda (s - s*)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from control.errors import ControlError
from control.graphs import Formation
from control.kinematics import jx_blocks, points_at, sinc

__all__ = ["Equality", "FormationTask", "NavigationTask", "TeamState", "wrap_angle"]


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """An angle in (-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


class Equality(NamedTuple):
    """``min ||A u - b||^2`` for one level: ``A`` is ``(rows, 2n)``."""

    A: np.ndarray
    b: np.ndarray
    name: str


@dataclass(frozen=True, eq=False)
class TeamState:
    """Robot poses ``(n, 3)`` and offset l; control points and ``J_x`` derived once.

    ``turn``: each robot's expected turn over the coming step (rad, ``omega dt``).
    Held constant over a step, a command moves the control point by exactly
    ``sinc(turn/2) dt J(theta + turn/2) u``, so ``J_x`` is taken at the mid-step
    heading: without that, a robot turning hard drifts off its formation by
    ``l (omega dt)^2 / 2`` every step.
    """

    poses: np.ndarray
    offset: float
    turn: np.ndarray | None = None
    points: np.ndarray = field(init=False)
    Jx: np.ndarray = field(init=False)
    cos: np.ndarray = field(init=False)  # of each heading
    sin: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=float).reshape(-1, 3)
        object.__setattr__(self, "poses", poses)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        object.__setattr__(self, "cos", c)
        object.__setattr__(self, "sin", s)
        object.__setattr__(self, "points", points_at(poses, c, s, self.offset))
        if self.turn is None:
            object.__setattr__(self, "Jx", jx_blocks(c, s, self.offset))
            return
        half = 0.5 * np.asarray(self.turn, dtype=float).reshape(-1)
        k = sinc(half)  # J(theta + turn/2) sinc(turn/2)
        mid = poses[:, 2] + half
        jx_mid = jx_blocks(np.cos(mid) * k, np.sin(mid) * k, self.offset)
        object.__setattr__(self, "Jx", jx_mid)

    @classmethod
    def derived(
        cls,
        poses: np.ndarray,
        offset: float,
        turn: np.ndarray | None,
        points: np.ndarray,
        Jx: np.ndarray,
        cos: np.ndarray,
        sin: np.ndarray,
    ) -> TeamState:
        """A state whose derived arrays were computed already (by the compiled
        tick, :func:`control.team_kernel.state`), as ``__post_init__`` computes
        them."""
        out = object.__new__(cls)
        for name, value in (
            ("poses", poses),
            ("offset", offset),
            ("turn", turn),
            ("points", points),
            ("Jx", Jx),
            ("cos", cos),
            ("sin", sin),
        ):
            object.__setattr__(out, name, value)
        return out

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.poses)


class FormationTask:
    """Hold the team's shape (Eq. 2.38-2.41).

    Features are the edge distances ``d_ij = ||p_j - p_i||``. A collinear shape is not
    infinitesimally rigid under distances, so a line is held by the distance between its
    ends and, for each robot between, its coordinate along and across the end-to-end
    line (2n - 3 features, full rank at the shape).
    """

    def __init__(self, formation: Formation, gain: float = 1.0) -> None:
        if not (gain > 0 and math.isfinite(gain)):
            raise ControlError("FormationTask.gain: must be a positive number")
        self.formation = formation
        self.gain = float(gain)
        f = formation
        self._edge_i = np.array([e[0] for e in f.edges], dtype=np.int64)
        self._edge_j = np.array([e[1] for e in f.edges], dtype=np.int64)
        self._ends: tuple[int, int] | None = None
        self._middle: list[int] = []
        self._entries_n = -1
        self._entry_idx: tuple[np.ndarray, ...] = ()
        if f.line and f.n > 2:
            axis = f.offsets[np.argmax(np.hypot(*f.offsets.T))] - f.offsets.mean(axis=0)
            axis = axis / np.hypot(*axis)
            along = f.offsets @ axis
            order = np.argsort(along)
            self._ends = (int(order[0]), int(order[-1]))
            self._middle = [int(k) for k in order[1:-1]]
            a = f.offsets[self._ends[0]]
            length = float(along[order[-1]] - along[order[0]])
            self._target = np.concatenate(
                [
                    [length],
                    [float((f.offsets[k] - a) @ axis) for k in self._middle],
                    np.zeros(len(self._middle)),
                ]
            )
        else:
            self._target = f.distances.copy()

    @property
    def rows(self) -> int:
        """Number of features."""
        return len(self._target)

    @property
    def line_features(self) -> bool:
        """A line of three or more, held by line features, not distances."""
        return self._ends is not None

    @property
    def edge_i(self) -> np.ndarray:
        """First robot of each edge (the distance features' order)."""
        return self._edge_i

    @property
    def edge_j(self) -> np.ndarray:
        """Second robot of each edge."""
        return self._edge_j

    @property
    def target(self) -> np.ndarray:
        """The features' values at the shape ``s*``."""
        return self._target

    def features(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Features ``s`` and their Jacobian in control-point space ``(rows, 2n)``."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        n = len(p)
        if self._ends is None:
            i, j = self._edge_i, self._edge_j
            dx, dy = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]
            d = np.hypot(dx, dy)
            inv = 1.0 / np.maximum(d, 1e-12)
            ux, uy = dx * inv, dy * inv
            J = np.zeros((len(i), 2 * n))
            # row r's entries at columns 2i, 2i+1 (-unit) and 2j, 2j+1 (+unit)
            flat = J.reshape(-1)
            ix, iy, jx_, jy = self._entries(n)
            flat[ix] = -ux
            flat[iy] = -uy
            flat[jx_] = ux
            flat[jy] = uy
            return d, J
        a, b = self._ends
        e = p[b] - p[a]
        L = float(np.hypot(*e))
        eh = e / max(L, 1e-12)
        perp_e = np.array([-eh[1], eh[0]])
        proj = (np.eye(2) - np.outer(eh, eh)) / max(L, 1e-12)
        m = len(self._middle)
        s = np.zeros(1 + 2 * m)
        J = np.zeros((1 + 2 * m, 2 * n))
        s[0] = L
        J[0, 2 * a : 2 * a + 2] = -eh
        J[0, 2 * b : 2 * b + 2] = eh
        for r, k in enumerate(self._middle):
            w = p[k] - p[a]
            t = float(w @ eh)
            perp_w = np.array([-w[1], w[0]])
            s[1 + r] = t
            s[1 + m + r] = float(perp_e @ w)
            dt_de = (w - t * eh) / max(L, 1e-12)
            dh_de = -(perp_w @ proj)
            J[1 + r, 2 * k : 2 * k + 2] = eh
            J[1 + r, 2 * a : 2 * a + 2] = -eh - dt_de
            J[1 + r, 2 * b : 2 * b + 2] = dt_de
            J[1 + m + r, 2 * k : 2 * k + 2] = perp_e
            J[1 + m + r, 2 * a : 2 * a + 2] = -perp_e - dh_de
            J[1 + m + r, 2 * b : 2 * b + 2] = dh_de
        return s, J

    def _entries(self, n: int) -> tuple[np.ndarray, ...]:
        """Flat indices in the ``(edges, 2n)`` Jacobian of each edge's entries at
        columns 2i, 2i+1, 2j and 2j+1."""
        if self._entries_n != n:
            i, j = self._edge_i, self._edge_j
            base = np.arange(len(i)) * (2 * n)
            self._entry_idx = (
                base + 2 * i,
                base + 2 * i + 1,
                base + 2 * j,
                base + 2 * j + 1,
            )
            self._entries_n = n
        return self._entry_idx

    def errors(self, points: np.ndarray) -> np.ndarray:
        """``|d_ij - d*_ij|`` over the graph's edges (m), whatever the features are."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        diff = p[self._edge_j] - p[self._edge_i]
        return np.abs(np.hypot(diff[:, 0], diff[:, 1]) - self.formation.distances)

    def equation(self, state: TeamState, error: np.ndarray | None = None) -> Equality:
        """``J_f J_x u = -lambda_f (s - s*)`` (Eq. 2.41)."""
        s, J = self.features(state.points)
        return Equality(J @ state.Jx, -self.gain * (s - self._target), "formation")


class NavigationTask:
    """Drive the team's centroid and heading (Eq. 2.42-2.47), optionally along a moving
    waypoint with feed-forward velocity.

    The heading point uses weights ``a_i = 1/n + c_i`` with ``c`` along the shape's
    principal axis, so the heading feature is defined for any shape, lines included;
    the load's heading is that feature minus the constant angle ``alpha`` it has at
    the desired shape.
    """

    def __init__(
        self,
        formation: Formation,
        gain_position: float = 0.5,
        gain_heading: float = 0.5,
        max_speed: float | None = None,
        max_turn: float | None = None,
    ) -> None:
        if not (gain_position > 0 and gain_heading > 0):
            raise ControlError("NavigationTask gains: must be positive")
        self.formation = formation
        self.gain_position = float(gain_position)
        self.gain_heading = float(gain_heading)
        self.max_speed = max_speed
        self.max_turn = max_turn
        off = formation.offsets - formation.offsets.mean(axis=0)
        _, _, vt = np.linalg.svd(off, full_matrices=False)
        axis = vt[0]
        if axis[0] < 0 or (abs(axis[0]) < 1e-12 and axis[1] < 0):
            axis = -axis
        proj = off @ axis
        self.c = proj / float(proj @ proj)
        self.weights = 1.0 / formation.n + self.c
        hx, hy = self.c @ off[:, 0], self.c @ off[:, 1]
        self.alpha = math.atan2(hy, hx)
        self.target = np.zeros(3)
        self.velocity = np.zeros(3)
        self.hold_heading = True
        self._centroid_rows: np.ndarray | None = None

    def set_target(
        self,
        x: float,
        y: float,
        heading: float | None = None,
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Goal pose of the load (m, rad; None: keep the current heading) and the
        goal's own velocity ``(vx, vy, omega)`` for a moving waypoint."""
        self.target = np.array([x, y, 0.0 if heading is None else heading], dtype=float)
        self.hold_heading = heading is None
        self.velocity = np.asarray(velocity, dtype=float)

    def pose(self, points: np.ndarray) -> np.ndarray:
        """Centroid and load heading ``[x_c, y_c, theta]`` of the control points."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        X, Y = self.c @ p
        cx, cy = p.sum(axis=0) / len(p)
        a = math.atan2(Y, X) - self.alpha
        return np.array([cx, cy, math.atan2(math.sin(a), math.cos(a))])

    def features(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[x_c, y_c, theta_c]`` and the Jacobian of Eq. 2.45, ``(3, 2n)``."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return self.pose(p), self._jacobian(p)

    def _jacobian(self, p: np.ndarray) -> np.ndarray:
        n = len(p)
        X, Y = (self.c @ p).tolist()
        q = X * X + Y * Y
        if self._centroid_rows is None or len(self._centroid_rows[0]) != 2 * n:
            rows = np.zeros((2, 2 * n))
            rows[0, 0::2] = 1.0 / n
            rows[1, 1::2] = 1.0 / n
            self._centroid_rows = rows
        J = np.empty((3, 2 * n))
        J[:2] = self._centroid_rows
        J[2, 0::2] = (-Y / q) * self.c
        J[2, 1::2] = (X / q) * self.c
        return J

    def error(self, points: np.ndarray) -> np.ndarray:
        """Pose minus target, heading wrapped (0 when holding the heading)."""
        return self.error_at(self.pose(points))

    def error_at(self, pose: np.ndarray) -> np.ndarray:
        """:meth:`error` for a pose already found by :meth:`pose`."""
        e = pose - self.target
        e[2] = 0.0 if self.hold_heading else float(wrap_angle(e[2]))
        return e

    def equation(self, state: TeamState, error: np.ndarray | None = None) -> Equality:
        """``J_n J_x u = sdot* - (lambda_p e_p, lambda_theta e_theta)`` (Eq. 2.47);
        the position term is capped at ``max_speed`` (m/s) and the turn at ``max_turn``
        (rad/s), so a far goal does not drive the wheels into their limits."""
        J = self._jacobian(state.points)
        e = self.error(state.points) if error is None else error
        return Equality(J @ state.Jx, self.rate(e), "navigation")

    def rate(self, error: np.ndarray) -> np.ndarray:
        """The wanted pose rate ``b`` of :meth:`equation` for a pose ``error``."""
        ex, ey, et = error.tolist()
        px, py = -self.gain_position * ex, -self.gain_position * ey
        pt = -self.gain_heading * et
        if self.max_speed is not None:
            norm = math.hypot(px, py)
            if norm > self.max_speed:
                px, py = px * self.max_speed / norm, py * self.max_speed / norm
        if self.max_turn is not None:
            pt = min(max(pt, -self.max_turn), self.max_turn)
        vx, vy, vt = self.velocity.tolist()
        return np.array([vx + px, vy + py, vt + pt])

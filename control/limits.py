"""Inequality tasks of the HQP: ``C u <= d`` in command space (thesis Eq. 2.48-2.53).

Wheel limits are hard (physics); obstacle and separation limits are soft: when no
command can satisfy them, the solver relaxes them, lowest priority first, and says so.
Safety distances are measured from the control points.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, overload

import numpy as np

from control.kinematics import DiffDrive
from control.tasks import TeamState

__all__ = [
    "Inequality",
    "MemberSeparation",
    "ObstacleLimit",
    "SeparationLimit",
    "TeamObstacleLimit",
    "WheelSpeedLimit",
]


class Inequality(NamedTuple):
    """``C u <= d``: ``C`` is ``(rows, 2n)``; ``mask`` marks entries that can be
    non-zero (None: all); soft rows may be relaxed, higher ``priority`` last."""

    C: np.ndarray
    d: np.ndarray
    name: str
    soft: bool
    priority: int
    mask: np.ndarray | None = None
    row_names: Sequence[str] = ()


class RowNames(Sequence[str]):
    """Names of rows about robots, ``"{prefix} r{a}"`` or ``"{prefix} r{a}-r{b}"``,
    made only when read: the solver names rows only when it relaxes them."""

    def __init__(
        self, prefix: str, first: np.ndarray, second: np.ndarray | None = None
    ) -> None:
        self._prefix, self._first, self._second = prefix, first, second

    def __len__(self) -> int:
        return len(self._first)

    @overload
    def __getitem__(self, k: int) -> str: ...

    @overload
    def __getitem__(self, k: slice) -> Sequence[str]: ...

    def __getitem__(self, k: int | slice) -> str | Sequence[str]:
        if isinstance(k, slice):
            return [self[i] for i in range(len(self))[k]]
        a = int(self._first[k])
        if self._second is None:
            return f"{self._prefix} r{a}"
        return f"{self._prefix} r{a}-r{int(self._second[k])}"


def _robot_mask(robots: np.ndarray, n: int) -> np.ndarray:
    mask = np.zeros((len(robots), 2 * n), dtype=bool)
    r = np.arange(len(robots))
    mask[r, 2 * robots] = True
    mask[r, 2 * robots + 1] = True
    return mask


class WheelSpeedLimit:
    """``|omega_l|, |omega_r| <= omega_max`` for every robot (Eq. 2.52-2.53); hard."""

    def __init__(self, model: DiffDrive) -> None:
        self.model = model
        r, half = model.wheel_radius, 0.5 * model.wheel_base
        self.G = np.array([[1, -half], [1, half], [-1, half], [-1, -half]]) / r
        self._by_size: dict[int, Inequality] = {}

    def inequality(self, state: TeamState) -> Inequality:
        """Block-diagonal ``J_lim u <= omega_lim`` (the same for every pose)."""
        n = state.n
        if n not in self._by_size:
            C = np.kron(np.eye(n), self.G)
            d = np.full(4 * n, self.model.max_wheel_speed)
            self._by_size[n] = Inequality(C, d, "wheel limits", False, 3, C != 0)
        return self._by_size[n]


class ObstacleLimit:
    """Each robot keeps ``safety`` metres from the obstacle points it is given:
    ``-n^T B_i u_i <= lambda (d - d_s)`` (Eq. 2.49-2.51, individual)."""

    def __init__(self, safety: float, gain: float = 1.0, priority: int = 2) -> None:
        self.safety = float(safety)
        self.gain = float(gain)
        self.priority = priority

    def inequality(
        self, state: TeamState, obstacles: Sequence[np.ndarray]
    ) -> Inequality | None:
        """``obstacles[i]``: points ``(k, 2)`` near robot i (its own and shared)."""
        robots, pts = [], []
        for i, obs in enumerate(obstacles):
            for o in np.asarray(obs, dtype=float).reshape(-1, 2):
                robots.append(i)
                pts.append(o)
        if not pts:
            return None
        return self.rows(state, np.array(robots), np.array(pts))

    def rows(
        self, state: TeamState, robots: np.ndarray, points: np.ndarray
    ) -> Inequality | None:
        """Rows for robot ``robots[k]`` against the obstacle point ``points[k]``."""
        if len(points) == 0:
            return None
        return _point_rows(
            state,
            robots,
            points,
            None,
            self.safety,
            self.gain,
            "obstacle",
            self.priority,
        )


class SeparationLimit:
    """Keep ``safety`` metres from robots outside the team, moving at known velocities:
    ``-n^T B_i u_i <= lambda (d - d_s) - n^T w`` (moving obstacles)."""

    def __init__(self, safety: float, gain: float = 1.0, priority: int = 1) -> None:
        self.safety = float(safety)
        self.gain = float(gain)
        self.priority = priority

    def inequality(
        self,
        state: TeamState,
        robots: np.ndarray,
        points: np.ndarray,
        velocities: np.ndarray,
    ) -> Inequality | None:
        """Rows for robot ``robots[k]`` against another robot at ``points[k]``."""
        if len(points) == 0:
            return None
        return _point_rows(
            state,
            np.asarray(robots, dtype=np.int64),
            np.asarray(points, dtype=float).reshape(-1, 2),
            np.asarray(velocities, dtype=float).reshape(-1, 2),
            self.safety,
            self.gain,
            "separation",
            self.priority,
        )


def _point_rows(
    state: TeamState,
    robots: np.ndarray,
    pts: np.ndarray,
    vel: np.ndarray | None,
    safety: float,
    gain: float,
    name: str,
    priority: int,
) -> Inequality:
    n2 = 2 * state.n
    m = len(robots)
    p = state.points
    dx = p[robots, 0] - pts[:, 0]
    dy = p[robots, 1] - pts[:, 1]
    dist = np.hypot(dx, dy)
    inv = 1.0 / np.maximum(dist, 1e-9)
    ux, uy = dx * inv, dy * inv
    c, s = state.cos[robots], state.sin[robots]
    # n^T B(theta): [n_x c + n_y s, l (-n_x s + n_y c)], at robot k's two columns
    at = np.arange(m) * n2 + 2 * robots
    C = np.zeros((m, n2))
    flat = C.reshape(-1)
    flat[at] = -(ux * c + uy * s)
    flat[at + 1] = state.offset * (ux * s - uy * c)
    mask = np.zeros((m, n2), dtype=bool)
    bits = mask.reshape(-1)
    bits[at] = True
    bits[at + 1] = True
    d = gain * (dist - safety)
    if vel is not None:
        d -= ux * vel[:, 0] + uy * vel[:, 1]
    return Inequality(C, d, name, True, priority, mask, RowNames(name, robots))


class MemberSeparation:
    """Members keep ``safety`` metres apart while the shape forms (S1 may start far
    from it, and the formation task alone would let two cross):
    ``-n_ij^T (B_i u_i - B_j u_j) <= lambda (d_ij - d_s)`` for pairs closer than
    ``reach``."""

    def __init__(
        self, safety: float, gain: float = 1.0, reach: float = 3.0, priority: int = 2
    ) -> None:
        self.safety = float(safety)
        self.gain = float(gain)
        self.reach = float(reach)
        self.priority = priority
        self._pairs: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def inequality(self, state: TeamState) -> Inequality | None:
        """Rows for every pair of members within ``reach``; None if none is."""
        p = state.points
        pairs = self._pairs.get(state.n)
        if pairs is None:
            pairs = self._pairs[state.n] = np.triu_indices(state.n, 1)
        i, j = pairs
        diff = p[i] - p[j]
        dist = np.hypot(diff[:, 0], diff[:, 1])
        near = dist < self.reach
        if not near.any():
            return None
        i, j, diff, dist = i[near], j[near], diff[near], dist[near]
        unit = diff / np.maximum(dist, 1e-9)[:, None]
        n2 = 2 * state.n
        rows = np.arange(len(i))
        vi = np.zeros((len(i), n2))
        Jx = state.Jx
        # n^T (pdot_i - pdot_j) with pdot = Jx u
        vi += unit[:, :1] * Jx[2 * i] + unit[:, 1:] * Jx[2 * i + 1]
        vi -= unit[:, :1] * Jx[2 * j] + unit[:, 1:] * Jx[2 * j + 1]
        mask = np.zeros((len(i), n2), dtype=bool)
        for a in (2 * i, 2 * i + 1, 2 * j, 2 * j + 1):
            mask[rows, a] = True
        names = RowNames("member separation", i, j)
        return Inequality(
            -vi,
            self.gain * (dist - self.safety),
            "member separation",
            True,
            self.priority,
            mask,
            names,
        )


class TeamObstacleLimit:
    """The team's centroid keeps ``safety`` metres from each point (Eq. 2.49-2.51)."""

    def __init__(self, safety: float, gain: float = 1.0, priority: int = 2) -> None:
        self.safety = float(safety)
        self.gain = float(gain)
        self.priority = priority

    def inequality(self, state: TeamState, points: np.ndarray) -> Inequality | None:
        """``-(n^T / n) sum_i B_i u_i <= lambda (d - d_s)`` for each point."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            return None
        n = state.n
        centre = state.points.mean(axis=0)
        diff = centre - pts
        dist = np.hypot(diff[:, 0], diff[:, 1])
        unit = diff / np.maximum(dist, 1e-9)[:, None]
        avg = np.zeros((2, 2 * n))
        avg[0, 0::2] = 1.0 / n
        avg[1, 1::2] = 1.0 / n
        C = -(unit @ avg @ state.Jx)
        d = self.gain * (dist - self.safety)
        return Inequality(
            C,
            d,
            "team obstacle",
            True,
            self.priority,
            None,
            tuple("team obstacle" for _ in pts),
        )

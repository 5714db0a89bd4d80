"""The team controller of thesis §2.3.4 (Table 2.2): stages S1 and S2 over the HQP.

S1 forms the shape: one level, the formation task under wheel limits and obstacle and
separation limits. S2 carries: the same first level, then navigation of the centroid and
heading in what freedom is left. Priority is wheel limits > obstacle avoidance >
formation > navigation. S1 gives way to S2 once every inter-distance error is below
``converge_m`` (or below ``settle_m`` after ``patience_s`` in S1, for a team that
passing traffic keeps nudging), and S2 falls back to S1 if one jumps above ``jump_m``.
Entering S2, the navigation push ramps up over ``ramp_s``: robots that hold their S1
headings must turn to follow the team, and a sudden push would have them turn hard.

A solved QP every tick does not mean progress: a team held by an obstacle gets one too.
The controller watches the distance to the goal over a window and reports a stall.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from control import team_kernel
from control.errors import ControlError
from control.graphs import Formation
from control.hqp import HQPResult, HQPSolver, Level, LevelResult
from control.kinematics import DiffDrive, saturate
from control.limits import (
    Inequality,
    MemberSeparation,
    ObstacleLimit,
    SeparationLimit,
    WheelSpeedLimit,
)
from control.progress import ProgressWindow
from control.tasks import FormationTask, NavigationTask, TeamState

__all__ = [
    "ControllerParams",
    "FormationController",
    "Stage",
    "TickReport",
    "nominal_carry_s",
]


class Stage(StrEnum):
    """Behaviour states of Table 2.2."""

    S1 = "S1"
    S2 = "S2"


@dataclass(frozen=True)
class ControllerParams:
    """Gains (1/s), thresholds (m), safety distances (m, from the control points)."""

    formation_gain: float = 8.0
    position_gain: float = 0.5
    heading_gain: float = 0.8
    max_nav_speed: float = 0.6
    max_nav_turn: float = 0.3
    obstacle_safety: float = 0.9
    obstacle_gain: float = 1.0
    obstacle_range: float = 3.0
    separation_safety: float = 1.2
    separation_gain: float = 1.0
    converge_m: float = 0.0005
    jump_m: float = 0.02
    goal_tolerance_m: float = 0.05
    stall_window_s: float = 5.0
    stall_progress_m: float = 0.1
    ramp_s: float = 3.0
    patience_s: float = 30.0
    settle_m: float = 0.005
    turn_tolerance: float = 0.01  # rad a step: a turn changed more is solved again

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0):
                raise ControlError(
                    f"ControllerParams.{name}: must be a positive number"
                )
        if self.jump_m <= max(self.converge_m, self.settle_m):
            raise ControlError(
                "ControllerParams.jump_m: must exceed converge_m and settle_m"
            )


@dataclass(frozen=True)
class TickReport:
    """What one tick did: stage, inter-distance errors per edge (m), heading error
    (rad), distance to the goal (m), solve time (s), relaxed rows, stall flag, and
    the team's pose ``[x, y, heading]`` from the control points it was given."""

    stage: Stage
    errors: np.ndarray
    heading_error: float
    goal_distance: float
    solve_s: float
    relaxed: tuple[str, ...]
    stalled: bool
    levels: tuple[LevelResult, ...]
    pose: np.ndarray | None = None

    @property
    def max_error(self) -> float:
        """Largest inter-distance error (m)."""
        return float(self.errors.max()) if len(self.errors) else 0.0


def nominal_carry_s(
    distance_m: float, params: ControllerParams, tolerance_m: float
) -> float:
    """Seconds a formed team takes to carry its load ``distance_m`` and settle
    within ``tolerance_m`` of the spot with nothing in the way: the navigation law
    (Eq. 2.47) at its cap ``max_nav_speed`` until the goal is nearer than
    ``max_nav_speed / position_gain``, then its exponential approach at
    ``position_gain``; and half the S2 ramp (``ramp_s``) to set off."""
    v, k = params.max_nav_speed, params.position_gain
    near = v / k
    tol = max(tolerance_m, 1e-6)
    cruise = max(0.0, distance_m - near) / v
    end = min(max(distance_m, 0.0), near)
    approach = math.log(end / tol) / k if end > tol else 0.0
    return cruise + approach + 0.5 * params.ramp_s


class FormationController:
    """Commands ``(n, 2)`` ``[v, omega]`` for one team, tick by tick.

    ``cooperative``: the robots outside the team keep out of its way themselves
    (planned traffic holds its floor, and each keeps its own distance). The team
    then takes them as standing where they are (their velocities are not fled),
    and carrying (S2) keeps clear of them a level lower, with navigation: it
    holds its shape first and moves off as a rigid body, where a robot driving
    past, taken as bearing down on it in the first level, bent the shape (a
    carry's inter-distances out by 10-50 mm on flow-200). Apart from this the
    levels are Table 2.2's.
    """

    def __init__(
        self,
        formation: Formation,
        model: DiffDrive,
        params: ControllerParams | None = None,
        solver: HQPSolver | None = None,
        cooperative: bool = False,
    ) -> None:
        self.formation = formation
        self.model = model
        self.cooperative = cooperative
        self.params = params or ControllerParams()
        p = self.params
        self.solver = solver or HQPSolver()
        self.formation_task = FormationTask(formation, p.formation_gain)
        self.navigation = NavigationTask(
            formation, p.position_gain, p.heading_gain, p.max_nav_speed, p.max_nav_turn
        )
        self.wheels = WheelSpeedLimit(model)
        self.obstacles = ObstacleLimit(p.obstacle_safety, p.obstacle_gain)
        self.separation = SeparationLimit(p.separation_safety, p.separation_gain)
        # members closer than their shape allows are kept apart; never more than
        # the shape itself asks, or forming it would be infeasible
        apart = min(p.separation_safety, 0.9 * float(formation.distances.min()))
        closest = float(
            min(
                np.hypot(*(formation.offsets[i] - formation.offsets[j]))
                for i in range(formation.n)
                for j in range(i + 1, formation.n)
            )
        )
        apart = min(apart, 0.9 * closest)
        self.members = MemberSeparation(apart, p.separation_gain, reach=apart + 0.5)
        self._state_kernel = team_kernel.state()
        self._kernel = self._compiled()
        self.stage = Stage.S1
        self.time = 0.0
        self._progress = ProgressWindow()
        self._has_goal = False
        self._s2_since = 0.0
        self._s1_since = 0.0
        self._last_omega: np.ndarray | None = None

    def set_goal(
        self,
        x: float,
        y: float,
        heading: float | None = None,
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Where the load's centre should go (m), its heading there (rad, or None to
        keep it), and the goal's own velocity for a moving waypoint."""
        self.navigation.set_target(x, y, heading, velocity)
        self._has_goal = True
        self._progress.clear()

    def step(
        self,
        poses: np.ndarray,
        dt: float,
        obstacles: Sequence[np.ndarray] | None = None,
        others: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, TickReport]:
        """One control tick.

        ``obstacles[i]``: closest points ``(k, 2)`` robot i senses; the team shares
        them, so every robot avoids what any member sees (the idea of Eq. 2.30).
        ``others``: positions and velocities ``(k, 2)`` of robots outside the team
        (a ``cooperative`` team takes them as standing).
        """
        poses = np.ascontiguousarray(poses, dtype=float).reshape(-1, 3)
        if self.cooperative and others is not None:
            others = (others[0], np.zeros_like(others[1], dtype=float))
        turn = None
        if self._last_omega is not None and len(self._last_omega) == len(poses):
            turn = self._last_omega * dt
        state, errors, pose = self._derive(poses, turn)
        n = state.n
        self.time += dt
        worst = float(errors.max()) if len(errors) else 0.0
        if (
            self.stage is Stage.S1
            and self._has_goal
            and (
                worst < self.params.converge_m
                or (
                    self.time - self._s1_since > self.params.patience_s
                    and worst < self.params.settle_m
                )
            )
        ):
            # converged, or near enough after a long wait (traffic keeps nudging it)
            self.stage = Stage.S2
            self._s2_since = self.time
        elif self.stage is Stage.S2 and worst > self.params.jump_m:
            self.stage = Stage.S1
            self._s1_since = self.time
        err = self.navigation.error_at(pose)
        result, commands = self._solve_at(state, err, obstacles, others)
        # the Jacobian was taken at the heading the last command predicted; a turn
        # that changed since drifts the shape by about v dt (d omega dt) / 2 a step,
        # so solve once more at the turn this command makes
        new_turn = commands[:, 1] * dt
        old_turn = np.zeros(n) if turn is None else turn
        if float(np.abs(new_turn - old_turn).max()) > self.params.turn_tolerance:
            state = self._derive(poses, new_turn)[0]
            again, again_cmd = self._solve_at(state, err, obstacles, others)
            if not any(lv.status == "failed" for lv in again.levels):
                result = replace(again, solve_s=result.solve_s + again.solve_s)
                commands = again_cmd
        self._last_omega = commands[:, 1].copy()
        distance = float(math.hypot(err[0], err[1]))
        return commands, TickReport(
            self.stage,
            errors,
            float(err[2]),
            distance,
            result.solve_s,
            result.relaxed,
            self._stalled(distance),
            result.levels,
            pose,
        )

    def _derive(
        self, poses: np.ndarray, turn: np.ndarray | None
    ) -> tuple[TeamState, np.ndarray, np.ndarray]:
        """The tick's :class:`TeamState`, inter-distance errors and team pose,
        through the compiled state where there is one."""
        derive = self._state_kernel
        if derive is None:
            state = TeamState(poses, self.model.offset, turn)
            pts = state.points
            return state, self.formation_task.errors(pts), self.navigation.pose(pts)
        n = len(poses)
        points, cos, sin = np.empty((n, 2)), np.empty(n), np.empty(n)
        Jx, pose = np.empty((2 * n, 2 * n)), np.empty(3)
        task = self.formation_task
        errors = np.empty(len(task.edge_i))
        derive(
            poses,
            _NO_TURN if turn is None else np.ascontiguousarray(turn, dtype=float),
            self.model.offset,
            task.edge_i,
            task.edge_j,
            self.formation.distances,
            self.navigation.c,
            self.navigation.alpha,
            points,
            cos,
            sin,
            Jx,
            errors,
            pose,
        )
        state = TeamState.derived(poses, self.model.offset, turn, points, Jx, cos, sin)
        return state, errors, pose

    def _compiled(self) -> Callable[..., bool] | None:
        """The compiled closed-form tick (:mod:`control.team_kernel`) where it
        computes what the Python levels would: distance features (not a line's),
        and an HQP that solves unbinding levels in closed form."""
        solver = self.solver
        if not solver.closed_form or self.formation_task.line_features:
            return None
        run = team_kernel.kernel()
        if run is None:
            return None
        p, task, m, model = self.params, self.formation_task, self.members, self.model
        values = {
            "offset": model.offset,
            "formation_gain": task.gain,
            "max_wheel_speed": model.max_wheel_speed,
            "wheel_radius": model.wheel_radius,
            "half_wheel_base": 0.5 * model.wheel_base,
            "member_safety": m.safety,
            "member_gain": m.gain,
            "member_reach": m.reach,
            "obstacle_range": p.obstacle_range,
            "obstacle_safety": self.obstacles.safety,
            "obstacle_gain": self.obstacles.gain,
            "separation_safety": self.separation.safety,
            "separation_gain": self.separation.gain,
            "regularization": solver.regularization,
            "min_norm_weight": solver.min_norm_weight,
            "rank_tol": solver.rank_tol,
        }
        self._scalars = np.array([values[k] for k in team_kernel.PARAMS], dtype=float)
        return run

    def _closed_form(
        self,
        state: TeamState,
        err: np.ndarray,
        pool: np.ndarray,
        others: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[HQPResult, np.ndarray] | None:
        """:meth:`_solve_at` through the compiled tick, with the team's obstacle
        points ``pool`` ``(k, 2)``; None where an inequality binds (or the compiled
        tick is off), for the Python levels and OSQP."""
        run = self._kernel
        if run is None:
            return None
        t0 = time.perf_counter()
        n, N = state.n, 2 * state.n
        if others is not None and len(others[0]):
            pts = np.ascontiguousarray(others[0], dtype=float).reshape(-1, 2)
            vel = np.ascontiguousarray(others[1], dtype=float).reshape(-1, 2)
        else:
            pts = vel = _NONE
        s2 = self.stage is Stage.S2
        if s2:
            ramp = min(1.0, (self.time - self._s2_since) / self.params.ramp_s)
            nav_b = self.navigation.rate(err) * ramp
        else:
            nav_b = _NO_RATE
        x = np.empty(N)
        u = np.empty((n, 2))
        info = np.zeros(3)
        task = self.formation_task
        if not run(
            state.points,
            state.cos,
            state.sin,
            state.Jx,
            task.edge_i,
            task.edge_j,
            task.target,
            self._scalars,
            pool,
            pts,
            vel,
            s2,
            self.navigation.c,
            nav_b,
            x,
            u,
            info,
        ):
            return None
        levels = [
            LevelResult("formation", "solved", float(info[0]), 0, 0, (), True, True)
        ]
        if s2:
            rank = int(info[2])
            if rank >= N:
                levels.append(
                    LevelResult("navigation", "skipped", float(info[1]), rank, 0)
                )
            else:
                levels.append(
                    LevelResult(
                        "navigation", "solved", float(info[1]), rank, 0, (), True, True
                    )
                )
        return HQPResult(x, tuple(levels), (), time.perf_counter() - t0), u

    def _solve_at(
        self,
        state: TeamState,
        err: np.ndarray,
        obstacles: Sequence[np.ndarray] | None,
        others: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[HQPResult, np.ndarray]:
        """The levels of this tick at ``state`` and their solution, saturated (zeros
        when a level failed): compiled where no inequality binds, else the Python
        levels through the HQP."""
        pool = _pool(obstacles)
        fast = self._closed_form(state, err, pool, others)
        if fast is not None:
            return fast
        n = state.n
        limits: list[Inequality] = [self.wheels.inequality(state)]
        apart = self.members.inequality(state)
        if apart is not None:
            limits.append(apart)
        shared = self._shared_obstacles(state, pool)
        if shared is not None:
            limits.append(shared)
        s2 = self.stage is Stage.S2
        later: tuple[Inequality, ...] = ()
        if others is not None and len(others[0]):
            sep = self._separation(state, others)
            if sep is not None and s2 and self.cooperative:
                later = (sep,)
            elif sep is not None:
                limits.append(sep)
        levels = [
            Level("formation", self.formation_task.equation(state), tuple(limits))
        ]
        if s2:
            nav = self.navigation.equation(state, err)
            # ramp the push up: robots that held their S1 headings turn gently to follow
            ramp = min(1.0, (self.time - self._s2_since) / self.params.ramp_s)
            levels.append(Level("navigation", nav._replace(b=nav.b * ramp), later))
        result = self.solver.solve(2 * n, levels)
        if any(lv.status == "failed" for lv in result.levels):
            return result, np.zeros((n, 2))
        return result, saturate(result.x.reshape(n, 2), self.model)

    def _shared_obstacles(
        self, state: TeamState, pool: np.ndarray
    ) -> Inequality | None:
        if not len(pool):
            return None
        p = state.points
        dist = np.hypot(p[:, 0:1] - pool[:, 0], p[:, 1:2] - pool[:, 1])
        robots, which = np.nonzero(dist < self.params.obstacle_range)
        return self.obstacles.rows(state, robots, pool[which])

    def _separation(
        self, state: TeamState, others: tuple[np.ndarray, np.ndarray]
    ) -> Inequality | None:
        pts = np.asarray(others[0], dtype=float).reshape(-1, 2)
        vel = np.asarray(others[1], dtype=float).reshape(-1, 2)
        diff = state.points[:, None, :] - pts[None, :, :]
        rows, which = np.nonzero(
            np.hypot(diff[..., 0], diff[..., 1]) < self.params.obstacle_range
        )
        if not len(rows):
            return None
        return self.separation.inequality(state, rows, pts[which], vel[which])

    def _stalled(self, distance: float) -> bool:
        if self.stage is not Stage.S2 or distance < self.params.goal_tolerance_m:
            self._progress.clear()
            return False
        ref = self._progress.push(self.time, distance, self.params.stall_window_s)
        if ref is None:
            return False  # not a whole window of S2 yet
        return ref[1] - distance < self.params.stall_progress_m


_NONE = np.zeros((0, 2))
_NO_RATE = np.zeros(3)
_NO_TURN = np.zeros(0)


def _pool(obstacles: Sequence[np.ndarray] | None) -> np.ndarray:
    """Every member's sensed points in one ``(k, 2)`` array (the team shares them)."""
    if not obstacles:
        return _NONE
    if len(obstacles) == 1:
        return np.ascontiguousarray(obstacles[0], dtype=float).reshape(-1, 2)
    return np.concatenate(
        [np.asarray(o, dtype=float).reshape(-1, 2) for o in obstacles]
    )

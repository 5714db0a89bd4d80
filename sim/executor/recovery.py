"""The last resort: robots that stop closing on their goal. A stuck robot yields to a
robot in the way (replans round it, or backs off) or replans round what it sensed;
one blocked for ``give_up_s`` fails its task, to be retried."""

from __future__ import annotations

import numpy as np

from sim.executor.aside import send_aside
from sim.executor.context import Context
from sim.executor.endings import finish
from sim.executor.routing import remaining, route
from sim.executor.state import Point, RobotRun, TaskRun
from sim.executor.surroundings import Surroundings

__all__ = ["stuck_check", "unstick", "watch_progress"]


def watch_progress(
    ctx: Context, r: RobotRun, p: np.ndarray, rem: float | None = None
) -> None:
    """Flag a robot that has not closed on its goal over the stuck window; a
    blocked robot that moves again resolves its open deadlock. ``rem``: its
    :func:`remaining` path, where the caller measured it already."""
    fleet, params = ctx.fleet, ctx.params
    if r.path is None or r.backoff_until > fleet.time or r.held:
        r.progress.clear()
        r.stuck = False
        return
    if rem is None:
        rem = remaining(r, p)
    ref = r.progress.push(fleet.time, rem, params.stuck_window_s)
    if ref is None:
        r.stuck = False
        return
    t0, d0 = ref
    moving = d0 - rem >= params.stuck_progress_m
    if moving:
        r.blocked_since = None
        if r.deadlock_open:
            r.deadlock_open = False
            fleet.counts.deadlocks_resolved += 1
    elif r.blocked_since is None:
        r.blocked_since = t0
    r.stuck = not moving


def stuck_check(
    ctx: Context,
    t: TaskRun,
    r: RobotRun,
    p: np.ndarray,
    goal: Point,
    near: Surroundings,
) -> None:
    """A stuck robot on task ``t``: give up after ``give_up_s`` blocked, else try to
    get unstuck."""
    fleet, params = ctx.fleet, ctx.params
    if r.blocked_since is not None and fleet.time - r.blocked_since > params.give_up_s:
        finish(
            ctx,
            t,
            "failed",
            f"robot {r.id} blocked at ({p[0]:.1f}, {p[1]:.1f}) for "
            f"{params.give_up_s:g} s on its way to ({goal[0]:g}, {goal[1]:g})",
            retry=True,
        )
        return
    unstick(ctx, r, p, near)


def unstick(ctx: Context, r: RobotRun, p: np.ndarray, near: Surroundings) -> None:
    """A stuck robot: yield to a robot in the way (replan around it or back off),
    or replan around what it has sensed (``near``: this tick's neighbours)."""
    fleet, params = ctx.fleet, ctx.params
    k = r.index
    close = params.drive.robot_safety + params.blocker_m
    blockers = [int(j) for j in near.robots_within(k, close)]
    r.progress.clear()
    r.stuck = False
    if r.goal is None:
        return
    goal = (float(r.goal[0]), float(r.goal[1]))
    if blockers:
        if not r.deadlock_open:
            fleet.counts.deadlocks += 1
            r.deadlock_open = True
            ctx.log.robot(
                "deadlock",
                r,
                "blocked by " + ", ".join(fleet.robots[j].id for j in blockers),
            )
        for j in blockers:
            other = fleet.robots[j]
            if other.online and other.task is None and not other.aside:
                send_aside(ctx, other)
        if route(ctx, r, goal, fleet.estimate[blockers, :2]):
            fleet.counts.replans += 1
            return
        away = p - fleet.estimate[blockers, :2].mean(axis=0)
        norm = float(np.hypot(*away)) or 1.0
        r.backoff_dir = away / norm * params.backoff_m
        r.backoff_until = fleet.time + params.backoff_s
        return
    fleet.counts.replans += 1
    if not route(ctx, r, goal):
        r.backoff_dir = (
            -(r.path[min(r.seg + 1, len(r.path) - 1)] - p)
            if r.path is not None
            else None
        )
        r.backoff_until = fleet.time + params.backoff_s

"""One robot on its own: along its planned path to the pickup, then to the dropoff
(:func:`sim.drive.drive_command`); also how any robot not in a formed team drives."""

from __future__ import annotations

import math

import numpy as np

from sim.drive import drive_command, lookahead_point
from sim.executor.context import Context
from sim.executor.endings import finish
from sim.executor.recovery import stuck_check
from sim.executor.routing import arrived, route
from sim.executor.state import Phase, RobotRun, TaskRun

__all__ = ["command", "progress"]


def command(
    ctx: Context,
    r: RobotRun,
    seen: list[np.ndarray],
    rack_pts: np.ndarray,
    nearby: np.ndarray,
    points: np.ndarray,
) -> np.ndarray:
    """``[v, omega]`` for ``r``: back off, follow its path, or hold still and keep
    clear of what is within sensing range (obstacle points ``seen``, the closest
    rack points, robots ``nearby``)."""
    fleet, params = ctx.fleet, ctx.params
    k = r.index
    p = points[k]
    reach = params.sensing_range_m
    racks = rack_pts[k]
    if len(racks):
        racks = racks[np.hypot(racks[:, 0] - p[0], racks[:, 1] - p[1]) < reach]
    close = np.flatnonzero(nearby[k] < reach)
    robots = fleet.estimate[close[close != k], :2]
    target: np.ndarray | None = None
    final = False
    if r.backoff_until > fleet.time and r.backoff_dir is not None:
        target = p + r.backoff_dir
    elif r.path is not None and r.plan_limit != 0:
        path = r.path if r.plan_limit is None else r.path[: r.plan_limit + 1]
        look = params.drive.lookahead_m
        target, r.seg = lookahead_point(path, p, r.seg, look)
        end = path[-1]
        final = math.hypot(p[0] - end[0], p[1] - end[1]) < look + 1e-9
        if final:
            target = end
    elif not (len(seen[k]) or len(racks) or len(robots)):
        return np.zeros(2)
    drive = params.drive if r.plan_limit is None else ctx.planned_drive
    return drive_command(
        fleet.estimate[k],
        target,
        final,
        fleet.model,
        drive,
        seen[k],
        racks,
        robots,
    )


def progress(
    ctx: Context, t: TaskRun, r: RobotRun, p: np.ndarray, nearby: np.ndarray
) -> None:
    """After the world moved: at the pickup, load on and off to the dropoff; at the
    dropoff, done; stuck, recovery."""
    goal = t.job.pickup if t.phase is Phase.TO_PICKUP else t.job.dropoff
    if r.goal is not None and arrived(ctx, r, p, ctx.params.arrive_m):
        if t.phase is Phase.TO_PICKUP:
            t.phase = Phase.CARRYING
            ctx.log.task("phase", t, Phase.CARRYING.value)
            route(ctx, r, t.job.dropoff)
        else:
            finish(ctx, t, "completed", "")
        return
    if r.stuck:
        stuck_check(ctx, t, r, p, goal, nearby)

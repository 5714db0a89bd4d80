"""One robot on its own: along its planned path to the pickup, then to the dropoff
(:func:`sim.drive.drive_commands`); also how any robot not in a formed team drives."""

from __future__ import annotations

import math

import numpy as np

from sim.drive import (
    OBSTACLE,
    RACK,
    ROBOT,
    drive_commands,
    lookahead_point,
    lookahead_points,
)
from sim.executor.context import Context
from sim.executor.endings import finish
from sim.executor.recovery import stuck_check
from sim.executor.routing import arrived, route
from sim.executor.state import Phase, RobotRun, TaskRun
from sim.executor.surroundings import Surroundings

__all__ = ["commands", "progress", "target", "targets"]


def target(
    ctx: Context, r: RobotRun, p: np.ndarray
) -> tuple[np.ndarray | None, bool, int]:
    """Where ``r`` (control point ``p``) heads this tick: back off, the lookahead
    point of its path, or nowhere (None: hold still, keeping clear); whether that
    is its goal; and which drive it uses (0: its own path, 1: a planned one). The
    reference of :func:`targets`, robot by robot."""
    fleet, params = ctx.fleet, ctx.params
    which = 0 if r.plan_limit is None else 1
    if r.backoff_until > fleet.time and r.backoff_dir is not None:
        return p + r.backoff_dir, False, which
    if r.path is not None and r.plan_limit != 0:
        path = r.path if r.plan_limit is None else r.path[: r.plan_limit + 1]
        look = params.drive.lookahead_m
        goal, r.seg = lookahead_point(path, p, r.seg, look)
        end = _end(ctx, r, path, p, look)
        if end is not None:
            return np.array(end), True, which
        return goal, False, which
    return None, False, which


def targets(
    ctx: Context, rows: list[int], points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`target` for robots ``rows`` (control points ``points``), the
    lookahead points of all their paths in one pass (:func:`lookahead_points`):
    the targets ``(m, 2)`` (NaN: hold still), whether each is the goal, and which
    drive each uses."""
    fleet, params = ctx.fleet, ctx.params
    m = len(rows)
    goals = np.full((m, 2), np.nan)
    final = np.zeros(m, dtype=bool)
    which = np.zeros(m, dtype=int)
    robots, now = fleet.robots, fleet.time
    follow: list[int] = []
    paths: list[np.ndarray] = []
    segs: list[int] = []
    for i, k in enumerate(rows):
        r = robots[k]
        if r.plan_limit is not None:
            which[i] = 1
        if r.backoff_until > now and r.backoff_dir is not None:
            goals[i] = points[i] + r.backoff_dir
        elif r.path is not None and r.plan_limit != 0:
            follow.append(i)
            paths.append(r.path if r.plan_limit is None else r.path[: r.plan_limit + 1])
            segs.append(r.seg)
    if not follow:
        return goals, final, which
    look = params.drive.lookahead_m
    ahead, reached = lookahead_points(paths, points[follow], segs, look)
    goals[follow] = ahead
    for j, i in enumerate(follow):
        r = robots[rows[i]]
        r.seg = reached[j]
        end = _end(ctx, r, paths[j], points[i], look)
        if end is not None:
            goals[i] = end
            final[i] = True
    return goals, final, which


def _end(
    ctx: Context, r: RobotRun, path: np.ndarray, p: np.ndarray, look: float
) -> tuple[float, float] | None:
    """The end of ``path`` where it is ``r``'s goal now: on the last segment (a plan
    may come back past its end) and within the lookahead of it."""
    if r.seg < len(path) - 2:
        return None
    ex, ey = path[-1].tolist()  # plain floats: this runs per robot per tick
    if r.stand and r.plan_limit is not None:
        # its body onto the cell's centre: the control point a wheel offset on
        theta = float(ctx.fleet.estimate[r.index, 2])
        off = ctx.fleet.model.offset
        ex += off * math.cos(theta)
        ey += off * math.sin(theta)
    px, py = p.tolist()
    if math.hypot(px - ex, py - ey) < look + 1e-9:
        return ex, ey
    return None


def commands(
    ctx: Context,
    rows: list[int],
    seen: list[np.ndarray],
    near: Surroundings,
) -> np.ndarray:
    """``[v, omega]`` ``(len(rows), 2)`` for robots ``rows``, each on its own, in one
    vectorised pass (:func:`sim.drive.drive_commands`): it keeps clear of the
    obstacle points it has ``seen``, the racks and the robots within sensing range."""
    fleet, params = ctx.fleet, ctx.params
    m = len(rows)
    if not m:
        return np.zeros((0, 2))
    reach = params.sensing_range_m
    goals, final, which = targets(ctx, rows, near.points[rows])
    local = np.full(len(fleet.robots), -1)
    local[rows] = np.arange(m)
    owners, pts, kinds = [], [], []
    for k in rows:
        if len(seen[k]):
            owners.append(np.full(len(seen[k]), local[k]))
            pts.append(seen[k])
            kinds.append(np.full(len(seen[k]), OBSTACLE))
    sel = local[near.rack_owner] >= 0
    sel &= near.rack_d < reach
    owners.append(local[near.rack_owner[sel]])
    pts.append(near.rack_pts[sel])
    kinds.append(np.full(int(sel.sum()), RACK))
    sel = local[near.robot_i] >= 0
    owners.append(local[near.robot_i[sel]])
    pts.append(fleet.estimate[near.robot_j[sel], :2])
    kinds.append(np.full(int(sel.sum()), ROBOT))
    return drive_commands(
        fleet.estimate[rows],
        goals,
        final,
        fleet.model,
        [params.drive, ctx.planned_drive],
        which,
        np.concatenate(owners),
        np.vstack(pts),
        np.concatenate(kinds),
        fleet.last_command[rows, 1],
    )


def progress(
    ctx: Context, t: TaskRun, r: RobotRun, p: np.ndarray, near: Surroundings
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
        stuck_check(ctx, t, r, p, goal, near)

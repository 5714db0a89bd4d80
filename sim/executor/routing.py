"""Routes on the fleet's grid and the team planners, round the floor teams reserve."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from sim import drive_kernel
from sim.executor.context import Context
from sim.executor.state import Phase, Point, RobotRun, TaskRun

__all__ = [
    "Zone",
    "arrived",
    "plan_team",
    "remaining",
    "remaining_all",
    "route",
    "zones",
]

Zone = tuple[np.ndarray, float, set[int]]
"""Floor a team holds: a disc's centre ``(2,)``, its radius (m), the rows it is for."""


def zones(ctx: Context) -> list[Zone]:
    """Floor reserved by teams gathering or forming: the load's footprint and a
    robot's clearance round it. Others plan around it, so traffic does not keep
    pushing a shape that is trying to settle to half a millimetre. A carrying team
    that gives way holds its floor the same way."""
    fleet, p = ctx.fleet, ctx.params
    out = []
    for t in fleet.tasks.values():
        team = t.team
        if team is None:
            continue
        if team.slots is not None and t.phase in (Phase.GATHERING, Phase.FORMING):
            radius = team.reach + ctx.maps.warehouse.inflation + p.zone_margin_m
            out.append((team.slots.mean(axis=0), radius, set(t.members)))
        elif t.lifted and team.yield_until > fleet.time:
            radius = team.reach + ctx.maps.warehouse.inflation + p.zone_margin_m
            centre = fleet.estimate[t.members, :2].mean(axis=0)
            out.append((centre, radius, set(t.members)))
    return out


def route(
    ctx: Context, r: RobotRun, goal: Point, avoid: np.ndarray | None = None
) -> bool:
    """Plan ``r``'s path to ``goal`` (around the robots at ``avoid`` ``(k, 2)``);
    False (and a straight line) if there is none."""
    fleet, planner = ctx.fleet, ctx.maps.planner
    start = fleet.points_of(slice(r.index, r.index + 1))[0]
    tr = ctx.traffic
    if tr is not None and r.index not in tr.fallback:
        # planned traffic drives it there: it waits for the next plan
        r.goal = np.array(goal, dtype=float)
        r.progress.clear()
        r.seg = 0
        r.path = None
        r.plan_limit = None
        r.stand = False
        tr.dirty = True
        return True
    free_zones = [(c, rad) for c, rad, who in zones(ctx) if r.index not in who]
    clearance = ctx.params.drive.robot_safety + ctx.params.route_clearance_m
    path = planner.plan(start, goal, avoid, clearance, free_zones)
    r.goal = np.array(goal, dtype=float)
    r.progress.clear()
    r.seg = 0
    r.path_version = planner.version
    if path is None:
        r.path = np.array([start, goal], dtype=float)
        return False
    r.path = np.array(path, dtype=float)
    return True


def plan_team(ctx: Context, t: TaskRun) -> None:
    """Plan a formed team's path for its load's centre to the dropoff, on the
    planner for its footprint, round the floor other teams hold."""
    team = t.team
    assert team is not None and team.planner is not None
    centre = ctx.fleet.points_of(t.members).mean(axis=0)
    if ctx.traffic is not None:
        # planned traffic gives the team its cells: it holds still until then
        team.path = centre[None, :].copy()
        team.path_full = False
        team.seg = 0
        team.final = False
        ctx.traffic.dirty = True
        return
    own = set(t.members)
    mine = team.reach
    held = [(c, rad + mine) for c, rad, who in zones(ctx) if not who & own]
    path = team.planner.plan(centre, t.job.dropoff, zones=held)
    team.path_version = team.planner.version
    team.seg = 0
    team.final = False
    if path is None:
        path = [(float(centre[0]), float(centre[1])), t.job.dropoff]
    team.path = np.array(path, dtype=float)


_F64 = np.dtype(np.float64)
_rest: Callable[..., float] | None = None


def _compiled_rest() -> Callable[..., float] | None:
    """The compiled path length, looked up once (None: the Python pass runs)."""
    global _rest
    _rest = drive_kernel.remaining()
    return _rest


def remaining(r: RobotRun, p: np.ndarray, reference: bool = False) -> float:
    """Length (m) of ``r``'s path still ahead of its control point ``p``
    (compiled where numba is; ``reference``: the Python pass)."""
    assert r.path is not None
    path = r.path
    px, py = p.tolist() if type(p) is np.ndarray else p
    px, py = float(px), float(py)
    if not reference and path.dtype is _F64 and path.flags.c_contiguous:
        run = _rest or _compiled_rest()
        if run is not None:
            return float(run(path, int(r.seg), px, py))
    rest = path[r.seg + 1 :]
    if not len(rest):
        end = r.path[-1]
        return math.hypot(px - float(end[0]), py - float(end[1]))
    if len(rest) > 24:
        legs = float(np.hypot(*np.diff(rest, axis=0).T).sum())
        return math.hypot(px - float(rest[0, 0]), py - float(rest[0, 1])) + legs
    pts = rest.tolist()
    total, (x, y) = 0.0, pts[0]
    total = math.hypot(px - x, py - y)
    for qx, qy in pts[1:]:
        total += math.hypot(qx - x, qy - y)
        x, y = qx, qy
    return total


def remaining_all(robots: Sequence[RobotRun], pts: np.ndarray) -> list[float | None]:
    """:func:`remaining` of each of ``robots`` (control points ``pts[r.index]``) in
    one compiled pass over their float paths (None where a robot has no path);
    the others, robot by robot."""
    out: list[float | None] = [None] * len(robots)
    run = drive_kernel.remaining_many()
    batch: list[int] = []
    paths: list[np.ndarray] = []
    for i, r in enumerate(robots):
        path = r.path
        if path is None:
            continue
        if run is not None and path.dtype is _F64 and path.flags.c_contiguous:
            batch.append(i)
            paths.append(path)
        else:
            out[i] = remaining(r, pts[r.index])
    if run is None or not batch:
        return out
    buf, starts = drive_kernel.end_to_end(paths)
    rows = pts[[robots[i].index for i in batch]]
    got = np.empty(len(batch))
    run(
        buf,
        starts,
        np.array([robots[i].seg for i in batch], dtype=np.int64),
        np.ascontiguousarray(rows[:, 0], dtype=float),
        np.ascontiguousarray(rows[:, 1], dtype=float),
        got,
    )
    for i, v in zip(batch, got.tolist(), strict=True):
        out[i] = v
    return out


def arrived(ctx: Context, r: RobotRun, p: np.ndarray, tolerance: float) -> bool:
    """At the goal, or stuck close to it (something stands on it)."""
    assert r.goal is not None
    d = math.hypot(float(p[0]) - float(r.goal[0]), float(p[1]) - float(r.goal[1]))
    return d < tolerance or (r.stuck and d < ctx.params.near_goal_m)

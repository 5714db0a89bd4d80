"""Idle robots in someone's way drive to the nearest spot clear of every path in use."""

from __future__ import annotations

import numpy as np

from sim.executor.context import Context
from sim.executor.routing import route
from sim.executor.state import Phase, RobotRun
from sim.geometry import polylines_distance

__all__ = ["active_paths", "move_aside", "send_aside"]

PathInUse = tuple[np.ndarray, float, set[int]]
"""Remaining waypoints ``(k, 2)``, the clearance they need (m), their robot rows."""


def active_paths(ctx: Context) -> list[PathInUse]:
    """Remaining paths in use, each with the clearance it needs and its robots; a
    team gathering or forming holds its load's footprint."""
    fleet = ctx.fleet
    out = []
    d = ctx.params.drive.robot_safety + ctx.params.path_clearance_m
    for r in fleet.robots:
        if r.online and r.task is not None and r.path is not None:
            p = fleet.points_of(slice(r.index, r.index + 1))
            out.append((np.vstack([p, r.path[r.seg + 1 :]]), d, {r.index}))
    for t in fleet.tasks.values():
        team = t.team
        if team is None:
            continue
        if t.phase is Phase.CARRYING and team.path is not None:
            centre = fleet.estimate[t.members, :2].mean(axis=0)
            route_left = np.vstack([centre, team.path[team.seg + 1 :]])
            out.append((route_left, team.reach + d, set(t.members)))
        elif team.slots is not None:
            centre = team.slots.mean(axis=0)[None, :]
            out.append((centre, team.reach + d, set(t.members)))
    return out


def move_aside(ctx: Context) -> None:
    """Send every idle robot that stands on a path in use aside."""
    paths = active_paths(ctx)
    if not paths:
        return
    fleet = ctx.fleet
    idle = [
        r.index
        for r in fleet.robots
        if r.online
        and r.task is None
        and not r.aside
        and r.errand is None
        and not r.external
    ]
    if not idle:
        return
    centres = fleet.estimate[idle, :2]
    need = np.array([n for _, n, _ in paths])
    near = polylines_distance(centres, [path for path, _, _ in paths]) < need
    where = {k: i for i, k in enumerate(idle)}
    for j, (_, _, who) in enumerate(paths):
        for k in who:  # a robot is never in its own way
            if k in where:
                near[where[k], j] = False
    for i in np.flatnonzero(near.any(axis=1)).tolist():
        send_aside(ctx, fleet.robots[idle[i]], paths)


def send_aside(ctx: Context, r: RobotRun, paths: list[PathInUse] | None = None) -> None:
    """Drive an idle robot to the nearest spot on rings about it that is clear of
    every path in use, or, where none is, to the one that crowds them least."""
    fleet, p = ctx.fleet, ctx.params
    paths = active_paths(ctx) if paths is None else paths
    c = fleet.estimate[r.index, :2]
    ang = np.linspace(0, 2 * np.pi, p.aside_ring_points, endpoint=False)
    circle = np.column_stack([np.cos(ang), np.sin(ang)])
    cand = np.vstack([c + radius * circle for radius in p.aside_rings_m])
    ok = ctx.maps.free(cand)
    margin = np.full(len(cand), np.inf)  # least clearance to a path, less its need
    theirs = [(path, need) for path, need, who in paths if r.index not in who]
    if theirs:
        dist = polylines_distance(cand, [path for path, _ in theirs])
        margin = (dist - np.array([need for _, need in theirs])).min(axis=1)
    others = np.delete(fleet.estimate[:, :2], r.index, axis=0)
    if len(others):
        gaps = np.hypot(*(cand[:, None, :] - others[None]).transpose(2, 0, 1))
        ok &= gaps.min(axis=1) > p.aside_spacing_m
    for o in fleet.robots:
        if o.aside and o.goal is not None and o is not r:
            ok &= np.hypot(*(cand - o.goal).T) > p.aside_spacing_m
    if not ok.any():
        return
    clear = ok & (margin >= 0)
    if clear.any():
        goal = cand[np.flatnonzero(clear)[0]]  # the nearest spot clear of all
    else:
        goal = cand[np.flatnonzero(ok)[int(np.argmax(margin[ok]))]]
    if route(ctx, r, (float(goal[0]), float(goal[1]))):
        r.aside = True
    else:
        r.clear_motion()

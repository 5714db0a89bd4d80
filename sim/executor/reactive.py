"""The reactive traffic rules: carrying teams that meet give way in turn, paths
that cross floor a team holds go round it, and paths that cross what was sensed
are replanned; each robot keeps clear of others as it drives. What
``ExecutorParams(traffic="reactive")`` runs (:class:`sim.executor.traffic.Reactive`)."""

from __future__ import annotations

import numpy as np

from sim.executor.context import Context
from sim.executor.routing import plan_team, route, zones
from sim.executor.state import Phase
from sim.geometry import polyline_distance

__all__ = ["replan_blocked", "replan_into_zones", "right_of_way"]


def right_of_way(ctx: Context) -> None:
    """Two carrying teams closing on each other: the one that started later holds
    still for ``give_way_s``, reserving its floor, and the other plans round it;
    if they meet again within ``turn_again_s`` the other gives way. Rigid shapes
    cannot squeeze past each other the way single robots do."""
    fleet, p = ctx.fleet, ctx.params
    teams = [t for t in fleet.tasks.values() if t.lifted]
    for i, a in enumerate(teams):
        for b in teams[i + 1 :]:
            assert a.team is not None and b.team is not None
            ca = fleet.estimate[a.members, :2].mean(axis=0)
            cb = fleet.estimate[b.members, :2].mean(axis=0)
            if float(np.hypot(*(ca - cb))) > a.team.reach + b.team.reach + p.meet_gap_m:
                continue
            later, first = (
                (a, b) if (a.started, a.job.task) > (b.started, b.job.task) else (b, a)
            )
            assert later.team is not None and first.team is not None
            if (
                later.team.yield_until > fleet.time
                or first.team.yield_until > fleet.time
            ):
                continue
            if fleet.time - later.team.yield_until < p.turn_again_s:
                later, first = first, later
            assert later.team is not None
            later.team.yield_until = fleet.time + p.give_way_s
            fleet.counts.replans += 1
            plan_team(ctx, first)


def replan_into_zones(ctx: Context, last_key: tuple[str, ...]) -> tuple[str, ...]:
    """When the set of held floor changes (``last_key`` is the last one seen, the new
    one is returned), robots and carrying teams whose path crosses it go round."""
    fleet = ctx.fleet
    held = zones(ctx)
    key = tuple(sorted(fleet.robots[min(w)].id for _, _, w in held))
    if key == last_key:
        return key
    if not held:
        return key
    pts = fleet.points()
    centres = np.array([c for c, _, _ in held]).reshape(-1, 2)
    radii = np.array([rad for _, rad, _ in held])
    for r in fleet.robots:
        if not (r.online and r.path is not None and r.goal is not None):
            continue
        path = np.vstack([pts[r.index], r.path[r.seg + 1 :]])
        # every zone at once: its own team's, the one its goal is in, go through
        crosses = polyline_distance(centres, path) < radii
        crosses &= np.hypot(*(r.goal - centres).T) >= radii
        crosses &= np.array([r.index not in who for _, _, who in held])
        if crosses.any():
            fleet.counts.replans += 1
            route(ctx, r, (float(r.goal[0]), float(r.goal[1])))
    for t in fleet.tasks.values():
        team = t.team
        if t.phase is not Phase.CARRYING or team is None or team.path is None:
            continue
        reach = team.reach
        here = pts[t.members].mean(axis=0)
        ahead = np.vstack([here, team.path[team.seg + 1 :]])
        for centre, radius, who in held:
            near = polyline_distance(centre[None, :], ahead)[0] < radius + reach
            if near and not team.final and not who & set(t.members):
                fleet.counts.replans += 1
                plan_team(ctx, t)
                break
    return key


def replan_blocked(ctx: Context) -> None:
    """Paths the planners' grids now block (something was sensed on them) are
    planned again, each robot's and each carrying team's."""
    fleet, planner = ctx.fleet, ctx.maps.planner
    for r in fleet.robots:
        if (
            r.online
            and r.path is not None
            and r.goal is not None
            and r.path_version != planner.version
        ):
            r.path_version = planner.version
            here = fleet.points_of(slice(r.index, r.index + 1))[0]
            if planner.blocked(r.path, r.seg, (here[0], here[1])):
                fleet.counts.replans += 1
                route(ctx, r, (float(r.goal[0]), float(r.goal[1])))
                ctx.log.robot("replanned", r, "sensed obstacle on the path")
    for t in fleet.tasks.values():
        team = t.team
        if (
            t.phase is Phase.CARRYING
            and team is not None
            and team.planner is not None
            and team.path is not None
        ):
            if team.planner.version == team.path_version:
                continue
            team.path_version = team.planner.version
            c = fleet.points_of(t.members).mean(axis=0)
            if team.planner.blocked(team.path, team.seg, (c[0], c[1])):
                fleet.counts.replans += 1
                plan_team(ctx, t)
                ctx.log.task("replanned", t, "sensed obstacle on the team's path")

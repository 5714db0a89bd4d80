"""Guided lifelong PIBT traffic: each plan moves the fleet a few PIBT steps ahead
(:func:`sim.traffic.rollout`) on the 8-connected cell graph under the guidance
costs (:class:`sim.traffic.Guidance`), and the dependency graph executes it, as
LSMART executes PIBT on differential-drive robots.

Carrying teams stay large agents, planned first by windowed space-time A* with their
footprint; their cells at each step are closed to PIBT, and a robot standing where a
team is about to be moves off first. The floor of a team gathering or forming is
closed to everyone but its members; a robot on it follows the way out. A team that
PIBT could not clear a way for stands for this plan (the next plan tries again, the
robot in its way first).

The survey of the fleet, the execution and the replanning clock are shared with the
windowed planner (:mod:`sim.executor.planned`); a plan is made when a goal changes,
when an agent has fewer than ``traffic_low_moves`` moves left short of its goal, and
at least every ``traffic_replan_s``.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import replace

import numpy as np

from sim.executor.context import Context
from sim.executor.planned import Survey, _at_goal, plan_reserved
from sim.executor.state import Phase
from sim.executor.traffic_state import TrafficState
from sim.traffic import (
    NO_HOLD,
    Guidance,
    Hold,
    PibtAgent,
    PlanParams,
    ReservationConflict,
    ReservationTable,
    footprints,
    rollout,
)

__all__ = ["guidance", "plan", "running_low"]

_CARRYING, _WORKING = 20.0, 10.0  # priority above idle robots, in steps
# on its goal cell a robot with work still has its goal point to reach (within
# arrive_m), and pushed off it before then it came back round for minutes
_AT_GOAL = 200.0


def guidance(ctx: Context, st: TrafficState) -> Guidance:
    """The guidance graph of the floor in force (built again when the floor
    changes)."""
    g = st.guidance
    if g is None or g.graph is not st.graph:
        g = st.guidance = Guidance.lanes(st.graph, ctx.params.traffic_lane_cost)
    return g


def running_low(ctx: Context, st: TrafficState) -> bool:
    """Whether some agent has fewer than ``traffic_low_moves`` moves left in the plan
    in force and has not reached its goal: time to roll the plan on."""
    adg = st.adg
    if adg is None:
        return True
    low = ctx.params.traffic_low_moves
    for aid, plan in st.plans.items():
        if plan.goal_cell is None or (plan.cells and plan.cells[-1] == plan.goal_cell):
            continue
        m = adg.next_move(aid)
        left = 0 if m is None else len(adg.moves[aid]) - m.index
        if left < low:
            return True
    return False


def plan(ctx: Context, st: TrafficState, sv: Survey) -> dict[str, list[int]]:
    """Every mover's timed cells for the next ``traffic_horizon`` steps: teams by
    space-time A*, then every robot by PIBT round them."""
    p = ctx.params
    g = st.graph
    guide = guidance(ctx, st)
    steps = p.traffic_horizon
    teams = [(rank, a, pl) for rank, a, pl in sv.movers if len(pl.rows) > 1]
    robots = [(rank, a, pl) for rank, a, pl in sv.movers if len(pl.rows) == 1]
    # robots hold their one cell: the plan is PIBT's, cell by cell
    sv.movers[:] = [
        (rank, replace(a, hold=NO_HOLD) if len(pl.rows) == 1 else a, pl)
        for rank, a, pl in sv.movers
    ]
    standing: frozenset[int] = frozenset(c for _, _, cells in sv.statics for c in cells)
    zone_of = {zid: cells for zid, _, cells in sv.zones}
    all_zones = frozenset(c for cells in zone_of.values() for c in cells)
    team_steps = max(steps, p.traffic_team_horizon)
    team_paths = _plan_teams(ctx, st, sv, robots, teams, team_steps)
    kept: set[str] = set()
    for _ in range(3):
        covers = {
            a.id: footprints(g, team_paths[a.id], a.radius, a.hold) for _, a, _ in teams
        }
        # a robot enters a team's cell a step after the team has left it, and the
        # team one the robot left: at the same step each would wait for the other
        closed_steps = [
            standing.union(
                *(c[min(k, len(c) - 1)] for c in covers.values()),
                *(c[min(k - 1, len(c) - 1)] for c in covers.values() if k),
            )
            for k in range(steps + 1)
        ]
        # robots route round the floor of teams that stand this plan (a goal
        # behind one is reached the long way, not waited for in front of it)
        still = standing.union(
            *(covers[tid][0] for tid, path in team_paths.items() if len(set(path)) == 1)
        )
        agents = _agents(ctx, st, guide, robots, sv.shares, zone_of, all_zones, still)
        t0 = time.perf_counter()
        paths = rollout(
            g.adjacency,
            guide.costs,
            g.nx,
            agents,
            steps,
            closed_steps.__getitem__,
            p.traffic_turn_cost,
            st.replans,
        )
        st.step_s += time.perf_counter() - t0
        st.steps += steps
        blocked, blockers = _in_the_way(teams, covers, robots, paths)
        if not blocked:
            break
        for tid in blocked:
            a = next(a for _, a, _ in teams if a.id == tid)
            team_paths[tid] = [a.start]
            # the robots in its way pull off the floor it would have swept, first
            sweep = frozenset().union(*covers[tid])
            for rid in blockers:
                st.clear_of[rid] = st.clear_of.get(rid, frozenset()) | sweep
                kept.add(rid)
    for rid in list(st.clear_of):
        if rid not in kept:
            del st.clear_of[rid]
    out = {a.id: path for (_, a, _), path in zip(robots, paths, strict=True)}
    out.update(team_paths)
    return out


def _step_s(ctx: Context, st: TrafficState) -> float:
    """Seconds of one step (a cell at a robot's top speed): waiting time in steps."""
    return st.cell_m / max(ctx.fleet.model.max_speed, 1e-6)


def _plan_teams(
    ctx: Context,
    st: TrafficState,
    sv: Survey,
    robots: list,
    teams: list,
    steps: int,
) -> dict[str, list[int]]:
    """Carrying teams' timed cells by windowed space-time A*, round what stands
    and the floor teams hold, robots where they are for a step (PIBT clears them).
    Teams plan nearest their drop first, each standing where it is for a step
    until it plans (for the whole window if it found no way last time, and then it
    plans first); one with no way to its drop in the window gives way to those
    before it, to the nearest floor nobody needs; one that cannot move at all sends
    the others round it in a second pass, so nobody plans through it."""
    g = st.graph
    fleet = ctx.fleet
    step_s = _step_s(ctx, st)

    near = ctx.params.traffic_team_near_steps

    def left(m: tuple) -> tuple[bool, float]:
        """Steps to its drop less steps since it formed: nearest its drop first
        (once it sets down, its members leave its floor), but a team that has
        carried long goes ahead of newer ones, or one far from its drop gave way
        to every team nearer theirs and wandered the dock band (dense-80: 500 s).
        Ahead of all, those within ``near`` steps of their drop: on dense-80 one a
        step from its drop stood for 400 s while two that had carried longer,
        on either side of it, each gave way to the other's path through it."""
        a, plan = m[1], m[2]
        steps = float(sv.graphs.get(a.id, g).distances_to(a.goal)[a.start])
        t = fleet.tasks.get(plan.group)
        since = None if t is None or t.team is None else t.team.record.assembled_at
        carried = 0.0 if since is None else (fleet.time - since) / step_s
        return steps > near, steps - carried

    order = sorted(teams, key=lambda m: (m[1].id not in st.promoted, *left(m)))
    out, stuck = _team_pass(ctx, st, sv, robots, order, steps, set(st.promoted))
    if stuck and [m[1].id for m in order[: len(stuck)]] != stuck:
        order.sort(key=lambda m: m[1].id not in stuck)
        out, stuck = _team_pass(ctx, st, sv, robots, order, steps, set(stuck))
    st.promoted = stuck
    return out


def _team_pass(
    ctx: Context,
    st: TrafficState,
    sv: Survey,
    robots: list,
    teams: list,
    steps: int,
    firm: set[str],
) -> tuple[dict[str, list[int]], list[str]]:
    """One pass of :func:`_plan_teams` in ``teams`` order: the paths, and the teams
    that found none (these stand)."""
    g = st.graph
    table = ReservationTable(g, sv.shares)
    for sid, cell, cover in sv.statics:
        with contextlib.suppress(ReservationConflict):
            table.reserve(sid, [cell], 0, 0, hold=Hold(cover, cover, cell))
    for _, a, _ in robots:
        with contextlib.suppress(ReservationConflict):
            table.reserve(a.id, [a.start, a.start], 0, 0, park=False)
    # a team's body is where it is: floor held for a gathering team under a
    # carrying one stays open to it, or the carrier could never move off
    under = frozenset().union(
        *(footprints(g, [a.start], a.radius, a.hold)[0] for _, a, _ in teams)
    )
    for zid, cell, cells in sv.zones:
        held = cells - under
        with contextlib.suppress(ReservationConflict):
            table.reserve(zid, [cell], 0, 0, hold=Hold(held, held, cell))
    window = steps + 1
    for _, a, _ in teams:
        stand = [a.start] * (window if a.id in firm else 2)
        with contextlib.suppress(ReservationConflict):
            table.reserve(a.id, stand, 0, a.radius, park=False, hold=a.hold)
    params = PlanParams(
        horizon=steps, commit=True, max_expansions=ctx.params.traffic_max_expansions
    )
    out: dict[str, list[int]] = {}
    stuck: list[str] = []
    for _, a, _ in teams:
        table.release(a.id)
        tg = sv.graphs.get(a.id, g)
        path = plan_reserved(tg, table, a, params)
        if path is None:
            # no way on this window: out of the way of those planned before it,
            # to the nearest floor nobody needs (it tries its drop again next plan)
            path = plan_reserved(tg, table, replace(a, anywhere=True), params)
        if path is None:
            stuck.append(a.id)
            path = [a.start]
            with contextlib.suppress(ReservationConflict):
                table.reserve(a.id, [a.start] * window, 0, a.radius, hold=a.hold)
        out[a.id] = path
    return out, stuck


def _agents(
    ctx: Context,
    st: TrafficState,
    guide: Guidance,
    robots: list,
    shares: dict[str, str],
    zone_of: dict[str, frozenset[int]],
    all_zones: frozenset[int],
    still: frozenset[int] = frozenset(),
) -> list[PibtAgent]:
    """The robots as PIBT agents: goal tables (round the floor of teams and of
    what stands, ``still``, where a way round exists), priorities (steps since the
    goal was set, above idle robots for work, more for a load on), headings, closed
    floor."""
    fleet = ctx.fleet
    step_s = _step_s(ctx, st)
    eighth = math.pi / 4
    holds = _goal_holds(ctx, st, guide, robots, shares)
    closed_of: dict[tuple[str | None, str | None], frozenset[int]] = {}
    floors: dict[str | None, tuple[frozenset[int], frozenset[int]]] = {}
    out = []
    for i, (_, a, pl) in enumerate(robots):
        r = fleet.robots[pl.rows[0]]
        run = fleet.task_of(r)
        since = st.since.get(a.id)
        key = (r.task, a.goal if not a.anywhere else None)
        if since is None or since[0] != key:
            since = st.since[a.id] = (key, fleet.time)
        zid = shares.get(a.id)
        floor = floors.get(zid)
        if floor is None:  # one set per team's floor: hashed once, not per robot
            zones = all_zones - zone_of.get(zid, frozenset()) if zid else all_zones
            floor = floors[zid] = (zones, zones | still)
        zones, around = floor
        if a.anywhere or pl.goal_cell is None:
            base, dist, goal = 0.0, None, -1
        else:
            base = (
                _CARRYING
                if run is not None and run.phase is Phase.CARRYING
                else (_WORKING if run is not None else 1.0)
            )
            goal = a.goal
            # round the floor teams hold (it stays closed a while), unless the goal
            # lies on it: then up to its edge, to wait there
            dist = guide.table(goal, around)
            if math.isinf(dist[a.start]):
                dist = guide.table(goal, zones)
            if math.isinf(dist[a.start]):
                dist = guide.table(goal)
        prio = base + (fleet.time - since[1]) / step_s + (i % 97) / 97.0
        if dist is not None:
            base += _AT_GOAL
            if a.start == goal:
                prio = base + (i % 97) / 97.0
        avoid = st.clear_of.get(a.id)
        mine = a.id if a.id in holds else None
        closed = closed_of.get((zid, mine))
        if closed is None:
            goals = [c for h, cells in holds.items() if h != a.id for c in cells]
            closed = closed_of[(zid, mine)] = zones.union(goals)
        theta = float(fleet.estimate[r.index, 2])
        heading = round(theta / eighth) % 8
        if avoid:
            closed = closed | avoid
        ag = PibtAgent(a.start, dist, prio, base, heading, goal, closed)
        if a.start in closed:
            ag.exit = guide.exit_table(closed)
            ag.priority += 1000.0 if avoid else 500.0
        out.append(ag)
    return out


def _goal_holds(
    ctx: Context,
    st: TrafficState,
    guide: Guidance,
    robots: list,
    shares: dict[str, str],
) -> dict[str, frozenset[int]]:
    """The floor round a goal point that the robot about to reach it holds alone:
    its last approach (the point lies off the cell's centre) needs the cells beside
    it clear. Of the robots bound for one goal cell, the one on it holds it; the
    others wait outside (held sooner, the hold would lock a robot in its way). A
    team member's slot needs none: its team's floor keeps others out, and its
    team-mates' slots are closer."""
    nearest: dict[int, tuple[float, str, np.ndarray]] = {}
    for _, a, pl in robots:
        if a.anywhere or pl.goal_cell is None or pl.goal_point is None:
            continue
        if a.id in shares:
            continue
        d = guide.table(a.goal)[a.start]
        best = nearest.get(a.goal)
        if best is None or d < best[0]:
            nearest[a.goal] = (d, a.id, pl.goal_point)
    reach = ctx.params.traffic_hold_m
    out: dict[str, frozenset[int]] = {}
    for goal, (d, aid, pt) in nearest.items():
        if d <= 0.0:
            out[aid] = _at_goal(st, pt, reach)[1] | {goal}
    return out


def _in_the_way(
    teams: list, covers: dict, robots: list, paths: list[list[int]]
) -> tuple[list[str], list[str]]:
    """Teams whose planned cells a robot still stands on at some step (PIBT could
    not clear them: these wait this plan), and those robots."""
    out: list[str] = []
    who: list[str] = []
    for _, a, _ in teams:
        cover = covers[a.id]
        swept = frozenset().union(*cover)
        last = len(cover) - 1
        for (_, ra, _), path in zip(robots, paths, strict=True):
            if swept.isdisjoint(path):
                continue  # nowhere near the team's cells at any step
            hit = any(
                path[k] in cover[min(k, last)]
                or (path[k] != path[k - 1] and path[k] in cover[min(k - 1, last)])
                for k in range(1, len(path))
            )
            if hit:
                if a.id not in out:
                    out.append(a.id)
                who.append(ra.id)
    return out, who

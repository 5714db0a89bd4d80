"""Planned traffic: every robot and every carrying team moves along cells it has
reserved in space and time, in the order of passage the plan gives each shared cell.

The floor is a grid of cells a robot wide plus a margin
(:class:`sim.traffic.FloorGraph`).
Every ``traffic_replan_s`` (sooner when a goal changes) the whole fleet is planned
again from where it stands, as in RHCR (Li et al. 2021): windowed prioritized
space-time A* (:func:`sim.traffic.plan_path`), each agent holding only the cells
within its window, ending where it may wait for good. Teams are agents with the
footprint of their load; a team gathering or forming holds its floor, and robots
standing on it are planned out first. Idle robots have no goal and are pushed aside
by the plan, then go back to a parking place.

Execution follows the Action Dependency Graph (Hönig et al. 2019): a robot drives
through the cells of its plan as far as every robot planned through them earlier
has left them, so delays slow robots down but cannot lock them. The reactive rules
(give way, back off, aside, give up) stay underneath as a last resort.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.executor.context import Context
from sim.executor.routing import route
from sim.executor.state import Fleet, Phase, RobotRun, TaskRun
from sim.executor.traffic_state import AgentPlan, MoveWatch, TrafficState
from sim.neighbours import pairs_near
from sim.planning import Planner
from sim.traffic import (
    Agent,
    DependencyGraph,
    FloorGraph,
    Footprint,
    Hold,
    Move,
    PlanParams,
    ReservationConflict,
    ReservationTable,
    plan_path,
)

__all__ = ["build", "update"]

_GOALS_KEPT = 4096  # goal points whose cells are kept (the cache starts over past it)


_NO_GOAL = np.array([np.nan, np.nan])  # an idle robot in the plan key


def build(ctx: Context) -> TrafficState:
    """The traffic layer for the executor's floor: the cell graph and its timing."""
    p = ctx.params
    radius = ctx.fleet.world.radius
    cell = p.traffic_cell_m if p.traffic_cell_m > 0 else 2 * radius + 0.25
    wh = ctx.maps.warehouse
    free = _free_cells(ctx.maps.planner, wh.width, wh.height, cell)
    st = TrafficState(_graph(ctx, free, cell), cell)
    st.map_version = ctx.maps.planner.version
    st.home = ctx.fleet.points().copy()
    return st


def _graph(ctx: Context, free: np.ndarray, cell: float) -> FloorGraph:
    """The robots' cells, 8-connected, with the scenario's one-way lanes."""
    g = FloorGraph(free, cell, diagonal=True)
    for lane in ctx.fleet.world.scenario.map.one_way:
        g = g.one_way(lane.rect, lane.step)
    return g


def _free_cells(
    planner: Planner, width: float, height: float, cell: float
) -> np.ndarray:
    """Cells whose centre is free on ``planner``'s grid (sensed obstacles included)."""
    nx, ny = max(1, int(width / cell)), max(1, int(height / cell))
    xs = (np.arange(nx) + 0.5) * cell
    ys = (np.arange(ny) + 0.5) * cell
    gx, gy = np.meshgrid(xs, ys)
    return planner.free_at(np.column_stack([gx.ravel(), gy.ravel()])).reshape(ny, nx)


# -- one tick -------------------------------------------------------------------


def update(ctx: Context, st: TrafficState) -> None:
    """Moves done, a new plan when one is due, and what each robot may drive to."""
    fleet, p = ctx.fleet, ctx.params
    if ctx.maps.planner.version != st.map_version:
        _sensed(ctx, st)
    _park_idle(ctx, st)
    pts = fleet.points()
    _complete_moves(ctx, st, pts)
    key = _key(ctx)
    if key != st.key:
        st.key = key
        st.dirty = True
    since = fleet.time - st.planned_at
    due = st.dirty or (st.running_low is not None and st.running_low(ctx, st))
    if since >= p.traffic_replan_s or (due and since >= p.traffic_min_replan_s):
        _replan(ctx, st, pts)
        _complete_moves(ctx, st, pts)
    _apply(ctx, st, pts)
    _watchdog(ctx, st, pts)


def _watchdog(ctx: Context, st: TrafficState, pts: np.ndarray) -> None:
    """A robot with work that may move but has not made ``traffic_progress_m`` in
    ``traffic_watchdog_s`` (one the plan holds: in four times that) is stalled by
    something the plan does not see: it drives on its own under the reactive rules
    for ``traffic_rescue_s``, the plan steering round it, instead of waiting."""
    fleet, p = ctx.fleet, ctx.params
    now = fleet.time
    n = len(fleet.robots)
    if len(st.progress_at) != n:
        st.progress_at = np.full((n, 3), np.nan)
    for k, until in list(st.rescue.items()):
        if now >= until or fleet.robots[k].goal is None:
            del st.rescue[k]
            st.dirty = True
    ref = st.progress_at
    busy = np.array([r.goal is not None and r.online for r in fleet.robots])
    moved = np.hypot(*(pts - ref[:, :2]).T) >= p.traffic_progress_m
    fresh = busy & (np.isnan(ref[:, 2]) | moved)
    ref[fresh, :2] = pts[fresh]
    ref[fresh, 2] = now
    ref[~busy, 2] = np.nan
    late = np.flatnonzero(busy & (now - ref[:, 2] > p.traffic_watchdog_s))
    for k in late.tolist():
        r = fleet.robots[k]
        if k in st.rescue or k in st.fallback:
            continue
        if r.held and now - ref[k, 2] <= 4.0 * p.traffic_watchdog_s:
            continue
        st.rescue[k] = now + p.traffic_rescue_s
        ref[k, :2], ref[k, 2] = pts[k], now
        fleet.counts.rescues += 1
        st.dirty = True
        ctx.log.robot("stalled", r, "no progress on its plan: driving on its own")


def _key(ctx: Context) -> tuple[object, ...]:
    """What the plan was made for: who is online, on which task, in which phase,
    going where. A change asks for a new plan."""
    fleet = ctx.fleet
    robots = fleet.robots
    # to the centimetre, as one array: a tuple per robot cost 0.27 ms a tick at 200
    goals = np.array([_NO_GOAL if r.goal is None else r.goal for r in robots])
    return (
        tuple([r.online for r in robots]),
        tuple([r.task for r in robots]),
        np.round(goals.reshape(-1, 2), 2).tobytes(),
        tuple([(tid, t.phase) for tid, t in fleet.tasks.items()]),
    )


def _sensed(ctx: Context, st: TrafficState) -> None:
    """Something unmapped was sensed: the cells it blocks leave the graphs, and the
    fleet plans again round it."""
    wh = ctx.maps.warehouse
    st.map_version = ctx.maps.planner.version
    free = _free_cells(ctx.maps.planner, wh.width, wh.height, st.cell_m)
    st.graph = _graph(ctx, free, st.cell_m)
    st.snapped.clear()
    st.home_cells = None
    st.goals.clear()
    st.team_graphs.clear()
    st.dirty = True
    ctx.fleet.counts.replans += 1


def _park_idle(ctx: Context, st: TrafficState) -> None:
    """Idle robots away from their parking place drive back to it, off the routes."""
    fleet = ctx.fleet
    idle = [
        r
        for r in fleet.robots
        if r.online and r.task is None and r.goal is None and not r.aside
    ]
    if not idle:
        return
    rows = [r.index for r in idle]
    here = fleet.points_of(rows)
    if st.home_cells is None:
        st.home_cells = np.array([_snap(st, h) for h in st.home]).reshape(-1, 2)
    spots = st.home_cells[rows]
    near = np.full(len(idle), st.cell_m)
    assert ctx.parking is not None
    homes = not len(ctx.parking.places)  # no parking places: every one goes home
    for i, r in enumerate(idle):
        if r.errand is not None:  # kept at a charger: back onto it
            spots[i], near[i] = r.errand, 0.5
        elif not homes:
            spots[i] = _snap(st, _spot(ctx, st, r, here[i]))
    away = np.hypot(here[:, 0] - spots[:, 0], here[:, 1] - spots[:, 1]) > near
    for k in np.flatnonzero(away).tolist():
        r = idle[k]
        r.goal = spots[k].copy()
        r.aside = True
        r.path = None
        r.progress.clear()


def _spot(ctx: Context, st: TrafficState, r: RobotRun, here: np.ndarray) -> np.ndarray:
    """Where ``r`` (at ``here``) parks: its parking place, else where it started."""
    assert ctx.parking is not None
    spot = ctx.parking.place_of(r.index, here)
    return st.home[r.index] if spot is None else spot


def _snap(st: TrafficState, pt: np.ndarray) -> np.ndarray:
    """The centre of the free cell nearest ``pt``: a robot parked there holds one
    cell, not the four round a point between them (kept until the graph changes)."""
    key = (float(pt[0]), float(pt[1]))
    got = st.snapped.get(key)
    if got is None:
        c = _cell_near(st.graph, pt)
        got = st.snapped[key] = pt.copy() if c is None else np.array(st.graph.center(c))
    return got


# -- the plan ---------------------------------------------------------------------


def _at_goal(
    st: TrafficState, pt: np.ndarray, reach_m: float
) -> tuple[int | None, frozenset[int]]:
    """The free cell nearest a goal point and the cells within ``reach_m`` of it
    (:func:`_cover`), kept until the graph changes: goals are a floor's places and
    team slots, met again and again."""
    key = (float(pt[0]), float(pt[1]), reach_m)
    got = st.goals.get(key)
    if got is None:
        if len(st.goals) >= _GOALS_KEPT:
            st.goals.clear()
        got = st.goals[key] = (_cell_near(st.graph, pt), _cover(st.graph, pt, reach_m))
    return got


def _cell_near(g: FloorGraph, pt: np.ndarray) -> int | None:
    """The free cell whose centre is nearest ``pt`` (within two cells)."""
    c = g.cell_at((float(pt[0]), float(pt[1])))
    if c is not None and np.hypot(*(np.array(g.center(c)) - pt)) < 0.5 * g.resolution:
        return c
    ix, iy = int(pt[0] / g.resolution), int(pt[1] / g.resolution)
    best, best_d = None, math.inf
    for jy in range(max(0, iy - 2), min(g.ny, iy + 3)):
        for jx in range(max(0, ix - 2), min(g.nx, ix + 3)):
            k = jy * g.nx + jx
            if g.is_free(k):
                d = math.hypot(*(np.array(g.center(k)) - pt))
                if d < best_d:
                    best, best_d = k, d
    return best


def _cover(g: FloorGraph, pts: np.ndarray, reach_m: float) -> frozenset[int]:
    """Cells whose centre lies within ``reach_m`` of a point of ``pts`` (one
    ``(2,)`` or several ``(k, 2)``): bodies there keep robots out of them."""
    return frozenset(_covered(g, pts, reach_m)[0])


def _covered(
    g: FloorGraph, pts: np.ndarray, reach_m: float
) -> tuple[list[int], list[float]]:
    """:func:`_cover`'s cells, ascending, and each one's distance to the nearest of
    ``pts`` (m)."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    res = g.resolution
    lo = np.maximum(((pts.min(axis=0) - reach_m) / res).astype(int), 0)
    hi = ((pts.max(axis=0) + reach_m) / res).astype(int)
    jx = np.arange(lo[0], min(g.nx, hi[0] + 1))
    jy = np.arange(lo[1], min(g.ny, hi[1] + 1))
    if not len(jx) or not len(jy):
        return [], []
    cx, cy = (jx + 0.5) * res, (jy + 0.5) * res
    # (k, ny, nx): every point against the window's cell centres, row by row
    d = np.hypot(
        pts[:, 0, None, None] - cx[None, None, :],
        pts[:, 1, None, None] - cy[None, :, None],
    ).min(axis=0)
    iy, ix = np.nonzero(d <= reach_m)
    cells = ((jy[iy] * g.nx) + jx[ix]).tolist()
    return cells, d[iy, ix].tolist()


def _shape(rel: np.ndarray, cell: float, reach_m: float) -> tuple[tuple[int, int], ...]:
    """A team's footprint as cell offsets: the cells within ``reach_m`` of a member
    when the team's centre is on the middle cell (members at ``rel`` from it)."""
    n = int((float(np.abs(rel).max()) + reach_m) / cell) + 1
    out = []
    for dy in range(-n, n + 1):
        for dx in range(-n, n + 1):
            d = np.hypot(rel[:, 0] - dx * cell, rel[:, 1] - dy * cell)
            if float(d.min()) <= reach_m:
                out.append((dx, dy))
    return tuple(out)


def _team_graph(ctx: Context, st: TrafficState, t: TaskRun) -> FloorGraph:
    """The cells the team's shape fits on (its planner's grid, sensed included)."""
    team = t.team
    assert team is not None
    key = round(team.reach, 3)
    g = st.team_graphs.get(key)
    if g is None:
        wh = ctx.maps.warehouse
        planner = ctx.maps.team_planner(team.formation)
        g = FloorGraph(_free_cells(planner, wh.width, wh.height, st.cell_m), st.cell_m)
        st.team_graphs[key] = g
    return g


def _own(
    g: FloorGraph, bodies: list[tuple[str, np.ndarray, float, int]]
) -> dict[str, frozenset[int]]:
    """The cells each body holds where it stands: those within its reach of its
    points, each cell to the nearest claimant (a team before a robot; ties to the
    lesser id), so holds never overlap. Bodies of one point are covered together."""
    cells: list[np.ndarray] = []
    dist: list[np.ndarray] = []
    who: list[np.ndarray] = []
    single: dict[float, list[int]] = {}
    for k, (_, pt, reach_m, _) in enumerate(bodies):
        if np.ndim(pt) == 1:
            single.setdefault(reach_m, []).append(k)
        else:
            cs, ds = _covered(g, pt, reach_m)
            cells.append(np.array(cs, dtype=np.int64))
            dist.append(np.array(ds, dtype=float))
            who.append(np.full(len(cs), k, dtype=np.int64))
    for reach_m, ks in single.items():
        c, d, w = _covered_each(g, np.array([bodies[k][1] for k in ks]), reach_m)
        cells.append(c)
        dist.append(d)
        who.append(np.array(ks, dtype=np.int64)[w])
    out: dict[str, set[int]] = {bid: set() for bid, _, _, _ in bodies}
    if not cells:
        return {bid: frozenset() for bid in out}
    cell, near, body = (np.concatenate(a) for a in (cells, dist, who))
    rank = np.array([b[3] for b in bodies])[body]
    by_id = np.argsort(np.argsort(np.array([b[0] for b in bodies], dtype=object)))
    order = np.lexsort((by_id[body], near, rank, cell))
    cell, body = cell[order], body[order]
    first = np.ones(len(cell), dtype=bool)
    first[1:] = cell[1:] != cell[:-1]
    for c, j in zip(cell[first].tolist(), body[first].tolist(), strict=True):
        out[bodies[j][0]].add(c)
    return {bid: frozenset(cs) for bid, cs in out.items()}


def _covered_each(
    g: FloorGraph, pts: np.ndarray, reach_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_covered` of each point of ``pts`` ``(n, 2)`` at once: the cells, their
    distances and the index of the point that covers them."""
    res = g.resolution
    m = int(reach_m / res) + 2
    off = np.arange(-m, m + 1)
    jx = np.floor(pts[:, 0] / res).astype(np.int64)[:, None] + off  # (n, w)
    jy = np.floor(pts[:, 1] / res).astype(np.int64)[:, None] + off
    cx, cy = (jx + 0.5) * res, (jy + 0.5) * res
    # (n, w, w): each point against its window's cell centres, row by row
    d = np.hypot(
        pts[:, 0, None, None] - cx[:, None, :], pts[:, 1, None, None] - cy[:, :, None]
    )
    inside = (
        (d <= reach_m)
        & ((jx >= 0) & (jx < g.nx))[:, None, :]
        & ((jy >= 0) & (jy < g.ny))[:, :, None]
    )
    k, iy, ix = np.nonzero(inside)
    return jy[k, iy] * g.nx + jx[k, ix], d[k, iy, ix], k


def _start(g: FloorGraph, pt: np.ndarray, own: frozenset[int]) -> int | None:
    """The free cell of its own nearest a body's point (None: it holds none)."""
    best, best_d = None, math.inf
    for c in own:
        if g.is_free(c):
            cx, cy = g.center(c)
            d = math.hypot(cx - pt[0], cy - pt[1])
            if d < best_d:
                best, best_d = c, d
    return best


@dataclass(eq=False)
class Survey:
    """The fleet as a plan starts from it: ``movers`` (rank, agent, its plan part)
    to plan, lowest rank first; ``statics`` bodies that stand (id, cell, cells held);
    ``zones`` the floor of teams gathering or forming (id, centre cell, cells);
    ``shares`` each gathering member's zone; ``graphs`` a team agent's own graph."""

    movers: list[tuple[int, Agent, AgentPlan]]
    statics: list[tuple[str, int, frozenset[int]]]
    zones: list[tuple[str, int, frozenset[int]]]
    shares: dict[str, str]
    graphs: dict[str, FloorGraph]


def _replan(ctx: Context, st: TrafficState, pts: np.ndarray) -> None:
    """Plan the whole fleet again from where it stands (one RHCR window)."""
    fleet, p = ctx.fleet, ctx.params
    st.planned_at = fleet.time
    st.dirty = False
    st.replans += 1
    if st.planner is not None:  # another policy (PIBT) plans from this survey
        sv = survey(ctx, st, pts)
        install(ctx, st, sv, st.planner(ctx, st, sv))
        return
    sv = survey(ctx, st, pts)
    movers, statics, zones, shares, graphs = (
        sv.movers,
        sv.statics,
        sv.zones,
        sv.shares,
        sv.graphs,
    )
    g = st.graph
    params = PlanParams(
        horizon=p.traffic_horizon, commit=True, max_expansions=p.traffic_max_expansions
    )
    firm = set(st.firm)
    paths, stuck = _plan(g, shares, statics, zones, movers, graphs, params, firm)
    first = {a.id for _, a, _ in movers if a.id in stuck and not a.anywhere}
    if first:
        # again, those that found no way first; idle ones that could not be pushed
        # aside stand firm where they are, so nobody plans through them
        movers.sort(key=lambda m: (m[1].id not in first, m[0]))
        firm |= set(stuck)
        paths, stuck = _plan(g, shares, statics, zones, movers, graphs, params, firm)
    # idle robots that could not be pushed aside stand firm in the next plan too
    st.firm = [a.id for _, a, _ in movers if a.id in stuck and a.anywhere]
    st.promoted = stuck
    install(ctx, st, sv, paths)


def survey(ctx: Context, st: TrafficState, pts: np.ndarray) -> Survey:
    """Who plans, who stands, and which floor teams hold, from where all stand."""
    fleet, p = ctx.fleet, ctx.params
    g = st.graph
    hold_m = p.traffic_hold_m
    groups: dict[str, str] = {}  # each robot's (or team's) task group
    shares: dict[str, str] = {}  # a gathering member may use its team's floor
    zones: list[tuple[str, int, frozenset[int]]] = []
    teams: list[tuple[str, TaskRun, np.ndarray]] = []
    in_team: set[int] = set()
    waiting: set[int] = set()  # gathering members at their slots: they stay there
    bodies: list[tuple[str, np.ndarray, float, int]] = []
    for tid, t in fleet.tasks.items():
        team = t.team
        if team is None:
            continue
        if t.phase in (Phase.GATHERING, Phase.FORMING) and team.slots is not None:
            centre = team.slots.mean(axis=0)
            c = _cell_near(g, centre)
            if c is not None:
                zid = "zone:" + tid
                for m in t.members:
                    shares[fleet.robots[m].id] = zid
                cells = _cover(g, centre, team.reach + hold_m)
                zones.append((zid, c, cells))
            for m in t.members:
                groups[fleet.robots[m].id] = tid
            if t.phase is Phase.FORMING:
                in_team.update(t.members)
            else:
                waiting.update(team.at_slot)
        elif t.phase is Phase.CARRYING:
            in_team.update(t.members)
            aid = "team:" + tid
            centre = pts[t.members].mean(axis=0)
            teams.append((aid, t, centre))
            bodies.append((aid, pts[t.members], p.traffic_team_hold_m, 0))
    for r in fleet.robots:
        if r.index not in in_team:
            bodies.append((r.id, pts[r.index], hold_m, 1))
    own = _own(g, bodies)
    statics: list[tuple[str, int, frozenset[int]]] = []
    movers: list[tuple[int, Agent, AgentPlan]] = []
    graphs: dict[str, FloorGraph] = {}
    st.fallback.clear()
    for aid, t, centre in teams:
        team = t.team
        assert team is not None
        tg = _team_graph(ctx, st, t)
        mine = own[aid]
        start = _start(tg, centre, mine)
        drop = np.array(t.job.dropoff, dtype=float)
        end = _cell_near(tg, drop)
        if start is None or end is None or math.isinf(tg.distances_to(end)[start]):
            cell = _start(g, centre, mine)
            statics.append((aid, min(mine, default=0) if cell is None else cell, mine))
            continue
        rel = pts[t.members] - centre
        shape = _shape(rel, st.cell_m, p.traffic_team_hold_m)
        hold = Hold(mine, _cover(g, drop + rel, p.traffic_team_hold_m), end, True)
        graphs[aid] = tg
        plan = AgentPlan(aid, list(t.members), [], drop, t.job.task, end)
        movers.append((0, Agent(aid, start, end, shape, hold), plan))
    zone_cells = [cells for _, _, cells in zones]
    for r in fleet.robots:
        if r.index in in_team:
            continue
        pt = pts[r.index]
        mine = own[r.id]
        start = _start(g, pt, mine)
        if r.index in waiting and start is not None:
            # its cell only: its team's floor keeps others out, and a team-mate's
            # slot may lie within a hold's reach of it
            statics.append((r.id, start, frozenset({start})))
            continue
        if not r.online or start is None or r.index in st.rescue:
            if mine:
                statics.append((r.id, start if start is not None else min(mine), mine))
            if r.online:
                st.fallback.add(r.index)
                _drive_reactive(ctx, r)
            continue
        group = groups.get(r.id, r.id)
        run = fleet.task_of(r)
        goal: int | None = None
        goal_pt: np.ndarray | None = None
        if r.goal is None:
            agent = Agent(r.id, start, start, 0, Hold(mine), anywhere=True)
            rank = 4
        else:
            goal_pt = r.goal.copy()
            goal, near = _at_goal(st, goal_pt, hold_m)
            if goal is None or math.isinf(g.distances_to(goal)[start]):
                # off the cells' graph (an aisle narrower than its cells line
                # up with): the reactive rules drive it, the plan steers round it
                st.fallback.add(r.index)
                statics.append((r.id, start, mine))
                _drive_reactive(ctx, r)
                continue
            # a member's slot lies in its team's floor, which keeps others out;
            # its team-mates' slots are closer than a hold's reach
            if r.id in shares:
                near = frozenset()
            hold = Hold(mine, near, goal)
            agent = Agent(r.id, start, goal, 0, hold)
            rank = 4 if run is None else (1 if run.phase is Phase.CARRYING else 2)
        if any(mine & z for z in zone_cells) and not any(
            z[0] == "zone:" + group for z in zones
        ):
            rank = -1  # stands on floor a team needs: planned out of it first
        if r.id in st.promoted and not agent.anywhere:
            rank = min(rank, -2)
        movers.append(
            (rank, agent, AgentPlan(r.id, [r.index], [], goal_pt, group, goal))
        )
    movers.sort(key=lambda m: m[0])
    return Survey(movers, statics, zones, shares, graphs)


def install(
    ctx: Context, st: TrafficState, sv: Survey, paths: dict[str, list[int]]
) -> None:
    """Put ``paths`` in force: each agent's plan part, and the dependency graph of
    their passages that execution follows."""
    fleet, g = ctx.fleet, st.graph
    plans: dict[str, AgentPlan] = {}
    adg_paths: dict[str, Sequence[int]] = {}
    radii: dict[str, Footprint] = {}
    holds: dict[str, Hold] = {}
    for _, a, plan in sv.movers:
        plan.cells = paths.get(a.id, [a.start])
        plans[a.id] = plan
        adg_paths[a.id] = plan.cells
        radii[a.id] = a.radius
        holds[a.id] = a.hold
    for sid, cell, cover in sv.statics:
        adg_paths[sid] = [cell]
        holds[sid] = Hold(cover)
    st.plans = plans
    st.adg = DependencyGraph(g, adg_paths, radii, 0, holds, sv.shares)
    for r in fleet.robots:
        r.progress.clear()
    for t in fleet.tasks.values():
        # a team's last approach measures what is left by the spot, not by the
        # path: it keeps its window, or a team held short of the spot by what
        # stands there would never settle under plans made every second (PIBT)
        if t.team is not None and not t.team.final:
            t.team.progress.clear()


def _drive_reactive(ctx: Context, r: RobotRun) -> None:
    """A robot the cells cannot carry (it stands, or is bound, where no cell's
    centre is free: an aisle narrower than the cells line up with) follows a path
    of its own, under the reactive rules; the plan steers round where it is."""
    if r.goal is not None and (r.path is None or r.plan_limit is not None):
        r.plan_limit = None
        r.held = r.stand = False
        route(ctx, r, (float(r.goal[0]), float(r.goal[1])))


def _plan(
    g: FloorGraph,
    shares: dict[str, str],
    statics: list[tuple[str, int, frozenset[int]]],
    zones: list[tuple[str, int, frozenset[int]]],
    movers: list[tuple[int, Agent, AgentPlan]],
    graphs: dict[str, FloorGraph],
    params: PlanParams,
    firm: set[str],
) -> tuple[dict[str, list[int]], list[str]]:
    """Prioritized planning in ``movers`` order; robots ranked below 0 (standing on a
    team's floor, or stuck last time) before the teams' floor is held."""
    table = ReservationTable(g, shares)
    for sid, cell, cover in statics:
        with contextlib.suppress(ReservationConflict):
            table.reserve(sid, [cell], 0, 0, hold=Hold(cover, cover, cell))
    # who has not planned yet stands where it is for a step (those planned before
    # it may make it give way), for the whole window if it could not move last time
    window = (params.horizon or 1) + 1
    for _, a, _ in movers:
        stand = [a.start] * (window if a.id in firm else 2)
        with contextlib.suppress(ReservationConflict):
            table.reserve(a.id, stand, 0, a.radius, park=False, hold=a.hold)
    paths: dict[str, list[int]] = {}
    stuck: list[str] = []
    zones_held = False
    for rank, a, _ in movers:
        if rank >= 0 and not zones_held:
            _hold_zones(table, zones)
            zones_held = True
        table.release(a.id)
        path = plan_reserved(graphs.get(a.id, g), table, a, params)
        if path is None:
            stuck.append(a.id)
            for tail in ([a.start] * window, [a.start], [a.start, a.start]):
                with contextlib.suppress(ReservationConflict):
                    table.reserve(
                        a.id, tail, 0, a.radius, park=len(tail) != 2, hold=a.hold
                    )
                    break
            continue
        paths[a.id] = path
    if not zones_held:
        _hold_zones(table, zones)
    return paths, stuck


def plan_reserved(
    g: FloorGraph, table: ReservationTable, a: Agent, params: PlanParams
) -> list[int] | None:
    """The agent's space-time path, reserved in ``table``; None if it has none."""
    path = plan_path(g, table, a, 0, params)
    if path is not None:
        try:
            table.reserve(a.id, path, 0, a.radius, hold=a.hold)
        except ReservationConflict:
            path = None
    return path


def _hold_zones(
    table: ReservationTable, zones: list[tuple[str, int, frozenset[int]]]
) -> None:
    """Teams gathering or forming hold their floor for good, from when the robots
    planned off it have left."""
    for zid, cell, cells in zones:
        t = table.free_after(cells, zid)
        if t is None:
            continue
        with contextlib.suppress(ReservationConflict):
            table.reserve(zid, [cell], t, 0, hold=Hold(cells, cells, cell))


# -- execution --------------------------------------------------------------------


def _complete_moves(ctx: Context, st: TrafficState, pts: np.ndarray) -> None:
    """Every agent's moves it has made: its point is close to the cell moved to
    (tested for the whole fleet at once; the chain of moves only where one is)."""
    adg = st.adg
    if adg is None:
        return
    near = ctx.params.traffic_reach * st.cell_m
    g = st.graph
    w = _watched(st, adg)
    if not w.ids:
        return
    here = _here(w, pts)
    d = np.hypot(here[:, 0] - w.dst[:, 0], here[:, 1] - w.dst[:, 1])
    for k in np.flatnonzero(d <= near).tolist():
        aid = w.ids[k]
        hx, hy = here[k]
        while True:
            m = adg.next_move(aid)
            if m is None or not adg.ready(aid):
                break
            cx, cy = g.center(m.dst)
            if math.hypot(hx - cx, hy - cy) > near:
                break
            adg.complete(aid)
        m = adg.next_move(aid)
        w.dst[k] = g.center(m.dst) if m is not None else (math.nan, math.nan)


def _here(w: MoveWatch, pts: np.ndarray) -> np.ndarray:
    """Where each agent of the plan is ``(n, 2)``, in its order: its robot's control
    point, or its team's centre."""
    here = pts[w.rows]
    if w.teams:
        sums = np.add.reduceat(pts[w.members], w.starts, axis=0)
        here[w.team_index] = sums / w.sizes[:, None]
    return here


def _watched(st: TrafficState, adg: DependencyGraph) -> MoveWatch:
    """The plan in force's :class:`MoveWatch`, made when the plan is new."""
    w = st.watch
    if w is None or w.adg is not adg:
        w = st.watch = _watch(adg, st.plans, st.graph)
    return w


def _watch(
    adg: DependencyGraph, plans: dict[str, AgentPlan], g: FloorGraph
) -> MoveWatch:
    """The plan's agents as :class:`MoveWatch` arrays, next moves as they stand."""
    ids = list(plans)
    dst = np.full((len(ids), 2), math.nan)
    teams = []
    for k, aid in enumerate(ids):
        m = adg.next_move(aid)
        if m is not None:
            dst[k] = g.center(m.dst)
        if len(plans[aid].rows) > 1:
            teams.append((k, plans[aid].rows))
    rows = np.array([plans[aid].rows[0] for aid in ids], dtype=np.int64)
    last = [g.center(plans[aid].cells[-1]) for aid in ids]
    return MoveWatch(adg, ids, rows, teams, dst, np.array(last).reshape(-1, 2))


def _lookahead(
    adg: DependencyGraph, aid: str, plan: AgentPlan
) -> tuple[int, int, int, bool]:
    """What the agent may chain now, as the dependency graph stands: the index of
    its next move, how many moves ahead it may chain (up to a turn back), how many
    of those wait on nobody, and whether they end its plan at its goal."""
    moves = adg.moves[aid]
    m0 = adg.next_move(aid)
    k0 = len(moves) if m0 is None else m0.index
    n = len(moves) - k0
    for i in range(1, n):
        if moves[k0 + i].dst == moves[k0 + i - 1].src:
            n = i  # it turns back: reach the turn first
            break
    ok = 0
    for m in moves[k0 : k0 + n]:
        if not all(adg.moves[a][i].done for a, i in m.after if a != aid):
            break
        ok += 1
    full = (
        plan.goal_point is not None
        and bool(plan.cells)
        and plan.cells[-1] == plan.goal_cell
        and k0 + n == len(moves)
    )
    return k0, n, ok, full


def _apply(ctx: Context, st: TrafficState, pts: np.ndarray) -> None:
    """Write each planned robot's and team's drive path: the cells ahead, as far as
    the plan lets it go now. What the dependency graph allows is worked out again
    only when a move completes; a path that would come out the same only has its
    first point moved to where the robot is."""
    fleet, p = ctx.fleet, ctx.params
    adg = st.adg
    if adg is None:
        return
    g = st.graph
    touched = adg.take_touched()
    w = _watched(st, adg)
    # its body this far off its cell's centre: it drives on until this near
    stand, settle = p.arrive_m, 0.4 * p.arrive_m
    here_of = _here(w, pts)  # in the order of st.plans
    body = fleet.estimate[w.rows, :2]
    off = np.hypot(body[:, 0] - w.last[:, 0], body[:, 1] - w.last[:, 1]).tolist()
    # the last guard, for every agent whose next move waits on nobody, at once
    gated: list[int] = []
    for i, (aid, plan) in enumerate(st.plans.items()):
        if plan.ahead is None or aid in touched:
            plan.ahead = _lookahead(adg, aid, plan)
        if plan.ahead[2]:
            gated.append(i)
    blocked = _gates_blocked(fleet, st, w, gated, here_of, pts, p.traffic_gate_m)
    robots = fleet.robots
    for i, (aid, plan) in enumerate(st.plans.items()):
        assert plan.ahead is not None
        k0, n, ok, full = plan.ahead
        single = len(plan.rows) == 1
        r = robots[plan.rows[0]]
        if single:
            if r.index in st.fallback:
                continue
            if r.goal is None and not n:
                # idle: stand on the centre of its cell, holding that one only
                r.stand = True
                driving = r.path is not None and r.path is plan.written_path
                if off[i] > (settle if driving else stand):
                    if driving and r.path is not None:
                        r.path[0] = pts[r.index]
                    else:
                        cx, cy = w.last[i]
                        hx, hy = pts[r.index]
                        r.path = plan.written_path = np.array([[hx, hy], [cx, cy]])
                    r.seg, r.plan_limit = 0, 1
                else:
                    r.path, r.plan_limit = None, None
                r.held = False
                continue
        allowed = 0 if i in blocked else ok
        if allowed == n and full:
            allowed += 1
        held = allowed == 0 and n > 0
        here = here_of[i]
        sig = (k0, n, allowed, full)
        moves = adg.moves[aid]
        if single:
            if (
                r.path is not None
                and r.path is plan.written_path
                and (plan.written == sig)
            ):
                r.path[0] = here
            else:
                r.path = plan.written_path = _drive_path(g, plan, moves, here, sig)
                plan.written = sig
            r.seg = 0
            r.plan_limit = 1 if allowed == 0 and not (full and not n) else allowed
            r.held = held
            # the goal point is where its control point is to be; a cell's centre
            # where its body is, or a neighbour's body could reach into it
            r.stand = not (full and r.plan_limit == len(r.path) - 1)
        else:
            t = fleet.tasks.get(plan.group)
            if t is None or t.team is None:
                continue
            team = t.team
            if (
                team.path is not None
                and team.path is plan.written_path
                and plan.written == sig
            ):
                team.path[0] = here
            else:
                path = _drive_path(g, plan, moves, here, sig)
                team.path = path[: allowed + 1] if allowed else here[None, :].copy()
                plan.written_path, plan.written = team.path, sig
                team.path_full = full and allowed == len(path) - 1
            team.seg = 0
            team.held = held


def _drive_path(
    g: FloorGraph,
    plan: AgentPlan,
    moves: list[Move],
    here: np.ndarray,
    sig: tuple[object, ...],
) -> np.ndarray:
    """The drive path from ``here``: the centres of the moves ahead (and the goal
    point where they end the plan at it); a single robot that may not move yet
    heads onto the centre of its cell, so it holds that one only."""
    k0, n, allowed, full = sig
    assert isinstance(k0, int) and isinstance(n, int)
    if plan.way is None:
        plan.way = np.array([g.center(m.dst) for m in moves]).reshape(-1, 2)
    way = plan.way[k0 : k0 + n]
    if full and plan.goal_point is not None:
        way = np.vstack([way, plan.goal_point.reshape(1, 2)])
    if allowed == 0 and len(plan.rows) == 1 and not (full and not n):
        cell = moves[k0].src if k0 < len(moves) else plan.cells[-1]
        way = np.array([g.center(cell)])
    return np.vstack([here[None, :], way])


def _gates_blocked(
    fleet: Fleet,
    st: TrafficState,
    w: MoveWatch,
    agents: list[int],
    here: np.ndarray,
    pts: np.ndarray,
    gate: float,
) -> set[int]:
    """Which of ``agents`` (indices into the plan's :class:`MoveWatch`; ``here``
    where each is) have a robot outside their group where their next move takes
    them: on the cell a robot enters, or where a team's members will stand once
    its centre is on the cell it enters (the load's middle is empty floor). A body
    the plan did not know of: the last guard against a stale plan. All tested at
    once."""
    if not agents:
        return set()
    owner = np.asarray(agents, dtype=np.int64)
    teams = w.is_team[owner]
    singles = owner[~teams]
    targets = w.dst[singles]
    if teams.any():
        team_rows = dict(w.teams)
        parts, owners = [targets], [singles]
        for i in owner[teams].tolist():
            members = pts[team_rows[i]]
            parts.append(members + (w.dst[i] - here[i]))
            owners.append(np.full(len(members), i, dtype=np.int64))
        targets, owner = np.vstack(parts), np.concatenate(owners)
    own = np.full(len(owner), -1, dtype=np.int64)  # a robot's own body is no obstacle
    own[: len(singles)] = w.rows[singles]
    ks, js = pairs_near(targets, pts, gate)
    keep = js != own[ks]
    out: set[int] = set()
    robots, plans, ids = fleet.robots, st.plans, w.ids
    for i, j in zip(owner[ks[keep]].tolist(), js[keep].tolist(), strict=True):
        if i in out:
            continue
        plan = plans[ids[i]]
        if j in plan.rows:
            continue
        task = robots[j].task
        if task is None or task != plan.group:
            out.add(i)
    return out

"""Paths in space and time: space-time A* against the reservation table, windowed as
in Li et al. 2021 (RHCR, "Lifelong Multi-Agent Path Finding in Large-Scale
Warehouses"): conflicts are resolved for the next ``horizon`` steps, the rest of the
way is the plain shortest path, and agents plan again as the window rolls.
Agents plan one after another in priority order (prioritized planning), each
around the reservations of those before it.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sim.traffic.graph import FloorGraph, Footprint
from sim.traffic.reservations import (
    NO_HOLD,
    Hold,
    ReservationConflict,
    ReservationTable,
)

__all__ = ["Agent", "PlanParams", "plan_fleet", "plan_path"]


@dataclass(frozen=True)
class PlanParams:
    """``horizon``: steps within which reservations are respected (None: all the
    way); ``max_steps``: the longest path looked for; ``max_expansions``: the search
    gives up past that many states. ``commit``: return only the part within the
    horizon, ending where the agent may wait for good (what an executor that plans
    again as the window rolls should hold), instead of the whole way."""

    horizon: int | None = None
    max_steps: int = 4000
    max_expansions: int = 200_000
    commit: bool = False

    def __post_init__(self) -> None:
        if self.horizon is not None and self.horizon < 1:
            raise ValueError("PlanParams: horizon must be at least 1 step")
        if self.max_steps < 1 or self.max_expansions < 1:
            raise ValueError("PlanParams: max_steps and max_expansions must be >= 1")


@dataclass(frozen=True)
class Agent:
    """One planning agent: a robot, or a team as one large agent of footprint
    ``radius`` cells. ``hold``: cells its body covers at the start and the goal
    beyond the footprint. ``anywhere``: it has no goal of its own (an idle robot)
    and waits at the nearest cell nobody needs, its start if it can."""

    id: str
    start: int
    goal: int
    radius: Footprint = 0
    hold: Hold = NO_HOLD
    anywhere: bool = False


def plan_path(
    graph: FloorGraph,
    table: ReservationTable,
    agent: Agent,
    t0: int = 0,
    params: PlanParams | None = None,
) -> list[int] | None:
    """The shortest timed path (``path[k]`` the cell at step ``t0 + k``) from the
    agent's start to its goal that holds no cell or edge another agent has
    reserved within the horizon, ending where the agent may park; None if there
    is none within the limits."""
    p = params or PlanParams()
    dist: list[float]
    if agent.anywhere:
        dist = [0.0] * (graph.nx * graph.ny)
    else:
        dist = graph.distance_list(agent.goal)
        if math.isinf(dist[agent.start]):
            return None
    fp = graph.disc
    point = isinstance(agent.radius, float | int) and agent.radius < 1
    nx = graph.nx
    # a diagonal step's offset -> the offsets of the two cells beside it
    diagonal = (
        {nx + 1: (1, nx), nx - 1: (-1, nx), 1 - nx: (1, -nx), -nx - 1: (-1, -nx)}
        if graph.diagonal
        else {}
    )
    narrow = graph.diagonal and nx <= 2  # there a diagonal's offset is ambiguous
    hold = agent.hold
    goal_cells = frozenset(fp(agent.goal, agent.radius)) | (
        hold.goal_cells if hold.goal == agent.goal else frozenset()
    )
    start_cells = hold.start or frozenset(fp(agent.start, agent.radius))
    end = None if p.horizon is None else t0 + p.horizon
    free_cell = table.free_cell
    tie = itertools.count()
    start = (agent.start, t0)
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    # ties go to fewer moves (wait rather than dance round), then to the deeper
    frontier = [(dist[agent.start], 0, 0, next(tie), agent.start, t0)]
    expanded = 0
    while frontier:
        _, moves, _, _, cell, t = heapq.heappop(frontier)
        expanded += 1
        if expanded > p.max_expansions:
            return None
        if agent.anywhere:
            stay = start_cells if (cell == agent.start and t == t0) else None
            if table.free_from(stay or fp(cell, agent.radius), t, agent.id):
                return _rebuild(parent, (cell, t))
        elif end is not None and t >= end:
            if not p.commit:
                # beyond the window: the rest is the plain shortest path
                return _rebuild(parent, (cell, t)) + _descend(graph, dist, cell)[1:]
            if table.free_from(fp(cell, agent.radius), t, agent.id):
                return _rebuild(parent, (cell, t))
        if cell == agent.goal and table.free_from(goal_cells, t, agent.id):
            return _rebuild(parent, (cell, t))
        if t - t0 >= p.max_steps:
            continue
        for nxt in (cell, *graph.neighbours(cell)):
            state = (nxt, t + 1)
            if state in parent or dist[nxt] == math.inf:
                continue
            cells: Iterable[int]
            if hold.keep and nxt == cell == agent.start and moves == 0:
                cells = start_cells
            elif point:
                if not free_cell(nxt, t + 1, agent.id):
                    continue
                if nxt != cell and not free_cell(nxt, t, agent.id):
                    continue  # someone leaves it this step: no following into it
                cells = ()
            else:
                cells = fp(nxt, agent.radius)
            if cells:
                if not table.free(cells, t + 1, agent.id):
                    continue
                if nxt != cell and not table.free(cells, t, agent.id):
                    continue  # someone leaves it this step: no following into it
            if narrow:
                side = graph.corners(cell, nxt)
            else:
                off = diagonal.get(nxt - cell)
                side = (cell + off[0], cell + off[1]) if off else ()
            if side and not table.free(side, t, agent.id):
                continue  # a diagonal passes close to the cells beside it
            if nxt != cell and table.swap(cell, nxt, t, agent.id):
                continue
            parent[state] = (cell, t)
            g = t + 1 - t0
            # ties go to the shorter way: a diagonal counts its length
            step = moves + (0 if nxt == cell else (3 if side else 2))
            heapq.heappush(frontier, (g + dist[nxt], step, -g, next(tie), nxt, t + 1))
    return None


def plan_fleet(
    graph: FloorGraph,
    agents: Sequence[Agent],
    t0: int = 0,
    params: PlanParams | None = None,
    table: ReservationTable | None = None,
    graphs: dict[str, FloorGraph] | None = None,
) -> tuple[dict[str, list[int]], list[str]]:
    """Prioritized planning in the order given: each agent's path is reserved before
    the next plans (on its own graph in ``graphs``, if it has one: a team's, of the
    cells its shape fits). The paths, and the agents no path was found for (they
    hold their start, reserved, for the others to plan round)."""
    table = table or ReservationTable(graph)
    graphs = graphs or {}
    for a in agents:  # who has not planned yet stands where it is for a step
        # two standing on one cell: the later one plans round the first
        with contextlib.suppress(ReservationConflict):
            table.reserve(
                a.id, [a.start, a.start], t0, a.radius, park=False, hold=a.hold
            )
    paths: dict[str, list[int]] = {}
    stuck: list[str] = []
    for a in agents:
        table.release(a.id)
        path = plan_path(graphs.get(a.id, graph), table, a, t0, params)
        if path is not None:
            try:
                table.reserve(a.id, path, t0, a.radius, hold=a.hold)
            except ReservationConflict:
                path = None
        if path is None:
            stuck.append(a.id)
            try:
                table.reserve(a.id, [a.start], t0, a.radius, hold=a.hold)
            except ReservationConflict:
                table.reserve(
                    a.id, [a.start, a.start], t0, a.radius, park=False, hold=a.hold
                )
            continue
        paths[a.id] = path
    return paths, stuck


def _rebuild(
    parent: dict[tuple[int, int], tuple[int, int] | None], state: tuple[int, int]
) -> list[int]:
    out = []
    at: tuple[int, int] | None = state
    while at is not None:
        out.append(at[0])
        at = parent[at]
    out.reverse()
    return out


def _descend(graph: FloorGraph, dist: list[float], cell: int) -> list[int]:
    """From ``cell`` down the distance field ``dist`` to its zero (the goal)."""
    out = [cell]
    while dist[out[-1]] > 0:
        out.append(min(graph.neighbours(out[-1]), key=lambda v: float(dist[v])))
    return out

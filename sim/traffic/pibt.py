"""Priority Inheritance with Backtracking (PIBT; Okumura et al., "Priority
Inheritance with Backtracking for Iterative Multi-agent Path Finding", AIJ 2022),
lifelong and guided, as the League of Robot Runners winners build on it (WPPL 2023,
EPIBT 2024).

One step moves the whole fleet by at most one cell each. Agents choose in priority
order, each taking the free neighbour (or its own cell) that is cheapest to its goal
under the guidance costs, with a penalty for turning; an agent that wants a cell
another stands on *pushes* it: the other inherits the priority and must move first,
and if it cannot, the first tries its next choice (backtracking). Priorities grow
with the steps since an agent last reached a goal, so every agent reaches its goal
in time on a graph where every pair of adjacent cells lies on a cycle (AIJ 2022,
Thm. 2).

Two additions make its steps safe to execute on robots through the dependency graph
(:mod:`sim.traffic.dependency`): a move that would close a ring of agents, each
moving into the cell the next one vacates (which the original allows), is skipped
for the agent's next choice, since robots a cell apart cannot rotate at once; and
cells held by others (teams planned before the fleet, a team's floor while it
forms, robots that cannot move) are closed step by step, and an agent standing on
a cell that closes moves off it first.

Pure of the executor: it reads cells, goals, priorities and what is closed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from sim.traffic import pibt_kernel
from sim.traffic.graph import corner_cells

__all__ = ["TURN_PENALTY", "PibtAgent", "pibt_step", "rollout"]

TURN_PENALTY = 0.25
"""Default cost of a quarter turn, in steps: a differential-drive robot turns on the
spot before it drives off in a new direction (a half turn costs twice that). A turn
never costs as much as a wait (one step), so an agent's best move always beats
standing, which PIBT's guarantee of reaching goals rests on."""

_CYCLE = 1 << 20  # marks an agent's place in the chain being followed


@dataclass
class PibtAgent:
    """One robot as PIBT sees it: its ``cell``, the cost-to-go table of its goal
    (``dist[c]``: guided cost from cell ``c``; None: no goal, it may stand
    anywhere), ``priority`` (higher chooses first), ``base`` (what the priority
    falls back to at the goal), ``heading`` (the last move's direction index, or
    -1), and ``exit``: a cost-to-go table out of floor closed to it that it stands
    on (it follows that until it is out)."""

    cell: int
    dist: Sequence[float] | None
    priority: float = 0.0
    base: float = 0.0
    heading: int = -1
    goal: int = -1
    closed: frozenset[int] = field(default_factory=frozenset)
    exit: Sequence[float] | None = None


_DIRECTIONS = {
    (1, 0): 0,
    (1, 1): 1,
    (0, 1): 2,
    (-1, 1): 3,
    (-1, 0): 4,
    (-1, -1): 5,
    (0, -1): 6,
    (1, -1): 7,
}


def _direction(u: int, v: int, nx: int) -> int:
    """The move's direction in eighths of a turn from +x (0 +x, 2 +y, 4 -x, 6 -y,
    odd ones the diagonals); -1 for no move."""
    uy, ux = divmod(u, nx)
    vy, vx = divmod(v, nx)
    return _DIRECTIONS.get((vx - ux, vy - uy), -1)


def _turn(heading: int, direction: int) -> int:
    """Eighths of a turn between two direction indices (0 to 4)."""
    if heading < 0 or direction < 0:
        return 0
    k = (direction - heading) % 8
    return min(k, 8 - k)


# per floor graph (its adjacency's id, width): the graph and its tables
_TABLES: dict[
    tuple[int, int], tuple[object, list[list[int]], list[list[tuple[int, ...]]]]
] = {}


def _tables(
    adjacent: Sequence[Sequence[int]], nx: int
) -> tuple[list[list[int]], list[list[tuple[int, ...]]]]:
    """Per cell, each move's direction index and the corner cells a diagonal passes
    (kept for the last few floor graphs: they are the same at every step)."""
    key = (id(adjacent), nx)
    got = _TABLES.get(key)
    if got is None or got[0] is not adjacent:
        if len(_TABLES) >= 8:
            _TABLES.clear()
        dirs = [[_direction(u, v, nx) for v in vs] for u, vs in enumerate(adjacent)]
        sides = [[corner_cells(u, v, nx) for v in vs] for u, vs in enumerate(adjacent)]
        got = _TABLES[key] = (adjacent, dirs, sides)
    return got[1], got[2]


@lru_cache(maxsize=8)
def _turn_costs(turn_penalty: float) -> list[list[float]]:
    """``out[heading][direction]``: what turning from one to the other adds to a
    move; index -1 (the last) stands for no heading or no direction, which adds
    nothing."""
    out = [[0.0] * 9 for _ in range(9)]
    for h in range(8):
        for d in range(8):
            t = _turn(h, d)
            if t:
                out[h][d] = min(turn_penalty * t / 2.0, 0.9)
    return out


def pibt_step(
    adjacent: Sequence[Sequence[int]],
    move_cost: Sequence[Sequence[float]],
    nx: int,
    agents: Sequence[PibtAgent],
    closed_next: frozenset[int] | set[int] = frozenset(),
    turn_penalty: float = TURN_PENALTY,
    tie: int = 0,
) -> list[int]:
    """Every agent's cell after one step (``out[i]`` for ``agents[i]``).

    ``adjacent[u]`` lists the cells one move from ``u``, ``move_cost[u][k]`` the
    guided cost of the move to ``adjacent[u][k]``; ``closed_next`` the cells nobody
    may be on after the step (besides each agent's own ``closed``). ``tie`` varies
    the deterministic tie-break between calls.
    """
    n = len(agents)
    here = [a.cell for a in agents]
    occupied: dict[int, int] = {c: i for i, c in enumerate(here)}
    taken: dict[int, int] = {}
    brushed: set[int] = set()  # corners of this step's diagonal moves
    out = [-1] * n
    dirs, sides = _tables(adjacent, nx)
    turns = _turn_costs(turn_penalty)
    inf = math.inf
    nothing: tuple[int, ...] = ()

    def candidates(i: int) -> list[tuple[float, int, tuple[int, ...]]]:
        """The agent's moves, cheapest first: (cost, cell, corners it passes)."""
        a = agents[i]
        u = a.cell
        escaping = a.exit is not None
        dist = a.exit if escaping else a.dist
        closed = nothing if escaping else a.closed
        turn = turns[a.heading]
        salt = (i * 2654435761 + tie * 40503) & 0xFFFF
        costs, ds, side = move_cost[u], dirs[u], sides[u]
        scored: list[tuple[float, int, tuple[int, ...]]] = []
        for k, v in enumerate(adjacent[u]):
            if v in closed_next or v in closed:
                continue
            if dist is None:
                base = 0.0
            else:
                base = dist[v]
                if base == inf:
                    continue
            cost = costs[k] + base + turn[ds[k]]
            scored.append((cost + ((salt ^ (v * 40503)) & 0xFF) * 1e-6, v, side[k]))
        if u not in closed_next and not escaping:
            stay = (dist[u] if dist is not None else 0.0) + 1.0
            if dist is None:
                stay -= 0.5  # nothing to do: standing beats wandering
            scored.append((stay, u, nothing))
        scored.sort()
        return scored

    def closes_ring(i: int, j: int) -> bool:
        """Whether following the agents moving on from ``j`` (each into the next
        one's cell) leads back to ``i``."""
        for _ in range(n):
            w = out[j]
            if w < 0 or w == here[j]:
                return False
            j = occupied.get(w, -1)
            if j < 0:
                return False
            if j == i:
                return True
        return False

    def choose(i: int, parent: int) -> bool:
        u = here[i]
        closed = agents[i].closed
        for _, v, side in candidates(i):
            if v in taken or v in brushed:
                continue
            # a diagonal only past clear corners (nobody stands on, enters or
            # passes them this step, nor are they closed to it), into a free cell
            if side and (
                v in occupied
                or any(
                    c in occupied
                    or c in taken
                    or c in brushed
                    or c in closed_next
                    or c in closed
                    for c in side
                )
            ):
                continue
            j = occupied.get(v, -1)
            if j >= 0 and j != i and out[j] == u:
                continue  # no swap
            if parent >= 0 and v == here[parent]:
                continue  # no swap with the agent that pushed it
            if j >= 0 and j != i and out[j] >= 0 and closes_ring(i, j):
                continue  # robots cannot rotate: try the next cell instead
            out[i] = v
            taken[v] = i
            brushed.update(side)
            if j >= 0 and j != i and out[j] < 0 and not choose(j, i):
                out[i] = -1  # j stays on v (it took it back)
                continue
            return True
        out[i] = u
        taken[u] = i
        return False

    order = sorted(range(n), key=lambda i: -agents[i].priority)
    for i in order:
        if (here[i] in closed_next or here[i] in agents[i].closed) and out[i] < 0:
            choose(i, -1)
    for i in order:
        if out[i] < 0:
            choose(i, -1)
    _break_rings(here, out, occupied)
    return out


def _break_rings(here: list[int], out: list[int], occupied: dict[int, int]) -> None:
    """Agents moving round a ring, each into the cell the next one leaves in the
    same step, wait instead: no robot can enter a cell before its occupant has left,
    so a ring would lock the dependency graph. Nobody else moves into a ring's cells
    (each is taken by the ring member behind), so the wait is safe."""
    n = len(out)
    mark = [0] * n
    for s in range(n):
        if mark[s]:
            continue
        chain: list[int] = []
        i = s
        while i >= 0 and not mark[i]:
            mark[i] = _CYCLE
            chain.append(i)
            v = out[i]
            if v == here[i]:
                break
            i = occupied.get(v, -1)
        if i >= 0 and mark[i] == _CYCLE and out[i] != here[i]:
            ring = chain[chain.index(i) :]
            if len(ring) > 2:
                for k in ring:
                    out[k] = here[k]
        for k in chain:
            mark[k] = 1


def rollout(
    adjacent: Sequence[Sequence[int]],
    move_cost: Sequence[Sequence[float]],
    nx: int,
    agents: Sequence[PibtAgent],
    steps: int,
    closed_at: Callable[[int], frozenset[int] | set[int]] | None = None,
    turn_penalty: float = TURN_PENALTY,
    tie: int = 0,
    reference: bool = False,
) -> list[list[int]]:
    """Each agent's cells over ``steps`` PIBT steps (``paths[i][k]`` at step ``k``,
    ``paths[i][0]`` its cell now). Priorities grow by one a step away from the goal
    and fall back to ``base`` on it; ``closed_at(k)`` is what is closed at step
    ``k``. The agents are updated in place (cells, headings, priorities).

    Compiled where numba is (:mod:`sim.traffic.pibt_kernel`, the same paths);
    ``reference``: the Python steps."""
    run = None if reference or not agents else pibt_kernel.kernel()
    if run is not None:
        return _compiled_rollout(
            run, adjacent, move_cost, nx, agents, steps, closed_at, turn_penalty, tie
        )
    paths = [[a.cell] for a in agents]
    nobody: frozenset[int] = frozenset()
    for k in range(1, steps + 1):
        closed = closed_at(k) if closed_at is not None else nobody
        nxt = pibt_step(
            adjacent, move_cost, nx, agents, closed, turn_penalty, tie * 7919 + k
        )
        for i, a in enumerate(agents):
            v = nxt[i]
            if v != a.cell:
                a.heading = _direction(a.cell, v, nx)
                a.cell = v
            if a.exit is not None and v not in a.closed:
                a.exit = None
            if a.goal == v or a.dist is None:
                a.priority = a.base
            else:
                a.priority += 1.0
            paths[i].append(v)
    return paths


# per floor graph and its move costs: the flat arrays the compiled rollout reads
_FLAT: dict[tuple[int, int, int], tuple[object, object, tuple[np.ndarray, ...]]] = {}


def _flat(
    adjacent: Sequence[Sequence[int]], move_cost: Sequence[Sequence[float]], nx: int
) -> tuple[np.ndarray, ...]:
    """The graph as rows of moves: ``indptr``, each move's cell, cost, direction
    index (8: none) and the two corners a diagonal passes (-1: none)."""
    key = (id(adjacent), id(move_cost), nx)
    got = _FLAT.get(key)
    if got is None or got[0] is not adjacent or got[1] is not move_cost:
        if len(_FLAT) >= 8:
            _FLAT.clear()
        dirs, sides = _tables(adjacent, nx)
        lengths = np.array([len(vs) for vs in adjacent], np.int64)
        indptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        nbr = np.array([v for vs in adjacent for v in vs], np.int64)
        cost = np.array([c for cs in move_cost for c in cs], float)
        edir = np.array([d if d >= 0 else 8 for ds in dirs for d in ds], np.int64)
        side = np.full((len(nbr), 2), -1, np.int64)
        for e, corners in enumerate(c for cs in sides for c in cs):
            if corners:
                side[e] = corners
        got = _FLAT[key] = (adjacent, move_cost, (indptr, nbr, cost, edir, side))
    return got[2]


def _compiled_rollout(
    run: Callable[..., None],
    adjacent: Sequence[Sequence[int]],
    move_cost: Sequence[Sequence[float]],
    nx: int,
    agents: Sequence[PibtAgent],
    steps: int,
    closed_at: Callable[[int], frozenset[int] | set[int]] | None,
    turn_penalty: float,
    tie: int,
) -> list[list[int]]:
    """:func:`rollout` by the compiled kernel: the agents' tables and closed floor
    gathered into matrices (each distinct one once), the kernel run, the agents
    written back."""
    graph = _flat(adjacent, move_cost, nx)
    cells = len(adjacent)
    dists = [a.dist for a in agents]
    exits = [a.exit for a in agents]
    shared = {id(t): t for t in (*dists, *exits) if t is not None}
    row = {k: i for i, k in enumerate(shared)}  # None's id is in none of them
    tables = [np.asarray(t, dtype=float) for t in shared.values()]
    walls = [a.closed for a in agents]
    kinds = {id(c): c for c in walls if c}
    mask = {k: i for i, k in enumerate(kinds)}
    closed = list(kinds.values())
    here = np.array([a.cell for a in agents], np.int64)
    heading = np.array([a.heading for a in agents], np.int64)
    prio = np.array([a.priority for a in agents], float)
    base = np.array([a.base for a in agents], float)
    goal = np.array([a.goal for a in agents], np.int64)
    dist_row = np.array([row.get(id(t), -1) for t in dists], np.int64)
    exit_row = np.array([row.get(id(t), -1) for t in exits], np.int64)
    closed_row = np.array([mask.get(id(c), -1) for c in walls], np.int64)
    table_m = np.stack(tables) if tables else np.zeros((1, cells))
    closed_m = np.zeros((max(1, len(closed)), cells), np.bool_)
    for k, cs in enumerate(closed):
        closed_m[k, np.fromiter(cs, np.int64, len(cs))] = True
    shut = np.zeros((steps + 1, cells), np.bool_)
    if closed_at is not None:
        for k in range(1, steps + 1):
            now = closed_at(k)
            if now:
                shut[k, np.fromiter(now, np.int64, len(now))] = True
    turns = np.array(_turn_costs(turn_penalty))
    out = np.empty((len(agents), steps + 1), np.int64)
    run(
        here, heading, prio, base, goal, dist_row, exit_row, closed_row, *graph,
        turns, table_m, closed_m, shut, nx, tie, out,
    )  # fmt: skip
    for i, a in enumerate(agents):
        a.cell = int(here[i])
        a.heading = int(heading[i])
        a.priority = float(prio[i])
        if exit_row[i] < 0:
            a.exit = None
    return out.tolist()

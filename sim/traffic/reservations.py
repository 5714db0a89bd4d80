"""Who holds which cell at which time step: the shared reservation table.

A timed path ``path[k]`` is the agent's cell at step ``t0 + k``; the agent holds its
footprint (the cells within its radius) there at that step, and at the last step
for good (it parks at its goal until it is given a new path). Moving ``u -> v``
during ``t -> t + 1`` holds the footprints of both ``u`` and ``v`` at ``t``: nobody
enters a cell in the step another leaves it. So the planned order of passage at a
cell always runs forward in time, and the dependency graph built from the plan
(:mod:`sim.traffic.dependency`) has no cycle (a ring of robots each moving into the
cell the next one vacates would otherwise pass every vertex check). The directed
edge is kept too, against swaps.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sim.traffic.graph import FloorGraph, Footprint

__all__ = [
    "Conflict",
    "Hold",
    "ReservationConflict",
    "ReservationTable",
    "find_conflicts",
    "footprints",
]


@dataclass(frozen=True)
class Hold:
    """Cells an agent's body covers, other than its footprint: at its start (a
    robot between cells, or off the grid at a pickup; in place of the footprint,
    for the first step), and at its goal once it has arrived for good (with the
    footprint; ``goal`` is that cell)."""

    start: frozenset[int] = frozenset()
    goal_cells: frozenset[int] = frozenset()
    goal: int | None = None
    keep: bool = False  # keep the start cells until the first move (a team)


NO_HOLD = Hold()


def one_cell(radius: Footprint, hold: Hold) -> bool:
    """Whether an agent covers just the cell it is on at every step (a robot planned
    cell by cell): no footprint beyond it, no held start or goal cells."""
    return radius == 0 and not hold.start and not hold.goal_cells


def footprints(
    graph: FloorGraph, path: Sequence[int], radius: Footprint = 0, hold: Hold = NO_HOLD
) -> list[frozenset[int]]:
    """The cells the agent covers at each step of ``path``: its footprint about the
    cell, ``hold.start`` instead at the first step (if given: in the step that
    follows, a robot off its cell's centre drives onto it; with ``hold.keep``, until
    its first move), and ``hold.goal_cells`` too from when it reaches ``hold.goal``
    for good (at the last step, for one that starts on it)."""
    if one_cell(radius, hold):
        return [frozenset((cell,)) for cell in path]
    n = len(path)
    arrive = n - 1
    while arrive > 0 and path[arrive - 1] == path[-1]:
        arrive -= 1
    if arrive == 0:
        arrive = n - 1  # it starts on its goal: the goal's cells once it may
    first_move = next((k for k in range(1, n) if path[k] != path[0]), n)
    keep = first_move if hold.keep else 1
    at_goal = bool(hold.goal_cells) and n > 0 and path[-1] == hold.goal
    out = []
    for k, cell in enumerate(path):
        if k < keep and hold.start:
            cells = set(hold.start)
        else:
            cells = set(graph.disc(cell, radius))
        if at_goal and k >= arrive:
            cells |= hold.goal_cells
        out.append(frozenset(cells))
    return out


@dataclass(frozen=True)
class Conflict:
    """Two agents at once in one cell (``kind`` ``vertex``) or on one edge in
    opposite directions (``edge``) at step ``t``."""

    kind: str
    t: int
    cell: int
    agents: tuple[str, str]


class ReservationConflict(ValueError):
    """A reservation that would overlap another agent's."""

    def __init__(self, conflict: Conflict) -> None:
        self.conflict = conflict
        a, b = conflict.agents
        super().__init__(
            f"{a} cannot hold cell {conflict.cell} at step {conflict.t}: {b} does"
        )


class ReservationTable:
    """Cells held per step, edges crossed per step, and cells held for good."""

    def __init__(self, graph: FloorGraph, shares: dict[str, str] | None = None) -> None:
        self.graph = graph
        # agent -> the agent whose cells it may use too (a member -> its team's
        # floor); members stay apart from each other
        self.shares: dict[str, str] = dict(shares or {})
        self._cells: dict[tuple[int, int], str] = {}
        self._edges: dict[tuple[int, int, int], str] = {}
        self._parked: dict[int, tuple[str, int]] = {}
        self._latest: dict[int, dict[str, int]] = {}
        self._keys: dict[str, list[tuple[int, int]]] = {}
        self._edge_keys: dict[str, list[tuple[int, int, int]]] = {}
        self._park_keys: dict[str, list[int]] = {}

    def foreign(self, who: str | None, agent: str) -> bool:
        """Whether ``who`` holding a cell keeps ``agent`` out of it."""
        if who is None or who == agent:
            return False
        sh = self.shares
        return sh.get(agent) != who and sh.get(who) != agent

    def holder(self, cell: int, t: int) -> str | None:
        """The agent holding ``cell`` at step ``t``, if any."""
        who = self._cells.get((cell, t))
        if who is not None:
            return who
        parked = self._parked.get(cell)
        if parked is not None and parked[1] <= t:
            return parked[0]
        return None

    def free(self, cells: Iterable[int], t: int, agent: str) -> bool:
        """Whether ``agent`` may hold ``cells`` at step ``t``."""
        held, parked = self._cells, self._parked
        for c in cells:
            who = held.get((c, t))
            if who is None:
                p = parked.get(c)
                if p is None or p[1] > t:
                    continue
                who = p[0]
            if who != agent and self.foreign(who, agent):
                return False
        return True

    def free_cell(self, c: int, t: int, agent: str) -> bool:
        """:meth:`free` for one cell (the search's inner loop asks it most)."""
        who = self._cells.get((c, t))
        if who is None:
            p = self._parked.get(c)
            if p is None or p[1] > t:
                return True
            who = p[0]
        return who == agent or not self.foreign(who, agent)

    def swap(self, u: int, v: int, t: int, agent: str) -> bool:
        """Whether another agent crosses ``v -> u`` during ``t -> t + 1``."""
        return self.foreign(self._edges.get((v, u, t)), agent)

    def free_from(self, cells: Iterable[int], t: int, agent: str) -> bool:
        """Whether no other agent holds any of ``cells`` at ``t`` or later (so
        ``agent`` may park there)."""
        return self._later_holder(cells, t, agent) is None

    def free_after(self, cells: Iterable[int], agent: str) -> int | None:
        """The first step from which no other agent holds any of ``cells`` (None if
        one is parked on them for good)."""
        t = 0
        for c in cells:
            parked = self._parked.get(c)
            if parked is not None and self.foreign(parked[0], agent):
                return None
            for who, last in self._latest.get(c, {}).items():
                if self.foreign(who, agent):
                    t = max(t, last + 1)
        return t

    def _later_holder(self, cells: Iterable[int], t: int, agent: str) -> str | None:
        for c in cells:
            parked = self._parked.get(c)
            if parked is not None and self.foreign(parked[0], agent):
                return parked[0]
            for who, last in self._latest.get(c, {}).items():
                if last >= t and self.foreign(who, agent):
                    return who
        return None

    def reserve(
        self,
        agent: str,
        path: Sequence[int],
        t0: int,
        radius: Footprint = 0,
        park: bool = True,
        hold: Hold = NO_HOLD,
    ) -> None:
        """Hold ``path`` for ``agent`` from step ``t0`` (after releasing what it held
        before), its last cells for good unless ``park`` is False;
        :class:`ReservationConflict` and nothing held if any cell or edge is another
        agent's."""
        self.release(agent)
        if not path:
            return
        cover = footprints(self.graph, path, radius, hold)
        for k, cell in enumerate(path):
            t = t0 + k
            for c in _held(self.graph, cover, path, k):
                who = self.holder(c, t)
                if self.foreign(who, agent):
                    assert who is not None
                    raise ReservationConflict(Conflict("vertex", t, c, (agent, who)))
            if k and self.swap(path[k - 1], cell, t - 1, agent):
                other = self._edges[(cell, path[k - 1], t - 1)]
                raise ReservationConflict(Conflict("edge", t - 1, cell, (agent, other)))
        last_t = t0 + len(path) - 1
        later = self._later_holder(cover[-1], last_t, agent) if park else None
        if later is not None:
            raise ReservationConflict(
                Conflict("vertex", last_t, path[-1], (agent, later))
            )
        keys, edges = [], []
        for k, cell in enumerate(path):
            t = t0 + k
            for c in _held(self.graph, cover, path, k):
                self._cells[(c, t)] = agent
                keys.append((c, t))
                self._latest.setdefault(c, {})[agent] = t  # steps only grow
            if k and path[k - 1] != cell:
                key = (path[k - 1], cell, t - 1)
                self._edges[key] = agent
                edges.append(key)
        parks = list(cover[-1]) if park else []
        for c in parks:
            self._parked[c] = (agent, last_t)
        self._keys[agent], self._edge_keys[agent] = keys, edges
        self._park_keys[agent] = parks

    def release(self, agent: str) -> None:
        """Drop everything ``agent`` holds."""
        for key in self._keys.pop(agent, []):
            if self._cells.get(key) == agent:
                del self._cells[key]
            latest = self._latest.get(key[0])
            if latest is not None:
                latest.pop(agent, None)
        for edge in self._edge_keys.pop(agent, []):
            if self._edges.get(edge) == agent:
                del self._edges[edge]
        for c in self._park_keys.pop(agent, []):
            if self._parked.get(c, ("",))[0] == agent:
                del self._parked[c]


def _held(
    graph: FloorGraph, cover: list[frozenset[int]], path: Sequence[int], k: int
) -> frozenset[int]:
    """What the agent holds at step ``k``: its cover there, and where it moves next
    (nobody enters a cell in the step another leaves it), and the cells beside a
    diagonal move."""
    if k + 1 < len(path) and path[k + 1] != path[k]:
        return cover[k] | cover[k + 1] | set(graph.corners(path[k], path[k + 1]))
    return cover[k]


def find_conflicts(
    graph: FloorGraph,
    paths: dict[str, Sequence[int]],
    t0: int = 0,
    radii: dict[str, Footprint] | None = None,
) -> list[Conflict]:
    """Every vertex and edge conflict among timed ``paths`` (each agent staying at
    its last cell afterwards): an independent check of what the planner made."""
    radii = radii or {}
    horizon = max((len(p) for p in paths.values()), default=0) + 1
    out: list[Conflict] = []
    for t in range(horizon):
        seen: dict[int, str] = {}
        for agent, path in paths.items():
            cell = path[min(t, len(path) - 1)]
            for c in graph.disc(cell, radii.get(agent, 0)):
                other = seen.get(c)
                if other is not None and other != agent:
                    out.append(Conflict("vertex", t0 + t, c, (other, agent)))
                seen[c] = agent
        moves: dict[tuple[int, int], str] = {}
        for agent, path in paths.items():
            if t + 1 < len(path) and path[t] != path[t + 1]:
                moves[(path[t], path[t + 1])] = agent
        for (u, v), agent in moves.items():
            other = moves.get((v, u))
            if other is not None and other < agent:
                out.append(Conflict("edge", t0 + t, u, (other, agent)))
    return out

"""Execution that delay cannot deadlock: the Action Dependency Graph of Hönig et al.
2019 ("Persistent and Robust Execution of MAPF Schedules in Warehouses").

Each agent's timed path becomes its moves, waits dropped. For every cell the plan
gives an order of passage: the agents whose footprint covers it, one after another.
A move that brings an agent's footprint onto a cell depends on the move that took
the previous agent's footprint off it (type-2 edges; each agent's own moves are in
order, type 1). Following the graph, robots keep the planned order at every shared
cell whatever their speeds: a delayed robot only holds back those planned after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import itemgetter

from sim.traffic.graph import FloorGraph, Footprint, corner_cells
from sim.traffic.reservations import NO_HOLD, Hold, footprints, one_cell

__all__ = ["DependencyGraph", "Move"]

_WHEN = itemgetter(0, 1)  # a passage's step and kind: the order of passage


@dataclass
class Move:
    """One move of ``agent`` from cell ``src`` to ``dst``, planned to start at step
    ``t``; it may start once every move in ``after`` is done."""

    agent: str
    index: int
    src: int
    dst: int
    t: int
    after: list[tuple[str, int]] = field(default_factory=list)
    done: bool = False


class DependencyGraph:
    """The moves of every agent's plan and the order they must keep."""

    def __init__(
        self,
        graph: FloorGraph,
        paths: dict[str, Sequence[int]],
        radii: dict[str, Footprint] | None = None,
        t0: int = 0,
        holds: dict[str, Hold] | None = None,
        shares: dict[str, str] | None = None,
    ) -> None:
        radii = radii or {}
        holds = holds or {}
        shares = shares or {}
        self.moves: dict[str, list[Move]] = {}
        self._next: dict[str, int] = {}
        self.version = 0  # moves completed so far: what follows from them changes
        # agents whose moves may have become ready since :meth:`take_touched`
        self._touched: set[str] = set(paths)
        # per move: the other agents with a move that waits for it
        self._waiting: dict[tuple[str, int], set[str]] = {}
        # per cell: (step, kind, agent, move index); kind 0 = leaves, 1 = enters
        passages: dict[int, list[tuple[float, int, str, int | None]]] = {}
        for agent, path in paths.items():
            radius, hold = radii.get(agent, 0), holds.get(agent, NO_HOLD)
            if one_cell(radius, hold):
                moves = self._cell_by_cell(graph, agent, path, t0, passages)
            else:
                moves = self._by_footprint(
                    graph, agent, path, t0, radius, hold, passages
                )
            self.moves[agent] = moves
            self._next[agent] = 0
        for events in passages.values():
            events.sort(key=_WHEN)  # a cell is left before entered
            holder: tuple[str, int | None] | None = None  # who last left, by which move
            for _, kind, agent, index in events:
                if kind == 0:
                    holder = (agent, index)
                elif holder is not None and index is not None:
                    left_by, move = holder
                    same = shares.get(agent) == left_by or shares.get(left_by) == agent
                    if not same and move is not None:
                        self.moves[agent][index].after.append((left_by, move))
                    holder = None
        for moves in self.moves.values():
            for m in moves:
                for dep in m.after:
                    self._waiting.setdefault(dep, set()).add(m.agent)
            for m in moves[1:]:
                m.after.append((m.agent, m.index - 1))

    @staticmethod
    def _by_footprint(
        graph: FloorGraph,
        agent: str,
        path: Sequence[int],
        t0: int,
        radius: Footprint,
        hold: Hold,
        passages: dict[int, list[tuple[float, int, str, int | None]]],
    ) -> list[Move]:
        """The agent's moves, and its passages of every cell its footprint covers
        (kind 0 leaves, 1 enters) added to ``passages``."""
        cover = footprints(graph, path, radius, hold)
        moves: list[Move] = []
        for k in range(1, len(path)):
            if path[k] != path[k - 1]:
                m = Move(agent, len(moves), path[k - 1], path[k], t0 + k - 1)
                moves.append(m)
                for c in cover[k - 1] - cover[k]:
                    passages.setdefault(c, []).append((m.t, 0, agent, m.index))
                for c in cover[k] - cover[k - 1]:
                    passages.setdefault(c, []).append((m.t, 1, agent, m.index))
                for c in set(graph.corners(m.src, m.dst)) - cover[k - 1] - cover[k]:
                    # passed beside on a diagonal: entered and left in the move
                    passages.setdefault(c, []).append((m.t, 1, agent, m.index))
                    passages.setdefault(c, []).append((m.t + 0.5, 0, agent, m.index))
        if path:
            for c in cover[0]:
                passages.setdefault(c, []).append((t0 - 1, 1, agent, None))
        return moves

    @staticmethod
    def _cell_by_cell(
        graph: FloorGraph,
        agent: str,
        path: Sequence[int],
        t0: int,
        passages: dict[int, list[tuple[float, int, str, int | None]]],
    ) -> list[Move]:
        """:meth:`_by_footprint` for an agent that covers one cell at a time: each
        move leaves its source, enters its destination and passes its corners."""
        moves: list[Move] = []
        nx = graph.nx
        prev = path[0] if path else -1
        for k in range(1, len(path)):
            cell = path[k]
            if cell != prev:
                i = len(moves)
                t = t0 + k - 1
                moves.append(Move(agent, i, prev, cell, t))
                passages.setdefault(prev, []).append((t, 0, agent, i))
                passages.setdefault(cell, []).append((t, 1, agent, i))
                for c in corner_cells(prev, cell, nx):
                    passages.setdefault(c, []).append((t, 1, agent, i))
                    passages.setdefault(c, []).append((t + 0.5, 0, agent, i))
                prev = cell
        if path:
            passages.setdefault(path[0], []).append((t0 - 1, 1, agent, None))
        return moves

    def next_move(self, agent: str) -> Move | None:
        """The agent's next move, None once its plan is done."""
        k = self._next[agent]
        moves = self.moves[agent]
        return moves[k] if k < len(moves) else None

    def ready(self, agent: str) -> bool:
        """Whether the agent may start its next move: every move it waits for is
        done (robots planned through its cells earlier have left them)."""
        m = self.next_move(agent)
        return m is not None and all(self.moves[a][i].done for a, i in m.after)

    def complete(self, agent: str) -> Move:
        """The agent finished its next move (its footprint is on ``dst``)."""
        m = self.next_move(agent)
        if m is None:
            raise ValueError(f"{agent}: no move left to complete")
        if not self.ready(agent):
            raise ValueError(f"{agent}: move {m.index} completed before it was allowed")
        m.done = True
        self._next[agent] += 1
        self.version += 1
        self._touched.add(agent)
        self._touched.update(self._waiting.get((agent, m.index), ()))
        return m

    def take_touched(self) -> set[str]:
        """The agents whose next moves, or what they wait for, changed since the last
        call (every agent at the first): only these can have new moves ready."""
        out, self._touched = self._touched, set()
        return out

    def finished(self) -> bool:
        """Every agent's plan is done."""
        return all(self.next_move(a) is None for a in self.moves)

    def blocking(self, agent: str) -> list[str]:
        """The agents whose unfinished moves hold this agent's next move back."""
        m = self.next_move(agent)
        if m is None:
            return []
        return sorted(
            {a for a, i in m.after if a != agent and not self.moves[a][i].done}
        )

    def has_cycle(self) -> bool:
        """Whether some moves wait for each other in a ring (then a plan could lock)."""
        indegree: dict[tuple[str, int], int] = {}
        out: dict[tuple[str, int], list[tuple[str, int]]] = {}
        for moves in self.moves.values():
            for m in moves:
                key = (m.agent, m.index)
                indegree[key] = indegree.get(key, 0) + len(m.after)
                for dep in m.after:
                    out.setdefault(dep, []).append(key)
        ready = [k for k, d in indegree.items() if d == 0]
        seen = 0
        while ready:
            k = ready.pop()
            seen += 1
            for nxt in out.get(k, []):
                indegree[nxt] -= 1
                if indegree[nxt] == 0:
                    ready.append(nxt)
        return seen != len(indegree)

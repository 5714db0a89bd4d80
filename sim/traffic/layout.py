"""Where PIBT is myopic: dead ends and one-lane bridges of the cell graph.

PIBT reaches every goal on a graph where every pair of adjacent cells lies on a
cycle (Okumura et al., AIJ 2022, Thm. 2). A dead end (a cell with one neighbour) or
a cut vertex (a cell whose loss splits the floor: a one-lane bridge) breaks that,
and a robot pushed into one may freeze the agents behind it. The check finds them
once at map load, so the layout can be changed or the places moved.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim.traffic.graph import FloorGraph

__all__ = ["LayoutReport", "check_layout"]


@dataclass(frozen=True)
class LayoutReport:
    """The free cells, the dead ends (one neighbour) and the cut vertices (their
    loss disconnects the floor), both in cell order, and the floor's pieces."""

    cells: int
    dead_ends: tuple[int, ...]
    cut_vertices: tuple[int, ...]
    components: int

    @property
    def clean(self) -> bool:
        """Neither dead ends nor bridges, one connected floor."""
        return not self.dead_ends and not self.cut_vertices and self.components <= 1


def check_layout(graph: FloorGraph) -> LayoutReport:
    """Dead ends and cut vertices of ``graph``, its moves taken both ways (Tarjan's
    articulation points, iteratively, so large floors need no deep recursion)."""
    n = graph.nx * graph.ny
    adj: list[set[int]] = [set() for _ in range(n)]
    for u in range(n):
        for v in graph.neighbours(u):
            adj[u].add(v)
            adj[v].add(u)
    free = [u for u in range(n) if graph.is_free(u)]
    dead = tuple(u for u in free if len(adj[u]) == 1)
    order = [-1] * n
    low = [0] * n
    cut: set[int] = set()
    counter = 0
    components = 0
    for root in free:
        if order[root] >= 0:
            continue
        components += 1
        order[root] = low[root] = counter
        counter += 1
        children = 0
        stack: list[tuple[int, int, list[int]]] = [(root, -1, sorted(adj[root]))]
        while stack:
            u, parent, todo = stack[-1]
            if todo:
                v = todo.pop()
                if order[v] < 0:
                    order[v] = low[v] = counter
                    counter += 1
                    if u == root:
                        children += 1
                    stack.append((v, u, sorted(adj[v])))
                elif v != parent:
                    low[u] = min(low[u], order[v])
                continue
            stack.pop()
            if parent >= 0:
                low[parent] = min(low[parent], low[u])
                if parent != root and low[u] >= order[parent]:
                    cut.add(parent)
        if children > 1:
            cut.add(root)
    return LayoutReport(len(free), dead, tuple(sorted(cut)), components)

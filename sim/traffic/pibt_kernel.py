"""PIBT's rollout (:func:`sim.traffic.pibt.rollout`) compiled with numba: every step
of the whole fleet in one call, on flat arrays (the floor graph as rows of moves,
goal tables and closed floor as rows of a matrix each agent points into). At 200
robots on the generated flow site the Python rollout took 1.84 ms a step, this one
0.34 ms with its set-up (the kernel alone about 0.09 ms). The recursion of PIBT's
``choose`` runs on an explicit stack, and every choice, tie-break and ring rule is
the reference's, so the two give the same paths (tests hold them to it). Without
numba, :func:`kernel` is None and the reference runs."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from control.jit import compile_kernels

__all__ = ["kernel", "warm"]

_MOVES = 9  # at most eight neighbours and staying


def _candidates(
    u: int,
    i: int,
    salt_tie: int,
    indptr: np.ndarray,
    nbr: np.ndarray,
    cost: np.ndarray,
    edir: np.ndarray,
    turns: np.ndarray,
    heading: int,
    table: np.ndarray,
    row: int,
    shut_now: np.ndarray,
    mine: np.ndarray,
    mine_row: int,
    escaping: bool,
    cand_v: np.ndarray,
    cand_e: np.ndarray,
    cand_c: np.ndarray,
    d: int,
) -> int:
    """The agent's moves, cheapest first, into row ``d`` of the candidate arrays
    (cell, move index or -1 for staying, cost): as the reference's
    ``candidates``. Returns how many."""
    salt = (i * 2654435761 + salt_tie) & 0xFFFF
    m = 0
    for e in range(indptr[u], indptr[u + 1]):
        v = nbr[e]
        if shut_now[v]:
            continue
        if not escaping and mine_row >= 0 and mine[mine_row, v]:
            continue
        if row < 0:
            base = 0.0
        else:
            base = table[row, v]
            if base == np.inf:
                continue
        c = cost[e] + base + turns[heading, edir[e]]
        cand_c[d, m] = c + ((salt ^ (v * 40503)) & 0xFF) * 1e-6
        cand_v[d, m] = v
        cand_e[d, m] = e
        m += 1
    if not shut_now[u] and not escaping:
        stay = (table[row, u] if row >= 0 else 0.0) + 1.0
        if row < 0:
            stay -= 0.5
        cand_c[d, m] = stay
        cand_v[d, m] = u
        cand_e[d, m] = -1
        m += 1
    for a in range(1, m):  # a handful: insertion sort by (cost, cell)
        c, v, e = cand_c[d, a], cand_v[d, a], cand_e[d, a]
        b = a - 1
        while b >= 0 and (cand_c[d, b] > c or (cand_c[d, b] == c and cand_v[d, b] > v)):
            cand_c[d, b + 1] = cand_c[d, b]
            cand_v[d, b + 1] = cand_v[d, b]
            cand_e[d, b + 1] = cand_e[d, b]
            b -= 1
        cand_c[d, b + 1], cand_v[d, b + 1], cand_e[d, b + 1] = c, v, e
    return m


def _closes_ring(
    i: int, j: int, n: int, out: np.ndarray, here: np.ndarray, occupied: np.ndarray
) -> bool:
    """Whether following the agents moving on from ``j`` leads back to ``i``."""
    for _ in range(n):
        w = out[j]
        if w < 0 or w == here[j]:
            return False
        j = occupied[w]
        if j < 0:
            return False
        if j == i:
            return True
    return False


def _step(
    agents: tuple[np.ndarray, ...],
    graph: tuple[np.ndarray, ...],
    tables: np.ndarray,
    closed: np.ndarray,
    shut_now: np.ndarray,
    salt_tie: int,
    scratch: tuple[np.ndarray, ...],
) -> None:
    """One PIBT step of the fleet into ``out`` (as the reference's
    :func:`sim.traffic.pibt.pibt_step`). ``agents``: each one's cell, heading,
    priority and rows of ``tables`` (its goal's, its way out's) and ``closed``;
    ``graph``: the moves (as :func:`sim.traffic.pibt._flat`) and turn costs;
    ``scratch`` comes back cleared."""
    here, heading, prio, dist_row, exit_row, closed_row = agents
    indptr, nbr, cost, edir, side, turns = graph
    occupied, taken, brushed, out, stack, cand_v, cand_e, cand_c = scratch
    n = here.shape[0]
    for i in range(n):
        occupied[here[i]] = i
        out[i] = -1
    order = np.argsort(-prio, kind="mergesort")
    for sweep in range(2):
        for oi in range(n):
            root = order[oi]
            if out[root] >= 0:
                continue
            if sweep == 0:
                u = here[root]
                mine = closed_row[root]
                if not shut_now[u] and not (mine >= 0 and closed[mine, u]):
                    continue
            # choose(root, -1), its recursion on a stack: stack[d] = (agent,
            # parent, next candidate, how many)
            depth = 0
            stack[0, 0], stack[0, 1], stack[0, 2] = root, -1, 0
            escaping = exit_row[root] >= 0
            stack[0, 3] = _candidates(
                here[root], root, salt_tie, indptr, nbr, cost, edir, turns,
                heading[root] if heading[root] >= 0 else 8,
                tables, exit_row[root] if escaping else dist_row[root],
                shut_now, closed, closed_row[root], escaping,
                cand_v, cand_e, cand_c, 0,
            )  # fmt: skip
            depth = 1
            returning, result = False, False
            while depth > 0:
                d = depth - 1
                i, parent = stack[d, 0], stack[d, 1]
                u = here[i]
                mine = closed_row[i]
                if returning:
                    returning = False
                    if result:
                        depth -= 1
                        returning = True
                        continue
                    out[i] = -1  # the pushed one stays (it took its cell back)
                pushed = False
                found = False
                while stack[d, 2] < stack[d, 3]:
                    c = stack[d, 2]
                    stack[d, 2] += 1
                    v, e = cand_v[d, c], cand_e[d, c]
                    if taken[v] >= 0 or brushed[v]:
                        continue
                    if e >= 0 and side[e, 0] >= 0:
                        if occupied[v] >= 0:
                            continue
                        clear = True
                        for s in range(2):
                            w = side[e, s]
                            if (
                                occupied[w] >= 0
                                or taken[w] >= 0
                                or brushed[w]
                                or shut_now[w]
                                or (mine >= 0 and closed[mine, w])
                            ):
                                clear = False
                        if not clear:
                            continue
                    j = occupied[v]
                    other = j >= 0 and j != i
                    if other and out[j] == u:
                        continue  # no swap
                    if parent >= 0 and v == here[parent]:
                        continue  # no swap with the agent that pushed it
                    ring = other and out[j] >= 0
                    if ring and _closes_ring(i, j, n, out, here, occupied):
                        continue  # robots cannot rotate: try the next cell
                    out[i] = v
                    taken[v] = i
                    if e >= 0 and side[e, 0] >= 0:
                        brushed[side[e, 0]] = True
                        brushed[side[e, 1]] = True
                    if other and out[j] < 0:
                        stack[depth, 0], stack[depth, 1], stack[depth, 2] = j, i, 0
                        esc = exit_row[j] >= 0
                        stack[depth, 3] = _candidates(
                            here[j], j, salt_tie, indptr, nbr, cost, edir, turns,
                            heading[j] if heading[j] >= 0 else 8,
                            tables, exit_row[j] if esc else dist_row[j],
                            shut_now, closed, closed_row[j], esc,
                            cand_v, cand_e, cand_c, depth,
                        )  # fmt: skip
                        depth += 1
                        pushed = True
                        break
                    found = True
                    break
                if pushed:
                    continue
                if not found:
                    out[i] = u
                    taken[u] = i
                depth -= 1
                returning, result = True, found
    _break_rings(n, here, out, occupied, stack)
    for i in range(n):
        occupied[here[i]] = -1
    taken[:] = -1
    brushed[:] = False


def _break_rings(
    n: int, here: np.ndarray, out: np.ndarray, occupied: np.ndarray, mark: np.ndarray
) -> None:
    """Rings of three or more agents each moving into the next one's cell wait
    (as the reference's ``_break_rings``); ``mark``: scratch (its first columns)."""
    for s in range(n):
        mark[s, 0] = 0
    for s in range(n):
        if mark[s, 0]:
            continue
        length = 0
        i = s
        while i >= 0 and not mark[i, 0]:
            mark[i, 0] = 2
            mark[length, 1] = i
            length += 1
            v = out[i]
            if v == here[i]:
                break
            i = occupied[v]
        if i >= 0 and mark[i, 0] == 2 and out[i] != here[i]:
            start = 0
            while mark[start, 1] != i:
                start += 1
            if length - start > 2:
                for k in range(start, length):
                    a = mark[k, 1]
                    out[a] = here[a]
        for k in range(length):
            mark[mark[k, 1], 0] = 1


def _rollout(
    here: np.ndarray,
    heading: np.ndarray,
    prio: np.ndarray,
    base: np.ndarray,
    goal: np.ndarray,
    dist_row: np.ndarray,
    exit_row: np.ndarray,
    closed_row: np.ndarray,
    indptr: np.ndarray,
    nbr: np.ndarray,
    cost: np.ndarray,
    edir: np.ndarray,
    side: np.ndarray,
    turns: np.ndarray,
    tables: np.ndarray,
    closed: np.ndarray,
    shut: np.ndarray,
    nx: int,
    tie: int,
    paths: np.ndarray,
) -> None:
    """``paths[i, k]``: agent ``i``'s cell at step ``k`` of ``paths.shape[1] - 1``
    steps (as the reference's :func:`sim.traffic.pibt.rollout`); ``shut[k]`` the
    floor closed at step ``k``. The agent arrays end as the agents stand after."""
    n = here.shape[0]
    cells = indptr.shape[0] - 1
    occupied = np.full(cells, -1, np.int64)
    taken = np.full(cells, -1, np.int64)
    brushed = np.zeros(cells, np.bool_)
    out = np.empty(n, np.int64)
    stack = np.zeros((n + 1, 4), np.int64)
    cand_v = np.empty((n + 1, _MOVES), np.int64)
    cand_e = np.empty((n + 1, _MOVES), np.int64)
    cand_c = np.empty((n + 1, _MOVES))
    agents = (here, heading, prio, dist_row, exit_row, closed_row)
    graph = (indptr, nbr, cost, edir, side, turns)
    scratch = (occupied, taken, brushed, out, stack, cand_v, cand_e, cand_c)
    for i in range(n):
        paths[i, 0] = here[i]
    for k in range(1, paths.shape[1]):
        salt_tie = ((tie * 7919 + k) * 40503) & 0xFFFF
        _step(agents, graph, tables, closed, shut[k], salt_tie, scratch)
        for i in range(n):
            v = out[i]
            u = here[i]
            if v != u:
                uy, ux = u // nx, u % nx
                vy, vx = v // nx, v % nx
                heading[i] = _direction(vx - ux, vy - uy)
                here[i] = v
            mine = closed_row[i]
            if exit_row[i] >= 0 and not (mine >= 0 and closed[mine, v]):
                exit_row[i] = -1
            if goal[i] == v or dist_row[i] < 0:
                prio[i] = base[i]
            else:
                prio[i] += 1.0
            paths[i, k] = v


def _direction(dx: int, dy: int) -> int:
    """The reference's direction index of a move by ``(dx, dy)`` cells."""
    if dx == 1:
        return 0 if dy == 0 else (1 if dy == 1 else 7)
    if dx == 0:
        return 2 if dy == 1 else (6 if dy == -1 else -1)
    if dx == -1:
        return 4 if dy == 0 else (3 if dy == 1 else 5)
    return -1


_compiled: tuple[Callable[..., None], ...] | None = None
_loaded = False


def kernel() -> Callable[..., None] | None:
    """The compiled :func:`_rollout`, or None (the Python rollout runs)."""
    global _compiled, _loaded
    if not _loaded:
        _loaded = True
        _compiled = compile_kernels(
            globals(),
            ("_direction", "_candidates", "_closes_ring", "_break_rings", "_step"),
            ("_rollout",),
            _trial,
            "the compiled PIBT rollout is off, the Python one runs",
        )
    return None if _compiled is None else _compiled[0]


def warm() -> None:
    """Compile (or load) the rollout now, not in a plan."""
    kernel()


def _trial(rollout: Callable[..., None]) -> None:
    """One agent on two cells, one step."""
    one = np.zeros(1, np.int64)
    rollout(
        one.copy(), np.full(1, -1, np.int64), np.zeros(1), np.zeros(1),
        np.ones(1, np.int64), one.copy(), np.full(1, -1, np.int64),
        np.full(1, -1, np.int64), np.array([0, 1, 2], np.int64),
        np.array([1, 0], np.int64), np.ones(2), np.array([0, 4], np.int64),
        np.full((2, 2), -1, np.int64), np.zeros((9, 9)), np.zeros((1, 2)),
        np.zeros((1, 2), np.bool_), np.zeros((2, 2), np.bool_), 2, 0,
        np.zeros((1, 2), np.int64),
    )  # fmt: skip

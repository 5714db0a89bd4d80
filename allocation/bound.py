"""Lower bounds on a plan's objectives, so a plan can say how far from optimal it is.

``travel``: with capacity one, a plan is an open multi-depot asymmetric TSP over task
nodes: each task is reached from one predecessor, a robot or another task. Giving
every task its own distinct predecessor at least cost (one linear assignment) relaxes
away only the ban on subtours, so it bounds the optimum from below; on warehouse
instances the optimum sits within a fraction of a percent of it. A team task needs
L_j predecessors. It cannot start before its L_j-th robot could first get there
(:func:`earliest_starts`), so a robot that goes to it straight from where it stands
waits at least until then: that wait is in the bound too.

``completion``: each member of task j is taken up by it for at least p_j, the
shortest leg into its pickup plus the carry, ending when j ends; no robot starts
before the first is free, and the fleet does at most n robot-seconds of such work a
second. Relaxed to one machine n times as fast, the parallel inequalities
(sum over a set S of L_j p_j M_j >= (sum over S of L_j p_j)^2 / 2n, M_j the mean busy
time) are minimised by Smith's order, most weight per robot-second first (Queyranne's
polymatroid bound); the bound is the larger of that and each task's earliest start
plus its carry. ``makespan``: the latest such earliest end, and the robots' time
together (at least the travel bound) shared by n.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from allocation.cost import Problem
from allocation.problem import LATENESS_TIE, Objective

__all__ = ["assignment_bound", "earliest_starts", "lower_bound"]

_RELAX_PASSES = 4  # passes through the task graph before giving up on a tighter bound


def earliest_starts(problem: Problem) -> np.ndarray:
    """Per task, the earliest time it could start (s): the L_j-th earliest arrival of
    any robot at its pickup, by any chain of tasks before it. ``(m,)``.

    Direct trips are the earliest where travel times obey the triangle inequality (as
    shortest paths do); the chains are checked so that the bound holds without it.
    """
    costs = problem.costs
    m, n = len(problem.tasks), len(problem.robots)
    if m == 0:
        return np.zeros(0)
    arrive = problem.available[:, None] + costs.start  # (n, m)
    chained = costs.carry[:, None] + costs.trans  # pickup i -> pickup j, via drop i
    for _ in range(_RELAX_PASSES):
        via = np.stack([np.min(a[:, None] + chained, axis=0) for a in arrive])
        if not (via < arrive - 1e-9).any():
            break
        arrive = np.minimum(arrive, via)
    else:  # the chains still shorten: fall back to bounds that need no arrivals
        return np.full(m, -np.inf)
    req = np.minimum(problem.required, n)
    ordered = np.sort(arrive, axis=0)
    return ordered[req - 1, np.arange(m)]


def assignment_bound(problem: Problem, starts: np.ndarray | None = None) -> float:
    """Lower bound (s) on the ``travel`` objective: carries plus the assignment of arcs.

    Rows are tasks, columns their possible predecessors: the other tasks' dropoffs, then
    the robots' positions. A team task needs L_j predecessors and is counted L_j times;
    a robot column costs at least the wait for the team's earliest start (``starts``,
    default :func:`earliest_starts`).
    """
    costs = problem.costs
    req = problem.required
    m = len(problem.tasks)
    if m == 0:
        return 0.0
    if starts is None:
        starts = earliest_starts(problem) if (req > 1).any() else None
    rows = np.repeat(np.arange(m), req)
    big = 1e12
    into_task = costs.trans.T.copy()  # into_task[j, i]: from dropoff i to pickup j
    np.fill_diagonal(into_task, big)
    # a team task can be preceded by the same task only across different copies; forbid
    cols_task = np.repeat(into_task, req, axis=1)[rows]
    from_robot = costs.start.T  # (m, n)
    if starts is not None:
        wait = starts[:, None] - problem.available[None, :]
        from_robot = np.maximum(from_robot, wait)
    cols_robot = from_robot[rows]
    matrix = np.hstack([cols_task, cols_robot])
    r, c = linear_sum_assignment(matrix)
    return float(costs.carry @ req + matrix[r, c].sum())


def lower_bound(problem: Problem, objective: Objective | str) -> float:
    """Lower bound (s) on ``objective`` over every plan of ``problem``."""
    objective = Objective(objective)
    if not problem.tasks:
        return 0.0
    if objective is Objective.TRAVEL:
        return assignment_bound(problem)
    starts = earliest_starts(problem)
    # without the arrivals (travel times that break the triangle inequality badly), no
    # task starts before the first robot is free
    earliest = np.where(np.isfinite(starts), starts, problem.available.min())
    finish = earliest + problem.costs.carry
    if objective is Objective.MAKESPAN:
        together = assignment_bound(problem, starts) / len(problem.robots)
        return float(max(finish.max(), problem.available.min() + together))
    completion = max(float(problem.weights @ finish), _smith_bound(problem))
    if objective is Objective.COMPLETION:
        return completion
    late = np.maximum(finish - problem.deadlines, 0.0)
    return float(problem.weights @ late + LATENESS_TIE * completion)


def _smith_bound(problem: Problem) -> float:
    """The parallel-inequality bound on weighted completion (module doc)."""
    costs = problem.costs
    m = len(problem.tasks)
    into = costs.trans + np.diag(np.full(m, np.inf))  # no task follows itself
    shortest_in = np.minimum(into.min(axis=0), costs.start.min(axis=0))
    busy = costs.carry + shortest_in  # p_j
    work = problem.required * busy  # robot-seconds, L_j p_j
    w = problem.weights
    order = np.argsort(-(w / np.maximum(work, 1e-12)), kind="stable")
    n = len(problem.robots)
    done = np.cumsum(work[order])
    mean_busy = problem.available.min() + (done - work[order] / 2) / n
    return float(w[order] @ (mean_busy + busy[order] / 2))

"""A lower bound on the ``travel`` objective for single-robot tasks.

With capacity one, a plan is an open multi-depot asymmetric TSP over task nodes: each
task is reached from one predecessor, a robot or another task. Giving every task its own
distinct predecessor at least cost (one linear assignment) relaxes away only the ban on
subtours, so it bounds the optimum from below; on warehouse instances the optimum sits
within a fraction of a percent of it. For team tasks it ignores waiting.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from allocation.cost import Problem

__all__ = ["assignment_bound"]


def assignment_bound(problem: Problem) -> float:
    """Lower bound (s) on the ``travel`` objective: carries plus the assignment of arcs.

    Rows are tasks, columns their possible predecessors: the other tasks' dropoffs, then
    the robots' positions. A team task needs L_j predecessors and is counted L_j times.
    """
    costs = problem.costs
    req = problem.required
    m = len(problem.tasks)
    if m == 0:
        return 0.0
    rows = np.repeat(np.arange(m), req)
    big = 1e12
    into_task = costs.trans.T.copy()  # into_task[j, i]: from dropoff i to pickup j
    np.fill_diagonal(into_task, big)
    # a team task can be preceded by the same task only across different copies; forbid
    cols_task = np.repeat(into_task, req, axis=1)[rows]
    cols_robot = costs.start.T[rows]
    matrix = np.hstack([cols_task, cols_robot])
    r, c = linear_sum_assignment(matrix)
    return float(costs.carry @ req + matrix[r, c].sum())

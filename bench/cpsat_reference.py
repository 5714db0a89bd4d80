"""An exact synchronised model of the allocation problem in OR-Tools CP-SAT, as a
reference for benchmarks (thesis §3.2, Eqs. 3.1-3.4 with the team start rule).

One multiple-circuit over a depot, a node per robot and L_j copies of each task j:
every route runs depot -> a robot -> its tasks -> depot, each copy is on exactly one
route, and all copies of a task share one start time, at or after every member's
arrival, so waiting for team-mates is priced exactly. (Two copies on one route would
need the task to start twice at the same time, so a team's members are distinct.)
Times are integers in ``1 / scale`` seconds; the plan found is re-timed by
:class:`~allocation.schedule.Schedule` so that its objective compares with any other
plan's. A route's travel bounds its time from below, a redundant row that gives the
LP relaxation the routing bound.

``ortools`` is a bench extra (``pip install '.[bench]'``), never a runtime dependency
of the dispatcher: this module imports it only when called.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass

from allocation.cost import Problem
from allocation.errors import InvalidInput
from allocation.problem import Objective, Objectives
from allocation.schedule import Schedule

__all__ = ["ReferenceResult", "cpsat_reference"]


@dataclass(frozen=True)
class ReferenceResult:
    """The reference plan (task-index queues; None if none was found in time), its
    objectives as :class:`Schedule` times it, the solver's status, its lower bound on
    the objective (s, to the time resolution), and the seconds it took."""

    queues: list[list[int]] | None
    objectives: Objectives | None
    status: str
    bound: float
    compute_s: float

    @property
    def optimal(self) -> bool:
        """Whether CP-SAT proved the plan optimal (to its time resolution)."""
        return self.status == "OPTIMAL"


def cpsat_reference(
    problem: Problem,
    objective: Objective | str = Objective.TRAVEL,
    time_limit_s: float = 10.0,
    scale: float = 100.0,
    workers: int | None = None,
    seed: int = 0,
    hint: Sequence[Sequence[int]] | None = None,
) -> ReferenceResult:
    """Solve ``problem`` under ``objective`` (travel, completion or makespan) with
    CP-SAT for at most ``time_limit_s`` seconds on ``workers`` threads (default: the
    cores, at most 8), from ``hint`` queues if given.

    Without a plan in time the result has ``queues`` and ``objectives`` None. Raises
    :class:`InvalidInput` for an energy budget or the lateness objective, which the
    model leaves out.
    """
    try:
        from ortools.sat.python import cp_model
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the CP-SAT reference needs ortools: pip install '.[bench]'"
        ) from exc
    objective = Objective(objective)
    if objective is Objective.LATENESS:
        raise InvalidInput("objective: the reference model has no deadlines")
    if problem.energy is not None:
        raise InvalidInput("problem.energy: the reference model has no batteries")
    t0 = time.perf_counter()
    m, n = len(problem.tasks), len(problem.robots)
    costs = problem.costs
    req = problem.required.tolist()

    def ticks(seconds: float) -> int:
        return round(seconds * scale)

    carry = [ticks(c) for c in costs.carry]
    trans = [[ticks(c) for c in row] for row in costs.trans]
    start = [[ticks(c) for c in row] for row in costs.start]
    avail = [ticks(a) for a in problem.available]
    horizon = max(avail, default=0) + sum(carry) * max(req, default=1)
    horizon += sum(max(row, default=0) for row in trans) * max(req, default=1)
    horizon += max((max(row, default=0) for row in start), default=0) + 1

    model = cp_model.CpModel()
    begin = [model.new_int_var(0, horizon, f"s{j}") for j in range(m)]
    # nodes: 0 the depot, 1 + r robot r, then one per copy of each task
    copies = [(j, c) for j in range(m) for c in range(req[j])]
    node = {jc: n + 1 + i for i, jc in enumerate(copies)}
    arcs: dict[tuple[int, int], cp_model.IntVar] = {}
    travel_terms = []  # (arc literal, its travel)
    for r in range(n):
        arcs[0, r + 1] = model.new_bool_var(f"go{r}")
        arcs[r + 1, 0] = model.new_bool_var(f"idle{r}")
        for (j, c), k in node.items():
            x = arcs[r + 1, k] = model.new_bool_var(f"first{r}_{j}_{c}")
            model.add(begin[j] >= avail[r] + start[r][j]).only_enforce_if(x)
            travel_terms.append((x, start[r][j]))
    ends = []
    for (j, c), k in node.items():
        last = arcs[k, 0] = model.new_bool_var(f"last{j}_{c}")
        e = model.new_int_var(0, horizon, f"end{j}_{c}")
        model.add(e >= begin[j] + carry[j]).only_enforce_if(last)
        model.add(e == 0).only_enforce_if(~last)
        ends.append(e)
        for (i, d), k2 in node.items():
            if i != j:
                x = arcs[k, k2] = model.new_bool_var(f"x{j}_{c}_{i}_{d}")
                model.add(
                    begin[i] >= begin[j] + carry[j] + trans[j][i]
                ).only_enforce_if(x)
                travel_terms.append((x, trans[j][i]))
    model.add_multiple_circuit([(a, b, lit) for (a, b), lit in arcs.items()])
    # travel: each used robot's route from when it is free to its last drop
    travel = sum(ends) - sum(avail[r] * ~arcs[r + 1, 0] for r in range(n))
    model.add(
        travel
        >= sum(c * x for x, c in travel_terms)
        + sum(carry[j] * req[j] for j in range(m))
    )
    if objective is Objective.TRAVEL:
        model.minimize(travel)
    elif objective is Objective.COMPLETION:
        w = [ticks(x) for x in problem.weights]
        model.minimize(sum(w[j] * (begin[j] + carry[j]) for j in range(m)))
    else:
        span = model.new_int_var(0, horizon, "makespan")
        for e in ends:
            model.add(span >= e)
        model.minimize(span)
    if hint is not None:
        taken: dict[int, int] = {}
        on: set[tuple[int, int]] = set()
        for r, q in enumerate(hint):
            route = [0, r + 1]
            for j in q:
                route.append(node[j, taken.get(j, 0)])
                taken[j] = taken.get(j, 0) + 1
            on.update(itertools.pairwise([*route, 0]))
        for key, lit in arcs.items():
            model.add_hint(lit, key in on)
    solver = cp_model.CpSolver()
    solver.parameters.max_time_in_seconds = time_limit_s
    solver.parameters.num_workers = workers or min(8, os.cpu_count() or 1)
    solver.parameters.random_seed = seed
    solver.parameters.log_search_progress = bool(os.environ.get("CPSAT_LOG"))
    status = solver.solve(model)
    unit = scale * (scale if objective is Objective.COMPLETION else 1.0)
    bound = solver.best_objective_bound / unit
    if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        return ReferenceResult(
            None,
            None,
            solver.status_name(status),
            bound if math.isfinite(bound) else 0.0,
            time.perf_counter() - t0,
        )
    after = {a: b for (a, b), lit in arcs.items() if a and solver.value(lit)}
    task_of = {k: j for (j, _), k in node.items()}
    queues = []
    for r in range(n):
        q, u = [], after[r + 1]
        while u:
            q.append(task_of[u])
            u = after[u]
        queues.append(q)
    sched = Schedule(problem, queues)
    return ReferenceResult(
        queues,
        sched.objectives,
        solver.status_name(status),
        bound if math.isfinite(bound) else 0.0,
        time.perf_counter() - t0,
    )

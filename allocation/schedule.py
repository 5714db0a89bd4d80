"""Plan timelines and objectives (thesis §3.3.1, Eq. 3.4).

A robot serves its queue in order: it travels to the pickup, waits until every member of
a team task has arrived (the last arrival sets the start, and waiting counts), carries
the load to the dropoff, and moves on. Times are seconds from the plan's origin.

:class:`Schedule` evaluates a plan once in full, then evaluates changes to a few queues
incrementally: only the changed queues and the queues coupled to them through team
tasks are recomputed (with single-robot tasks only, just the changed queues).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from allocation.cost import Problem
from allocation.errors import InvalidPlan
from allocation.problem import Objective, Objectives, Plan

__all__ = ["Schedule", "evaluate", "queues_of"]

_INF = math.inf
_BIG = 1 << 62


class Schedule:
    """The timeline of one plan: start and finish of every task, end of every queue.

    ``queues[r]`` lists task indices (into ``problem.tasks``) in robot r's order.
    Raises :class:`InvalidPlan` if a task is not held by exactly ``robots_required``
    distinct robots (or, with ``partial``, by none), or if team tasks are ordered so
    that members wait on each other forever.
    """

    def __init__(
        self, problem: Problem, queues: Sequence[Sequence[int]], partial: bool = False
    ) -> None:
        self.problem = problem
        self.m = len(problem.tasks)
        self.n = len(problem.robots)
        if len(queues) != self.n:
            raise InvalidPlan(f"plan has {len(queues)} queues for {self.n} robots")
        costs = problem.costs
        self._fn: list[list[float]] = costs.from_node_rows
        self._carry: list[float] = costs.carry.tolist()
        self._req: list[int] = problem.required.tolist()
        self._w: list[float] = problem.weights.tolist()
        self._avail: list[float] = problem.available.tolist()
        self.queues: list[list[int]] = [list(q) for q in queues]
        self.members: list[list[int]] = [[] for _ in range(self.m)]
        for r, q in enumerate(self.queues):
            for t in q:
                if not 0 <= t < self.m:
                    raise InvalidPlan(
                        f"robot {problem.robots[r].id}: unknown task index {t}"
                    )
                self.members[t].append(r)
        for t, mem in enumerate(self.members):
            task = problem.tasks[t]
            if partial and not mem:
                continue
            if len(mem) != task.robots_required or len(set(mem)) != len(mem):
                raise InvalidPlan(
                    f"task {task.id!r} is held by {len(mem)} queue entries, "
                    f"needs {task.robots_required} distinct robots"
                )
        self.start: list[float] = [0.0] * self.m
        self.finish: list[float] = [0.0] * self.m
        self.end: list[float] = list(self._avail)
        self._pos: list[dict[int, int]] = [
            {t: k for k, t in enumerate(q)} for q in self.queues
        ]
        run = self._run(dict.fromkeys(range(self.n), 0), self.queues.__getitem__)
        if run is None:
            raise InvalidPlan(
                "team tasks are ordered so that their members wait forever"
            )
        start, finish, ends = run
        for t, s in start.items():
            self.start[t] = s
            self.finish[t] = finish[t]
        for r, e in ends.items():
            self.end[r] = e
        self.travel = sum(self.end[r] - self._avail[r] for r in range(self.n))
        self.completion = sum(self._w[t] * self.finish[t] for t in range(self.m))

    # -- evaluation --------------------------------------------------------------

    def _run(
        self, starts: Mapping[int, int], queue_of: Callable[[int], list[int]]
    ) -> tuple[dict[int, float], dict[int, float], dict[int, float]] | None:
        """Timeline of each robot r in ``starts`` from queue position ``starts[r]`` on.

        Earlier positions keep their stored times. Every member of a team task met on
        the way must be in ``starts`` at or before that task. None on deadlock.
        """
        fn, carry, req, avail = self._fn, self._carry, self._req, self._avail
        m, finish_old = self.m, self.finish
        start: dict[int, float] = {}
        finish: dict[int, float] = {}
        ends: dict[int, float] = {}
        t_free: dict[int, float] = {}
        loc: dict[int, int] = {}
        pos: dict[int, int] = {}
        waiting: dict[int, list[int]] = {}
        latest: dict[int, float] = {}
        stack = list(starts)
        for r in stack:
            k = starts[r]
            pos[r] = k
            if k == 0:
                t_free[r], loc[r] = avail[r], m + r
            else:
                prev = queue_of(r)[k - 1]
                t_free[r], loc[r] = finish_old[prev], prev
        while stack:
            r = stack.pop()
            q = queue_of(r)
            k = pos[r]
            tf = t_free[r]
            u = loc[r]
            nq = len(q)
            while k < nq and req[q[k]] == 1:
                t = q[k]
                a = tf + fn[u][t]
                start[t] = a
                tf = a + carry[t]
                finish[t] = tf
                u = t
                k += 1
            if k == nq:
                ends[r] = tf
                continue
            t = q[k]
            a = tf + fn[u][t]
            t_free[r], loc[r], pos[r] = tf, u, k
            group = waiting.setdefault(t, [])
            group.append(r)
            if a > latest.get(t, -_INF):
                latest[t] = a
            if len(group) == req[t]:
                s = latest[t]
                f = s + carry[t]
                start[t] = s
                finish[t] = f
                for g in group:
                    t_free[g] = f
                    loc[g] = t
                    pos[g] += 1
                    stack.append(g)
                del waiting[t]
        if len(ends) != len(starts):
            return None
        return start, finish, ends

    def _affected(self, changes: Mapping[int, list[int]]) -> dict[int, int]:
        """For each robot a change can reach, the first queue position it can reach.

        A changed queue is affected from its first differing entry; a team task at or
        after an affected position affects each of its members from that task on.
        """
        queues = self.queues
        first: dict[int, int] = {}
        for r, new in changes.items():
            old = queues[r]
            k, top = 0, min(len(old), len(new))
            while k < top and old[k] == new[k]:
                k += 1
            first[r] = k
        req = self._req
        if not any(req[t] > 1 for r, new in changes.items() for t in new[first[r] :]):
            return first  # no team task downstream of any change: nothing else moves
        holders: dict[int, list[int]] = {}
        for r, new in changes.items():
            for t in new:
                if self._req[t] > 1:
                    holders.setdefault(t, []).append(r)
        todo = list(first)
        while todo:
            r = todo.pop()
            q = changes[r] if r in changes else queues[r]
            for k in range(first[r], len(q)):
                t = q[k]
                if self._req[t] == 1:
                    continue
                mem = [g for g in self.members[t] if g not in changes]
                mem.extend(holders.get(t, ()))
                for g in mem:
                    if g == r:
                        continue
                    gq = changes[g] if g in changes else queues[g]
                    kg = gq.index(t) if g in changes else self._pos[g][t]
                    if kg < first.get(g, _BIG):
                        first[g] = kg
                        todo.append(g)
        return first

    def _evaluate(
        self, changes: Mapping[int, list[int]]
    ) -> (
        tuple[
            dict[int, int],
            tuple[dict[int, float], dict[int, float], dict[int, float]],
            Objectives,
        ]
        | None
    ):
        firsts = self._affected(changes)

        def queue_of(r: int) -> list[int]:
            return changes[r] if r in changes else self.queues[r]

        run = self._run(firsts, queue_of)
        if run is None:
            return None
        _, finish, ends = run
        w, finish_old, end_old = self._w, self.finish, self.end
        travel = self.travel
        completion = self.completion
        for r, k in firsts.items():
            travel += ends[r] - end_old[r]
            for t in self.queues[r][k:]:
                completion -= w[t] * finish_old[t] / self._req[t]
        for t, f in finish.items():
            completion += w[t] * f
        mk = max(finish.values(), default=0.0)
        for r in range(self.n):
            if r not in firsts and self.queues[r]:
                mk = max(mk, end_old[r])
        for r in firsts:
            if queue_of(r):
                mk = max(mk, ends[r])
        return firsts, run, Objectives(travel, completion, max(mk, 0.0))

    def evaluate(self, changes: Mapping[int, list[int]]) -> Objectives | None:
        """Objectives if the queues in ``changes`` were replaced; None if it deadlocks.

        The plan itself is unchanged; only the queue suffixes the change can reach
        are recomputed.
        """
        out = self._evaluate(changes)
        return None if out is None else out[2]

    def affected(self, changes: Mapping[int, list[int]]) -> list[int]:
        """The robots whose timelines ``changes`` would recompute."""
        return sorted(self._affected(changes))

    def apply(self, changes: Mapping[int, list[int]]) -> Objectives:
        """Replace the queues in ``changes``; :class:`InvalidPlan` on deadlock."""
        out = self._evaluate(changes)
        if out is None:
            raise InvalidPlan(
                "the change orders team tasks so that members wait forever"
            )
        firsts, (start, finish, ends), objectives = out
        for r, q in changes.items():
            for t in self.queues[r]:
                self.members[t].remove(r)
            self.queues[r] = list(q)
            for t in q:
                self.members[t].append(r)
            self._pos[r] = {t: k for k, t in enumerate(q)}
        for r in firsts:
            self.end[r] = ends[r]
        for t, s in start.items():
            self.start[t] = s
            self.finish[t] = finish[t]
        self.travel = objectives.travel_s
        self.completion = objectives.completion_s
        return objectives

    # -- results -----------------------------------------------------------------

    @property
    def makespan(self) -> float:
        """When the last task ends (0 for an empty plan)."""
        return max((self.end[r] for r in range(self.n) if self.queues[r]), default=0.0)

    @property
    def objectives(self) -> Objectives:
        """All three objectives of the current plan."""
        return Objectives(self.travel, self.completion, self.makespan)

    def value(self, objective: Objective) -> float:
        """The current value of ``objective``."""
        return self.objectives.of(objective)

    def waiting(self) -> float:
        """Total time robots spend at pickups waiting for team-mates, in seconds."""
        fn, total = self._fn, 0.0
        for r, q in enumerate(self.queues):
            tf, u = self._avail[r], self.m + r
            for t in q:
                total += self.start[t] - (tf + fn[u][t])
                tf, u = self.finish[t], t
        return total

    def plan(self) -> Plan:
        """The queues as a :class:`Plan` of ids."""
        tasks, robots = self.problem.tasks, self.problem.robots
        return Plan(
            {
                robots[r].id: tuple(tasks[t].id for t in q)
                for r, q in enumerate(self.queues)
            }
        )

    def member_matrix(self) -> np.ndarray:
        """Boolean ``(m, n)``: whether robot r holds task t."""
        out = np.zeros((self.m, self.n), dtype=bool)
        for t, mem in enumerate(self.members):
            out[t, mem] = True
        return out


def queues_of(problem: Problem, plan: Plan) -> list[list[int]]:
    """Task-index queues of ``plan``; :class:`InvalidPlan` for unknown ids."""
    t_index = {t.id: j for j, t in enumerate(problem.tasks)}
    r_ids = {r.id for r in problem.robots}
    for rid in plan.queues:
        if rid not in r_ids:
            raise InvalidPlan(f"plan names unknown robot {rid!r}")
    out = []
    for r in problem.robots:
        q = []
        for tid in plan.queue(r.id):
            if tid not in t_index:
                raise InvalidPlan(f"robot {r.id!r}: unknown task {tid!r}")
            q.append(t_index[tid])
        out.append(q)
    return out


def evaluate(problem: Problem, plan: Plan) -> Objectives:
    """All three objectives of ``plan`` over ``problem``."""
    return Schedule(problem, queues_of(problem, plan)).objectives

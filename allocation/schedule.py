"""Plan timelines and objectives (thesis §3.3.1, Eq. 3.4).

A robot serves its queue in order: it travels to the pickup, waits until every member of
a team task has arrived (the last arrival sets the start, and waiting counts), carries
the load to the dropoff, and moves on. Times are seconds from the plan's origin.

:class:`Schedule` evaluates a plan once in full, then evaluates changes to a few queues
incrementally: a changed queue is recomputed from its first changed entry, and a team
task's other members only when that task's start actually moves.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from allocation.cost import Problem
from allocation.errors import InvalidPlan
from allocation.problem import Objective, Objectives, Plan

__all__ = ["Schedule", "evaluate", "queues_of"]

_INF = math.inf


class _Run(NamedTuple):
    """What one recomputation produced: new start/finish times and queue ends."""

    start: dict[int, float]
    finish: dict[int, float]
    ends: dict[int, float]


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
        self._dl: list[float] = problem.deadlines.tolist()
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
            if len(mem) > 1 and any(problem.solo[r] for r in mem):
                raise InvalidPlan(
                    f"task {task.id!r}: a robot that works alone holds a team task"
                )
        self.start: list[float] = [0.0] * self.m
        self.finish: list[float] = [0.0] * self.m
        self.end: list[float] = list(self._avail)
        self._pos: list[dict[int, int]] = [
            {t: k for k, t in enumerate(q)} for q in self.queues
        ]
        # an empty queue ends where its robot is free: only the others are run
        busy = [r for r, q in enumerate(self.queues) if q]
        run = self._run(dict.fromkeys(busy, 0), {})
        if not isinstance(run, _Run):
            raise InvalidPlan(
                "team tasks are ordered so that their members wait forever"
            )
        for t, s in run.start.items():
            self.start[t] = s
            self.finish[t] = run.finish[t]
        for r, e in run.ends.items():
            self.end[r] = e
        self.travel = sum(self.end[r] - self._avail[r] for r in range(self.n))
        self.completion = sum(self._w[t] * self.finish[t] for t in range(self.m))
        self.lateness = sum(self._late(t, self.finish[t]) for t in range(self.m))
        self.energy_wh: list[float] = (
            [0.0] * self.n
            if problem.energy is None
            else [self._energy(r, q, self.end[r]) for r, q in enumerate(self.queues)]
        )

    def _late(self, t: int, finish: float) -> float:
        """Weighted tardiness of task ``t`` if it ends at ``finish``."""
        over = finish - self._dl[t]
        return self._w[t] * over if over > 0 else 0.0

    def _energy(self, r: int, queue: Sequence[int], end: float) -> float:
        """Energy (Wh) robot ``r`` spends on ``queue`` ending at ``end``, then
        driving to a charger; 0 without an energy budget."""
        energy = self.problem.energy
        if energy is None or not queue:
            return 0.0
        fn, m = self._fn, self.m
        legs = [fn[m + r][queue[0]]]
        legs.extend(fn[a][b] for a, b in itertools.pairwise(queue))
        return energy.queue_wh(
            r, queue, end, self._avail[r], legs, self._carry, self._req
        )

    def feasible(self, r: int) -> bool:
        """Whether robot ``r``'s queue fits in its energy budget (always without
        one)."""
        energy = self.problem.energy
        return energy is None or self.energy_wh[r] <= energy.budget_wh[r] + 1e-9

    # -- evaluation --------------------------------------------------------------

    def _run(
        self, starts: Mapping[int, int], changes: Mapping[int, list[int]]
    ) -> _Run | dict[int, int] | None:
        """Recompute timelines from ``starts`` (robot -> first queue position) on.

        Positions before a start keep their stored times. At a team task, members that
        are not being recomputed there arrive when the stored timeline says; only if
        the task's start moves are they recomputed from it on (the change propagates
        no further than it reaches). If a stored arrival was read that a later
        propagation invalidates, returns a larger start set to run again; None on
        deadlock.
        """
        fn, carry, req, avail = self._fn, self._carry, self._req, self._avail
        m, stored_finish, stored_start = self.m, self.finish, self.start
        queues = self.queues
        members = self.members
        holding = {r: set(q) for r, q in changes.items()}

        def queue_of(r: int) -> list[int]:
            return changes[r] if r in changes else queues[r]

        def pos_of(g: int, t: int) -> int:
            return changes[g].index(t) if g in changes else self._pos[g][t]

        start: dict[int, float] = {}
        finish: dict[int, float] = {}
        ends: dict[int, float] = {}
        active = dict(starts)  # robot -> the position from which it is recomputed
        t_free: dict[int, float] = {}
        loc: dict[int, int] = {}
        pos: dict[int, int] = {}
        waiting: dict[int, list[int]] = {}
        expected: dict[int, int] = {}
        passive: dict[int, list[int]] = {}
        latest: dict[int, float] = {}
        used: list[tuple[int, int]] = []  # (robot, position) read from the stored plan
        redo: dict[int, int] = {}
        stack = list(starts)
        for r in stack:
            k = starts[r]
            pos[r] = k
            if k == 0:
                t_free[r], loc[r] = avail[r], m + r
            else:
                prev = queue_of(r)[k - 1]
                t_free[r], loc[r] = stored_finish[prev], prev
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
            if t not in expected:
                holders = [g for g in members[t] if g not in changes]
                holders.extend(g for g in changes if t in holding[g])
                n_active, late = 0, latest.get(t, -_INF)
                quiet = []
                for g in holders:
                    pg = k if g == r else pos_of(g, t)
                    if g in active and active[g] <= pg:
                        n_active += 1
                        continue
                    gq = queue_of(g)
                    prev = gq[pg - 1] if pg else -1
                    arr = (
                        stored_finish[prev] + fn[prev][t]
                        if pg
                        else avail[g] + fn[m + g][t]
                    )
                    late = max(late, arr)
                    used.append((g, pg))
                    quiet.append(g)
                latest[t] = late
                expected[t] = n_active
                passive[t] = quiet
            group = waiting.setdefault(t, [])
            group.append(r)
            if a > latest[t]:
                latest[t] = a
            if len(group) < expected[t]:
                continue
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
            if (
                abs(s - stored_start[t]) > 1e-12
                or len(passive[t]) + len(group) != len(members[t])
                or any(g in changes for g in passive[t])
            ):
                for g in passive[t]:
                    pg = pos_of(g, t)
                    if g in active:  # already recomputed from later on: run again
                        redo[g] = min(redo.get(g, active[g]), pg)
                        continue
                    active[g] = pg
                    t_free[g], loc[g], pos[g] = f, t, pg + 1
                    stack.append(g)
        for g, pg in used:
            if g in active and active[g] < pg:
                redo[g] = min(redo.get(g, active[g]), active[g])
        if redo:
            out = dict(active)
            for g, k in redo.items():
                out[g] = min(out.get(g, k), k)
            return out
        if waiting or len(ends) != len(active):
            return None
        return _Run(start, finish, ends)

    def _first_changes(self, changes: Mapping[int, list[int]]) -> dict[int, int]:
        first: dict[int, int] = {}
        for r, new in changes.items():
            old = self.queues[r]
            k, top = 0, min(len(old), len(new))
            while k < top and old[k] == new[k]:
                k += 1
            first[r] = k
        return first

    def _evaluate(
        self, changes: Mapping[int, list[int]]
    ) -> tuple[_Run, Objectives] | None:
        starts: dict[int, int] = self._first_changes(changes)
        for _ in range(4 * self.n + 4):
            out = self._run(starts, changes)
            if out is None or isinstance(out, _Run):
                break
            starts = out
        else:  # pragma: no cover - the start set only grows, so this cannot loop
            raise RuntimeError("incremental evaluation did not settle")
        if out is None:
            return None
        w, stored_finish, end_old = self._w, self.finish, self.end
        travel = self.travel + sum(e - end_old[r] for r, e in out.ends.items())
        completion = self.completion + sum(
            w[t] * (f - stored_finish[t]) for t, f in out.finish.items()
        )
        lateness = self.lateness + sum(
            self._late(t, f) - self._late(t, stored_finish[t])
            for t, f in out.finish.items()
        )
        mk = 0.0
        for r in range(self.n):
            q = changes[r] if r in changes else self.queues[r]
            if q:
                e = out.ends.get(r, end_old[r])
                if e > mk:
                    mk = e
        return out, Objectives(travel, completion, mk, lateness)

    def evaluate(self, changes: Mapping[int, list[int]]) -> Objectives | None:
        """Objectives if the queues in ``changes`` were replaced; None if it deadlocks
        or leaves a robot more work than its energy budget allows (and more than it
        had).

        The plan itself is unchanged; only what the change reaches is recomputed.
        A team task in the queue of a robot that works alone is no plan either.
        """
        solo = self.problem.solo
        if solo.any():
            req = self._req
            for r, q in changes.items():
                if solo[r] and any(req[t] > 1 for t in q):
                    return None
        out = self._evaluate(changes)
        if out is None:
            return None
        energy = self.problem.energy
        if energy is not None:
            for r, e in out[0].ends.items():
                need = self._energy(r, changes.get(r, self.queues[r]), e)
                if (
                    need > energy.budget_wh[r] + 1e-9
                    and need > self.energy_wh[r] + 1e-9
                ):
                    return None
        return out[1]

    def apply(self, changes: Mapping[int, list[int]]) -> Objectives:
        """Replace the queues in ``changes``; :class:`InvalidPlan` on deadlock."""
        out = self._evaluate(changes)
        if out is None:
            raise InvalidPlan(
                "the change orders team tasks so that members wait forever"
            )
        run, objectives = out
        for r, q in changes.items():
            for t in self.queues[r]:
                self.members[t].remove(r)
            self.queues[r] = list(q)
            for t in q:
                self.members[t].append(r)
            self._pos[r] = {t: k for k, t in enumerate(q)}
        for r, e in run.ends.items():
            self.end[r] = e
            self.energy_wh[r] = self._energy(r, self.queues[r], e)
        for t, s in run.start.items():
            self.start[t] = s
            self.finish[t] = run.finish[t]
        self.travel = objectives.travel_s
        self.completion = objectives.completion_s
        self.lateness = objectives.lateness_s
        return objectives

    # -- results -----------------------------------------------------------------

    @property
    def makespan(self) -> float:
        """When the last task ends (0 for an empty plan)."""
        return max((self.end[r] for r in range(self.n) if self.queues[r]), default=0.0)

    @property
    def objectives(self) -> Objectives:
        """The objectives of the current plan."""
        return Objectives(self.travel, self.completion, self.makespan, self.lateness)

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
    """The objectives of ``plan`` over ``problem``."""
    return Schedule(problem, queues_of(problem, plan)).objectives

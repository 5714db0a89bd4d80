"""Ruin and recreate for plans with team tasks (the LNS step of ALNS and PyVRP solvers).

A ruin takes a handful of related tasks out of every queue (a team task first, then
the tasks nearest it, or a run of its members' queues); the recreate puts them back
one at a time, team tasks first, then by regret (how much worse a task's second-best
insertion is than its best), each into the robots and queue slots that price best.

A team task's insertion is priced with the synchronised start (thesis Eq. 3.4 with its
waiting term): for each candidate start time S (a robot's arrival at a slot), each
robot takes its cheapest slot where it arrives by S, and the L_j cheapest robots form
the team. A slot's price is how far it pushes the robot's later work (S, the carry and
the leg on, less the leg it replaces), times what a second of that delay costs there
(1 for ``travel``; the weight queued behind it for ``completion``). The best few of
these are then evaluated exactly by :class:`~allocation.schedule.Schedule`.

Re-inserting one team task alone moves the whole team to another member set, swaps a
member for a robot that is free sooner, or shifts the team earlier or later in its
members' queues, whichever prices best: the team moves of the Tabu search.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from allocation import _kernel
from allocation.cost import Problem
from allocation.problem import Objective, Objectives
from allocation.schedule import Schedule

__all__ = ["Recreate", "related_tasks"]

_EPS = 1e-9
_EXACT = 3  # best-priced insertions of a task evaluated exactly


class Recreate:
    """Removes tasks from plans of one problem and inserts them again (module doc)."""

    def __init__(
        self,
        problem: Problem,
        objective: Objective,
        score: Callable[[Objectives], float] | None = None,
    ) -> None:
        self.problem = problem
        self.objective = objective
        self.score = score or (lambda obj: obj.of(objective))
        costs = problem.costs
        self.fn = costs.from_node
        self.carry = costs.carry
        self.req = problem.required
        self.solo = problem.solo
        self.w = problem.weights
        self.avail = problem.available
        self.m, self.n = len(problem.tasks), len(problem.robots)
        # how alike two tasks are: the legs between them, both ways (smaller: nearer)
        trans = costs.trans
        self.apart = trans + trans.T if self.m else np.zeros((0, 0))

    # -- ruin --------------------------------------------------------------------

    def ruin(self, sched: Schedule, tasks: Sequence[int]) -> Schedule:
        """A schedule of ``sched``'s plan with ``tasks`` taken out of every queue."""
        gone = set(tasks)
        queues = [[t for t in q if t not in gone] for q in sched.queues]
        return Schedule(self.problem, queues, partial=True)

    # -- recreate ----------------------------------------------------------------

    def _slots(self, sched: Schedule) -> tuple[np.ndarray, ...]:
        """Every insertion slot of ``sched``: robot, position, node before, task after
        (m: none), when the node before ends, and the cost of a second's delay there.
        Slot k of a robot's queue of length L (k = 0 .. L) is the gap before entry
        k; all at once, as a fleet's robots mostly have short queues here."""
        m, n = self.m, self.n
        queues = sched.queues
        lens = np.fromiter(map(len, queues), np.int64, n)
        total = int(lens.sum())
        tasks = np.fromiter(
            (t for q in queues for t in q), np.int64, total
        )  # fmt: skip
        robot = np.repeat(np.arange(n, dtype=np.int64), lens + 1)
        first = np.cumsum(lens + 1) - (lens + 1)  # each robot's first slot
        entry = np.cumsum(lens) - lens  # each robot's first queue entry
        pos = np.arange(total + n, dtype=np.int64) - first[robot]
        k = entry[robot] + pos  # the entry after the slot (past the queue: none)
        head = pos == 0
        tail = pos == lens[robot]
        pad = np.append(tasks, m)  # an index past the entries reads "none"
        before = np.where(head, m + robot, pad[np.maximum(k - 1, 0)])
        after = np.where(tail, m, pad[np.minimum(k, total)])
        finish = np.append(np.asarray(sched.finish, dtype=float), 0.0)
        free = np.where(head, self.avail[robot], finish[np.where(head, m, before)])
        if self.objective in (Objective.COMPLETION, Objective.LATENESS):
            # the weight queued at and after the slot: a suffix sum per queue
            cw = np.concatenate([[0.0], np.cumsum(self.w[tasks])])
            coef = cw[(entry + lens)[robot]] - cw[k]
        else:
            coef = np.ones(total + n)
        return robot, pos, before, after, free, coef

    def _options(
        self,
        sched: Schedule,
        slots: tuple[np.ndarray, ...],
        t: int,
        reference: bool = False,
    ) -> list[tuple[float, dict[int, int]]]:
        """The best-priced insertions of task ``t``: (price, {robot: position}), best
        first, at most one per candidate start time (each robot's cheapest slot per
        start compiled where numba is; ``reference``: the numpy pass)."""
        if sched.members[t]:  # a task still in the plan is not re-slotted here
            return []
        robot, pos, before, after, free, coef = slots
        fn, c, L = self.fn, float(self.carry[t]), int(self.req[t])
        arrive = free + fn[before, t]
        if L > 1 and self.solo.any():  # no team task for a robot working alone
            arrive = np.where(self.solo[robot], np.inf, arrive)
        base = c + fn[t, after] - fn[before, after] - free
        starts = np.unique(arrive[np.isfinite(arrive)])
        bounds = np.flatnonzero(np.r_[True, robot[1:] != robot[:-1]])
        if L == 1 and len(bounds) > 1 and not reference:
            one = _kernel.cheapest(starts, arrive, base, coef, bounds, _EPS)
            if one is not None:  # the cheapest robot per start, compiled
                total, slot = one
                if self.objective in (Objective.COMPLETION, Objective.LATENESS):
                    total = total + self.w[t] * (starts + c)
                order = np.argsort(total, kind="stable")
                return _first_distinct(total, order, slot[order], robot, pos)
        priced = (
            None
            if reference
            else _kernel.per_robot(starts, arrive, base, coef, bounds, _EPS)
        )
        if priced is None:
            cost = np.where(
                arrive[None, :] <= starts[:, None] + _EPS,
                (starts[:, None] + base[None, :]) * coef[None, :],
                np.inf,
            )
            per_robot = np.minimum.reduceat(cost, bounds, axis=1)  # (K, n)
        else:
            per_robot, cheapest = priced  # and each robot's cheapest slot
        n = per_robot.shape[1]
        if n < L:
            return []
        if n == L:
            chosen = None
            total = per_robot.sum(axis=1)
        else:
            if L == 1:  # the first cheapest robot (a quarter of argpartition's cost)
                safe = np.where(np.isnan(per_robot), np.inf, per_robot)
                chosen = safe.argmin(axis=1)[:, None]
            else:  # the L cheapest, ties to the first robot
                chosen = _kernel.cheapest_team(per_robot, L, reference)
            total = np.take_along_axis(per_robot, chosen, axis=1).sum(axis=1)
        if self.objective in (Objective.COMPLETION, Objective.LATENESS):
            total = total + self.w[t] * (starts + c)
        order = np.argsort(total, kind="stable")
        out: list[tuple[float, dict[int, int]]] = []
        seen: set[tuple[tuple[int, int], ...]] = set()
        for k in order:
            if not np.isfinite(total[k]) or len(out) >= _EXACT:
                break
            team = (
                range(n) if chosen is None else (int(g) for g in chosen[k])
            )  # robots by their index among the slot groups
            place: dict[int, int] = {}
            for g in team:
                if priced is None:
                    lo = bounds[g]
                    hi = bounds[g + 1] if g + 1 < len(bounds) else len(robot)
                    s = lo + int(np.argmin(cost[k, lo:hi]))
                else:
                    s = int(cheapest[k, g])
                place[int(robot[s])] = int(pos[s])
            key = tuple(sorted(place.items()))
            if key not in seen:
                seen.add(key)
                out.append((float(total[k]), place))
        return out

    def insert(
        self, sched: Schedule, tasks: Sequence[int], window: int | None = None
    ) -> bool:
        """Insert ``tasks`` into ``sched`` (which lacks them), team tasks first, then
        by regret; False (``sched`` part-filled) if one finds no feasible place.
        ``window``: weigh regret among the next that many tasks in ``tasks``' order
        only, so inserting many tasks costs in proportion to their number, not its
        square (None: among all left)."""
        left = list(tasks)
        while left:
            slots = self._slots(sched)
            teams = [t for t in left if self.req[t] > 1]
            pool = teams or left
            if window is not None:
                pool = pool[:window]
            best_t, best_opts = -1, None
            best_key: tuple[int, float] = (0, -np.inf)
            for t in pool:
                opts = self._options(sched, slots, t)
                if not opts:
                    return False
                regret = opts[1][0] - opts[0][0] if len(opts) > 1 else np.inf
                key = (int(self.req[t]), float(regret))
                if best_opts is None or key > best_key:
                    best_t, best_opts, best_key = t, opts, key
            assert best_opts is not None
            chosen = None
            for _, place in best_opts:
                changes = {}
                for r, k in place.items():
                    q = list(sched.queues[r])
                    q.insert(k, best_t)
                    changes[r] = q
                obj = sched.evaluate(changes)
                if obj is None:
                    continue
                v = self.score(obj)
                if chosen is None or v < chosen[0] - _EPS:
                    chosen = (v, changes)
            if chosen is None:
                return False
            sched.apply(chosen[1])
            left.remove(best_t)
        return True


def _first_distinct(
    total: np.ndarray,
    order: np.ndarray,
    slot: np.ndarray,
    robot: np.ndarray,
    pos: np.ndarray,
) -> list[tuple[float, dict[int, int]]]:
    """A one-robot task's options as :meth:`Recreate._options`' loop finds them:
    the first ``_EXACT`` distinct slots in price order (``slot[i]`` is the slot of
    the ``i``-th cheapest start) before the first start with no finite price."""
    finite = np.isfinite(total[order])
    stop = len(order) if finite.all() else int(np.argmin(finite))
    _, first = np.unique(slot[:stop], return_index=True)
    return [
        (float(total[order[i]]), {int(robot[slot[i]]): int(pos[slot[i]])})
        for i in np.sort(first)[:_EXACT]
    ]


def related_tasks(
    rec: Recreate, sched: Schedule, size: int, rng: np.random.Generator
) -> list[int]:
    """``size`` related tasks to ruin: a seed (a team task half the time, if any), then
    either the tasks nearest it or the run of queue entries around it."""
    m = rec.m
    size = max(1, min(size, m))
    teams = np.flatnonzero(rec.req > 1)
    if teams.size and rng.random() < 0.5:
        seed = int(rng.choice(teams))
    else:
        seed = int(rng.integers(m))
    if size == 1:
        return [seed]
    if rng.random() < 0.5:
        near = np.argsort(rec.apart[seed], kind="stable")
        return [seed, *(int(t) for t in near if t != seed)][:size]
    out = [seed]
    for r in sched.members[seed]:
        q = sched.queues[r]
        k = q.index(seed)
        lo = max(0, k - size // 2)
        for t in q[lo : lo + size]:
            if t not in out:
                out.append(t)
        if len(out) >= size:
            break
    return out[:size]

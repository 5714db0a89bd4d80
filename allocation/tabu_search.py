"""Tabu search over CNP plans (thesis §3.3.3-3.3.4, Figs. 3.2-3.4).

Neighbourhood: the thesis' swap of two entries of the solution string (two tasks on two
robots trade places), plus relocate (a task, or one member's share of a team task, moves
to another place in any queue, its own included). Every move keeps each team task on
exactly L_j distinct robots; orders that would make team-mates wait on each other
forever are rejected by the exact evaluation.

Each iteration prices the whole neighbourhood at once from the cached cost matrix
(Eq. 3.9): a move changes at most four arcs of two queues, so its effect on ``travel``
is a handful of matrix lookups, and on ``completion`` and ``makespan`` the same lookups
scaled by the weight behind the move or compared with the other queues' ends. Those
prices are exact for single-robot queues and estimates where team waits shift; the
best ``candidates`` of them are then evaluated exactly and incrementally (only the
touched queues and their team-coupled ones), and the best exact one is taken, unless it
is tabu (a task returning to a robot it left within ``tenure`` iterations) and does not
beat the best plan so far (aspiration). On large instances, further improving moves on
queues the iteration has not touched are applied in the same iteration.

With team tasks, these moves alone get stuck: moving one member's share of a team
shifts the whole team's start and every member's queue after it, so a cheap-looking
move rarely is. Once an iteration has brought no new best, each iteration's moves are
followed by two steps of :mod:`allocation.ruin`, each kept if it beats the current
plan. A ruin and recreate: up to ``ruin_size`` related tasks, a team first, leave the
plan and go back where they price best, a team's members all at once. Then a team
move: the next team task, in a seeded order, is taken out alone and put back with
the synchronised start priced, so it moves to another member set, swaps a member for
a robot free sooner, or shifts earlier or later in its members' queues, whichever is
best.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from allocation.contract_net import contract_net
from allocation.cost import Problem
from allocation.errors import InvalidInput
from allocation.problem import LATENESS_TIE, Objective, Objectives, Plan
from allocation.ruin import Recreate, related_tasks
from allocation.schedule import Schedule, queues_of
from allocation.stop import (
    FirstOf,
    MaxIterations,
    MaxRuntime,
    NoImprovement,
    SearchState,
    SmallGain,
    StoppingCriterion,
)

__all__ = ["SearchResult", "TabuParams", "default_stop", "local_search", "tabu_search"]

_EPS = 1e-9
_TIE = 1e-3  # weight of travel per robot that breaks makespan ties between moves
_DUE_SOON_S = 30.0  # a task this close to its deadline is priced as if late


def _score(obj: Objectives, objective: Objective, n: int) -> float:
    """What moves are ranked by: the objective, makespan with a small travel tie-break
    so the search can cross its plateaus."""
    if objective is Objective.MAKESPAN:
        return obj.makespan_s + _TIE * obj.travel_s / max(n, 1)
    return obj.of(objective)


def _better(a: Objectives, b: Objectives, objective: Objective) -> bool:
    """Whether ``a`` beats ``b``: on the objective first, then (makespan) on travel."""
    va, vb = a.of(objective), b.of(objective)
    if va < vb - _EPS:
        return True
    return (
        objective is Objective.MAKESPAN
        and va <= vb + _EPS
        and a.travel_s < b.travel_s - _EPS
    )


@dataclass(frozen=True)
class TabuParams:
    """Knobs of the search.

    ``tenure``: iterations a task may not return to a robot it left (a random 0 to
    tenure/2 is added per move). ``candidates``: best-priced moves evaluated exactly per
    iteration. ``extra_moves``: improving moves on untouched queues applied besides the
    main one per iteration (None: a quarter of the fleet). ``block``: at most this many
    queue entries are candidates to move per iteration, taken in turn from a seeded
    shuffle, so an iteration costs O(block x entries) however large the plan.
    ``ruin_size``: with team tasks in the plan, at most this many tasks are taken out
    and put back by a ruin-and-recreate step (0: never).
    """

    tenure: int = 10
    candidates: int = 8
    extra_moves: int | None = None
    block: int = 192
    ruin_size: int = 10

    def __post_init__(self) -> None:
        if self.tenure < 0:
            raise InvalidInput("TabuParams.tenure: must be >= 0")
        if self.candidates < 1:
            raise InvalidInput("TabuParams.candidates: must be >= 1")
        if self.extra_moves is not None and self.extra_moves < 0:
            raise InvalidInput("TabuParams.extra_moves: must be >= 0")
        if self.block < 1:
            raise InvalidInput("TabuParams.block: must be >= 1")
        if self.ruin_size < 0:
            raise InvalidInput("TabuParams.ruin_size: must be >= 0")


@dataclass(frozen=True)
class SearchResult:
    """The best plan found, its objectives, the seed's, and what the search cost."""

    plan: Plan
    objectives: Objectives
    seed_objectives: Objectives
    iterations: int
    moves: int
    compute_s: float
    schedule: Schedule


def default_stop(time_budget_s: float = 2.0, patience: int = 20) -> StoppingCriterion:
    """Stop on ``patience`` iterations without a new best, on less than 0.1% gained
    over the last 20 iterations, or on the time budget, whichever comes first."""
    return FirstOf(
        NoImprovement(patience),
        SmallGain(20, 1e-3),
        MaxRuntime(time_budget_s),
        MaxIterations(100_000),
    )


def local_search(
    problem: Problem,
    objective: Objective | str = Objective.COMPLETION,
    initial: Plan | Sequence[Sequence[int]] | None = None,
) -> SearchResult:
    """The thesis' simplified local search (§3.3.4): one iteration, no tabu list."""
    return tabu_search(
        problem, objective, initial, stop=MaxIterations(1), use_tabu=False
    )


def tabu_search(
    problem: Problem,
    objective: Objective | str = Objective.COMPLETION,
    initial: Plan | Sequence[Sequence[int]] | None = None,
    params: TabuParams | None = None,
    stop: StoppingCriterion | None = None,
    seed: int = 0,
    use_tabu: bool = True,
) -> SearchResult:
    """Improve ``initial`` (default: the CNP plan) and return the best plan found.

    The result is never worse than the seed under ``objective``. Deterministic for a
    given seed when ``stop`` does not depend on time.
    """
    t0 = time.perf_counter()
    objective = Objective(objective)
    params = params or TabuParams()
    stop = stop or default_stop()
    rng = np.random.default_rng(seed)
    # with an energy budget a task nobody can afford stays out of the plan
    partial = problem.energy is not None
    if initial is None:
        sched = contract_net(problem, objective).schedule
        sched = Schedule(problem, sched.queues, partial)
    elif isinstance(initial, Plan):
        sched = Schedule(problem, queues_of(problem, initial), partial)
    else:
        sched = Schedule(problem, initial, partial)
    seed_obj = sched.objectives
    m, n = sched.m, sched.n
    extra = params.extra_moves if params.extra_moves is not None else n // 4
    current = _score(seed_obj, objective, n)
    best, best_queues, best_obj = current, [list(q) for q in sched.queues], seed_obj
    tabu_until = np.zeros((m, n), dtype=np.int64)
    # a tenure longer than the instance has (task, robot) pairs would forbid every move
    tenure = min(params.tenure, max(1, (m * n) // 4))
    history: list[tuple[float, float]] = [(0.0, seed_obj.of(objective))]
    by_iteration: list[tuple[int, float]] = [(0, seed_obj.of(objective))]
    it = since = moves = 0
    nb = _Neighbourhood(problem, params.block, rng)
    rec = (
        Recreate(problem, objective, lambda obj: _score(obj, objective, n))
        if nb.teams and params.ruin_size
        else None
    )
    # the team moves' order; drawn only when they run, so the search without them
    # keeps its random stream
    team_tasks = (
        rng.permutation(np.flatnonzero(problem.required > 1))
        if rec is not None
        else np.zeros(0, dtype=np.int64)
    )
    while m and not stop(
        SearchState(
            it,
            time.perf_counter() - t0,
            best_obj.of(objective),
            current,
            since,
            tuple(history),
            tuple(by_iteration),
        )
    ):
        it += 1
        applied = nb.step(
            sched,
            objective,
            tabu_until if use_tabu else None,
            it,
            best,
            params.candidates,
            extra,
            improving_only=not use_tabu,
        )
        if not applied and use_tabu:  # every move is tabu: take the best one anyway
            applied = nb.step(
                sched, objective, None, it, best, params.candidates, extra
            )
        if not applied:
            break
        for t, r_from, _ in applied:
            if use_tabu:
                tabu_until[t, r_from] = (
                    it + tenure + int(rng.integers(0, tenure // 2 + 1))
                )
        moves += len(applied)
        if rec is not None and since:
            size = int(rng.integers(1, params.ruin_size + 1))
            team = int(team_tasks[it % len(team_tasks)])
            for tasks in (related_tasks(rec, sched, size, rng), [team]):
                work = rec.ruin(sched, tasks)
                if (
                    rec.insert(work, tasks)
                    and _score(work.objectives, objective, n)
                    < _score(sched.objectives, objective, n) - _EPS
                ):
                    sched = Schedule(problem, work.queues, partial)
                    moves += 1
        now = sched.objectives
        current = _score(now, objective, n)
        if _better(now, best_obj, objective):
            best, best_queues, best_obj = current, [list(q) for q in sched.queues], now
            since = 0
            history.append((time.perf_counter() - t0, best_obj.of(objective)))
            by_iteration.append((it, best_obj.of(objective)))
        else:
            since += 1
    final = Schedule(problem, best_queues, partial)
    return SearchResult(
        final.plan(), best_obj, seed_obj, it, moves, time.perf_counter() - t0, final
    )


class MoveKind(IntEnum):
    """The neighbourhood's moves: an entry into another slot, two entries trading
    places, or two queues trading their tails (2-opt* between queues)."""

    RELOCATE = 0
    SWAP = 1
    TAILS = 2


@dataclass(frozen=True, eq=False)
class _Visits:
    """Queue entries in robot order, one row each ``(M,)``."""

    task: np.ndarray  # the entry's task
    robot: np.ndarray  # the robot whose queue holds it
    prev: np.ndarray  # the node before it: a task, or m + robot for its start
    next: np.ndarray  # the task after it, or m at the queue's end
    pos: np.ndarray  # its position in the queue
    finish: np.ndarray  # when the task ends (s)
    weight_after: np.ndarray  # total weight of the entries after it in its queue
    slot: np.ndarray  # the slot just after it


@dataclass(frozen=True, eq=False)
class _Slots:
    """Insertion slots ``(S,)``, S = M + n: one before each queue's first entry,
    then one after each entry."""

    after: np.ndarray  # the node before the slot (task, or m + robot)
    before: np.ndarray  # the task after the slot, or m at the queue's end
    robot: np.ndarray  # the robot whose queue it is in
    pos: np.ndarray  # the queue position a task put here would take
    free_at: np.ndarray  # when the node before it ends (s)
    weight_after: np.ndarray  # total weight of the entries after the slot


@dataclass(frozen=True, eq=False)
class _TeamAhead:
    """Per slot ``(S,)``, the first team task at or after it in the same queue."""

    slack: np.ndarray  # how long the robot waits there for its team-mates (s)
    size: np.ndarray  # the team's size (0: no team task ahead)
    gap: np.ndarray  # for the last member: how much earlier it could start (s)
    weight_before: np.ndarray  # weight of the entries before that team task
    weight_from: np.ndarray  # weight from that team task on


class _Neighbourhood:
    """Prices every relocate and swap move of a schedule at once (see module doc)."""

    def __init__(self, problem: Problem, block: int, rng: np.random.Generator) -> None:
        self.block = block
        self.rng = rng
        self._order = np.zeros(0, dtype=np.int64)
        costs = problem.costs
        self.fn = costs.from_node
        self.fnT = np.ascontiguousarray(costs.from_node.T)
        self.carry = costs.carry
        self.weights = problem.weights
        self.w = self.weights
        self.deadlines = problem.deadlines
        self.avail = problem.available
        self.req = problem.required
        self.m, self.n = len(problem.tasks), len(problem.robots)
        self.teams = bool((problem.required > 1).any())

    def _arrays(self, sched: Schedule) -> None:
        """Flatten the queues into entry ("visit") and insertion-slot arrays.

        Visits are queue entries in robot order; slot k of a queue of length L is the
        gap before entry k (slot L: after the last), so each queue has L + 1 slots.
        """
        m, n = self.m, self.n
        i64 = np.int64
        lens = np.array([len(q) for q in sched.queues], dtype=i64)
        M = int(lens.sum())
        vt = (
            np.fromiter((t for q in sched.queues for t in q), dtype=i64, count=M)
            if M
            else np.zeros(0, dtype=i64)
        )
        vr = np.repeat(np.arange(n, dtype=i64), lens)
        first_v = np.concatenate([[0], np.cumsum(lens)[:-1]])
        vpos = np.arange(M, dtype=i64) - first_v[vr]
        finish = np.asarray(sched.finish)
        start = np.asarray(sched.start)
        avail = self.avail
        is_first = vpos == 0
        is_last = vpos == lens[vr] - 1
        prev_t = np.roll(vt, 1)
        next_t = np.roll(vt, -1)
        vprev = np.where(is_first, m + vr, prev_t)
        vnext = np.where(is_last, m, next_t)
        vF = finish[vt]
        w = self.w[vt]
        # suffix weights within each queue: total of the queue minus the running sum
        csum = np.cumsum(w)
        route_total = np.zeros(n)
        np.add.at(route_total, vr, w)
        before_incl = csum - np.concatenate([[0.0], csum])[first_v[vr]]
        vW = route_total[vr] - before_incl  # weights after this entry
        # slots: one per robot (before its first entry) then one after each entry
        S = M + n
        first_s = first_v + np.arange(n, dtype=i64)
        sr = np.repeat(np.arange(n, dtype=i64), lens + 1)
        spos = np.arange(S, dtype=i64) - first_s[sr]
        slot_of_v = first_s[vr] + vpos + 1
        su = np.empty(S, dtype=i64)
        sn = np.empty(S, dtype=i64)
        sF = np.empty(S)
        sW = np.empty(S)
        su[first_s] = m + np.arange(n)
        sn[first_s] = np.where(
            lens > 0, vt[np.minimum(first_v, max(M - 1, 0))] if M else m, m
        )
        sF[first_s] = avail
        sW[first_s] = route_total
        su[slot_of_v] = vt
        sn[slot_of_v] = vnext
        sF[slot_of_v] = vF
        sW[slot_of_v] = vW
        # the first team task at or after each slot, and this robot's slack there
        team_v = self.req[vt] > 1 if M else np.zeros(0, dtype=bool)
        if self.teams and team_v.any():
            fn = self.fn
            dep = np.where(is_first, avail[vr], np.roll(vF, 1))
            arrival = dep + fn[vprev, vt]
            slack_v = start[vt] - arrival
            # second-latest arrival of each team task, for a last member arriving early
            order = np.lexsort((arrival, vt))
            st, sa = vt[order], arrival[order]
            last_of_task = np.r_[st[1:] != st[:-1], True]
            second = np.full(m, -np.inf)
            idx2 = np.flatnonzero(last_of_task) - 1
            ok = (idx2 >= 0) & (st[np.maximum(idx2, 0)] == st[last_of_task])
            second[st[last_of_task][ok]] = sa[idx2[ok]]
            gap_v = np.where(slack_v <= 1e-9, start[vt] - second[vt], 0.0)
            cand = np.full(S, np.iinfo(i64).max, dtype=i64)
            # slot before entry v is slot_of_v - 1: a team entry v is "at or after" it
            cand[slot_of_v[team_v] - 1] = np.flatnonzero(team_v)
            nxt = np.minimum.accumulate(cand[::-1])[::-1]
            has = nxt < M
            has[has] = vr[nxt[has]] == sr[has]
            j = np.where(has, nxt, 0)
            w_from_team = np.where(has, vW[j] + w[j], 0.0)
            self.ahead = _TeamAhead(
                slack=np.where(has, slack_v[j], 0.0),
                size=np.where(has, self.req[vt[j]], 0).astype(float),
                gap=np.where(has, gap_v[j], 0.0),
                weight_before=sW - w_from_team,
                weight_from=w_from_team,
            )
        else:
            self.ahead = _TeamAhead(
                slack=np.zeros(S),
                size=np.zeros(S),
                gap=np.zeros(S),
                weight_before=sW,
                weight_from=np.zeros(S),
            )
        if self.block < M:
            if self._order.size < self.block:
                self._order = self.rng.permutation(M)
            rows, self._order = (
                np.sort(self._order[: self.block]),
                self._order[self.block :],
            )
            rows = rows[rows < M]
        else:
            rows = np.arange(M)
        self.rows = rows
        self.visits = _Visits(vt, vr, vprev, vnext, vpos, vF, vW, slot_of_v)
        self.slots = _Slots(su, sn, sr, spos, sF, sW)
        self.tail_rows = slot_of_v[rows]
        self.member = np.zeros((m, n), dtype=bool)
        self.member[vt, vr] = True

    def _lateness_weights(self, sched: Schedule) -> np.ndarray:
        """What a second's delay of each task adds to ``lateness`` now: its weight
        if it ends past its deadline or within ``_DUE_SOON_S`` of it, else only the
        completion tie-break's share. Moves are priced with these as ``completion``
        is with the plain weights; the exact evaluation has the last word."""
        finish = np.asarray(sched.finish)
        due = finish > self.deadlines - _DUE_SOON_S
        return self.weights * (np.where(due, 1.0, 0.0) + LATENESS_TIE)

    def _team_shift(self, delta: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """How far the first team task after ``slot`` moves when its queue shifts."""
        slack, gap = self.ahead.slack[slot], self.ahead.gap[slot]
        later = np.maximum(delta - slack, 0.0)
        earlier = np.where(slack > 1e-9, 0.0, -np.minimum(-delta, gap))
        return np.where(delta >= 0, later, earlier)

    def _eff_travel(self, delta: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """Travel change when the queue after ``slot`` shifts by ``delta`` (s).

        Exact without team tasks downstream; with one, its slack absorbs a delay and
        every member shares what is left (waits further down are ignored).
        """
        if not self.teams:
            return delta
        size = self.ahead.size[slot]
        return np.where(size == 0, delta, size * self._team_shift(delta, slot))

    def _eff_completion(self, delta: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """Weighted completion change for the same shift (see :meth:`_eff_travel`)."""
        if not self.teams:
            return self.ahead.weight_before[slot] * delta
        size = self.ahead.size[slot]
        return self.ahead.weight_before[slot] * delta + self.ahead.weight_from[
            slot
        ] * size * self._team_shift(delta, slot)

    def _others_max(
        self, sched: Schedule, ra: np.ndarray, rb: np.ndarray
    ) -> np.ndarray:
        """Largest queue end among robots other than ``ra`` and ``rb`` (broadcast)."""
        last = np.array(
            [sched.end[r] if sched.queues[r] else -np.inf for r in range(self.n)]
        )
        top = np.argsort(-last)[:3]
        vals = np.concatenate([last[top], np.full(3 - len(top), -np.inf)])
        idx = np.concatenate([top, np.full(3 - len(top), -1)])
        out = np.where(
            (idx[0] != ra) & (idx[0] != rb),
            vals[0],
            np.where((idx[1] != ra) & (idx[1] != rb), vals[1], vals[2]),
        )
        return np.maximum(out, 0.0)

    def _price(
        self, sched: Schedule, objective: Objective
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Approximate objective after each move of the block's entries.

        Relocate ``(B, S)``: block entry a into slot s. Swap ``(B, M)``: block entry a
        trades places with entry b. Invalid moves are flagged in the masks.
        """
        fn, fnT, c, w = self.fn, self.fnT, self.carry, self.w
        R = self.rows
        vt, vr, vprev, vnext = (
            self.visits.task,
            self.visits.robot,
            self.visits.prev,
            self.visits.next,
        )
        su, sn, sr = self.slots.after, self.slots.before, self.slots.robot
        tR, rR, pR, nR = vt[R], vr[R], vprev[R], vnext[R]
        member = self.member
        own_in = fn[vprev, vt]
        own_out = fn[vt, vnext]
        cv = c[vt]
        own = own_in + cv + own_out
        rem = fn[pR, nR] - own_in[R] - cv[R] - own_out[R]
        into = fnT[tR][:, su]
        ins = into + cv[R][:, None] + fn[tR][:, sn] - fn[su, sn][None, :]
        same = sr[None, :] == rR[:, None]
        r_valid = ~(member[tR][:, sr] & ~same)
        r_valid &= ~(
            same & ((su[None, :] == tR[:, None]) | (su[None, :] == pR[:, None]))
        )
        p_row = fn[pR][:, vt]
        drow = p_row + cv[None, :] + fnT[nR][:, vt] - own[R][:, None]
        p_col = fnT[tR][:, vprev]
        dcol = p_col + cv[R][:, None] + fn[tR][:, vnext] - own[None, :]
        s_valid = (rR[:, None] != vr[None, :]) & (tR[:, None] != vt[None, :])
        s_valid &= ~member[tR][:, vr] & ~member[vt][:, rR].T
        cur = sched.value(objective)
        slot_a = self.visits.slot[R][:, None]
        slot_s = np.arange(len(su))[None, :]
        slot_b = self.visits.slot[None, :]
        if objective is Objective.TRAVEL:
            eff = self._eff_travel
            reloc = cur + eff(rem[:, None], slot_a) + eff(ins, slot_s)
            swap = cur + eff(drow, slot_a) + eff(dcol, slot_b)
        elif objective in (Objective.COMPLETION, Objective.LATENESS):
            eff = self._eff_completion
            wv, vF = w[vt], self.visits.finish
            reloc = (
                cur
                + (-wv[R] * vF[R])[:, None]
                + eff(rem[:, None], slot_a)
                + wv[R][:, None] * (self.slots.free_at[None, :] + into + cv[R][:, None])
                + eff(ins, slot_s)
            )
            dep = vF - own_in - cv
            crow = (
                wv[None, :] * (dep[R][:, None] + p_row + cv[None, :])
                - (wv[R] * vF[R])[:, None]
                + eff(drow, slot_a)
            )
            ccol = (
                wv[R][:, None] * (dep[None, :] + p_col + cv[R][:, None])
                - (wv * vF)[None, :]
                + eff(dcol, slot_b)
            )
            swap = cur + crow + ccol
        else:
            end = np.array(sched.end)
            new_a = end[rR] + rem
            new_b = np.where(same, new_a[:, None] + ins, end[sr][None, :] + ins)
            reloc = np.maximum(
                np.maximum(
                    self._others_max(sched, rR[:, None], sr[None, :]),
                    np.where(same, -np.inf, new_a[:, None]),
                ),
                new_b,
            )
            swap = np.maximum(
                np.maximum(
                    self._others_max(sched, rR[:, None], vr[None, :]),
                    end[rR][:, None] + drow,
                ),
                end[vr][None, :] + dcol,
            )
            tie = _TIE * (sched.travel + 0.0) / max(self.n, 1)
            reloc = reloc + tie + _TIE / max(self.n, 1) * (rem[:, None] + ins)
            swap = swap + tie + _TIE / max(self.n, 1) * (drow + dcol)
        tails, t_valid = self._price_tails(sched, objective, cur)
        return reloc, r_valid, swap, s_valid, tails, t_valid

    def _price_tails(
        self, sched: Schedule, objective: Objective, cur: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Approximate objective after exchanging the tails of two queues, ``(B, S)``.

        Slot a (after node u_a, before n_a) and slot b: queue A keeps its head up to
        u_a and takes B's tail from n_b on, and vice versa (2-opt* between queues).
        """
        fn, su, sn, sr, sF = (
            self.fn,
            self.slots.after,
            self.slots.before,
            self.slots.robot,
            self.slots.free_at,
        )
        A = self.tail_rows
        uA, nA, rA = su[A], sn[A], sr[A]
        cross_ab = fn[uA][:, sn]  # u_a -> n_b
        cross_ba = fn[su][:, nA].T  # u_b -> n_a
        keep_a = fn[uA, nA]
        keep_b = fn[su, sn]
        valid = (sr[None, :] != rA[:, None]) & ~(
            (nA[:, None] == self.m) & (sn[None, :] == self.m)
        )
        FA, FB = sF[A][:, None], sF[None, :]
        shift_a_tail = FB + cross_ba - FA - keep_a[:, None]  # a's tail now after u_b
        shift_b_tail = FA + cross_ab - FB - keep_b[None, :]
        slot_a, slot_b = A[:, None], np.arange(len(su))[None, :]
        if objective is Objective.TRAVEL:
            eff = self._eff_travel
            return cur + eff(shift_a_tail, slot_a) + eff(shift_b_tail, slot_b), valid
        if objective in (Objective.COMPLETION, Objective.LATENESS):
            eff = self._eff_completion
            return cur + eff(shift_a_tail, slot_a) + eff(shift_b_tail, slot_b), valid
        end = np.array(sched.end)
        tail_b = end[sr][None, :] - FB - keep_b[None, :]
        tail_a = end[rA][:, None] - FA - keep_a[:, None]
        new_a = FA + cross_ab + tail_b
        new_b = FB + cross_ba + tail_a
        others = self._others_max(sched, rA[:, None], sr[None, :])
        tie = _TIE / max(self.n, 1) * (sched.travel + shift_a_tail + shift_b_tail)
        return np.maximum(np.maximum(others, new_a), new_b) + tie, valid

    @staticmethod
    def _repair(
        sched: Schedule,
        changes: dict[int, list[int]],
        moved: list[tuple[int, int, int]],
    ) -> dict[int, list[int]] | None:
        """Re-slot each moved team task in its other members' queues so that its order
        with the other team tasks agrees with the queue it moved into; None if it can't.
        """
        req, queues = sched._req, sched.queues
        new = dict(changes)
        touched = False
        for t, _, leader in moved:
            if req[t] == 1:
                continue
            lead = new.get(leader, queues[leader])
            if t not in lead:
                continue
            k = lead.index(t)
            before = {u for u in lead[:k] if req[u] > 1}
            after = {u for u in lead[k + 1 :] if req[u] > 1}
            holders = {g for g in sched.members[t] if g not in new}
            holders.update(g for g, q in new.items() if t in q)
            for g in holders - {leader}:
                gq = list(new.get(g, queues[g]))
                gq.remove(t)
                at = 1 + max((i for i, u in enumerate(gq) if u in before), default=-1)
                if any(u in after for u in gq[:at]):
                    return None
                gq.insert(at, t)
                if gq != new.get(g, queues[g]):
                    new[g] = gq
                    touched = True
        return new if touched else None

    def _changes(
        self, sched: Schedule, kind: MoveKind, a: int, b: int
    ) -> tuple[dict[int, list[int]], list[tuple[int, int, int]]] | None:
        """Queues after a move, and ``(task, from robot, to robot)`` for the tabu list.

        None when the move would put a team task twice into one queue.
        """
        q = sched.queues
        if kind is MoveKind.TAILS:
            ra, pa = int(self.slots.robot[a]), int(self.slots.pos[a])
            rb, pb = int(self.slots.robot[b]), int(self.slots.pos[b])
            tail_a, tail_b = q[ra][pa:], q[rb][pb:]
            qa, qb = q[ra][:pa] + tail_b, q[rb][:pb] + tail_a
            if len(set(qa)) != len(qa) or len(set(qb)) != len(qb):
                return None
            # the tails' first tasks define the move: those may not go back for a while
            moved = [
                (q[0], r_from, r_to)
                for q, r_from, r_to in ((tail_a, ra, rb), (tail_b, rb, ra))
                if q
            ]
            return {ra: qa, rb: qb}, moved
        if kind is MoveKind.RELOCATE:
            t, ra, pa = (
                int(self.visits.task[a]),
                int(self.visits.robot[a]),
                int(self.visits.pos[a]),
            )
            rb, pb = int(self.slots.robot[b]), int(self.slots.pos[b])
            if ra == rb:
                new = list(q[ra])
                del new[pa]
                new.insert(pb if pb <= pa else pb - 1, t)
                return {ra: new}, [(t, ra, ra)]
            qa, qb = list(q[ra]), list(q[rb])
            del qa[pa]
            qb.insert(pb, t)
            return {ra: qa, rb: qb}, [(t, ra, rb)]
        t1, r1, p1 = (
            int(self.visits.task[a]),
            int(self.visits.robot[a]),
            int(self.visits.pos[a]),
        )
        t2, r2, p2 = (
            int(self.visits.task[b]),
            int(self.visits.robot[b]),
            int(self.visits.pos[b]),
        )
        qa, qb = list(q[r1]), list(q[r2])
        qa[p1], qb[p2] = t2, t1
        return {r1: qa, r2: qb}, [(t1, r1, r2), (t2, r2, r1)]

    def step(
        self,
        sched: Schedule,
        objective: Objective,
        tabu_until: np.ndarray | None,
        it: int,
        best: float,
        candidates: int,
        extra: int,
        improving_only: bool = False,
    ) -> list[tuple[int, int, int]]:
        """Apply one iteration's moves to ``sched`` and return them (empty: none).

        With ``improving_only`` (local search) the scan goes on past ``candidates``
        until an improving move turns up, and stops the search if none does.
        """
        now = _score(sched.objectives, objective, self.n)
        if objective is Objective.LATENESS:
            self.w = self._lateness_weights(sched)
        self._arrays(sched)
        reloc, r_valid, swap, s_valid, tails, t_valid = self._price(sched, objective)
        R = self.rows
        tR, rR = self.visits.task[R], self.visits.robot[R]
        A = self.tail_rows
        if tabu_until is not None:
            r_tabu = tabu_until[tR][:, self.slots.robot] > it
            s_tabu = (it < tabu_until[self.visits.task][:, rR].T) | (
                tabu_until[tR][:, self.visits.robot] > it
            )
            padded = np.vstack(
                [tabu_until, np.zeros((1, self.n), dtype=tabu_until.dtype)]
            )
            t_tabu = (it < padded[self.slots.before][:, self.slots.robot[A]].T) | (
                padded[self.slots.before[A]][:, self.slots.robot] > it
            )
        else:
            r_tabu = np.zeros_like(r_valid)
            s_tabu = np.zeros_like(s_valid)
            t_tabu = np.zeros_like(t_valid)
        aspire_r, aspire_s = reloc < best - _EPS, swap < best - _EPS
        r_ok = r_valid & (~r_tabu | aspire_r)
        s_ok = s_valid & (~s_tabu | aspire_s)
        t_ok = t_valid & (~t_tabu | (tails < best - _EPS))
        flat = np.concatenate(
            [
                np.where(r_ok, reloc, np.inf).ravel(),
                np.where(s_ok, swap, np.inf).ravel(),
                np.where(t_ok, tails, np.inf).ravel(),
            ]
        )
        n_reloc = reloc.size
        n_swap = n_reloc + swap.size
        S, M = reloc.shape[1], len(self.visits.task)
        finite = int(np.isfinite(flat).sum())
        if finite == 0:
            return []
        pool = min(finite, 4 * candidates + 4 * extra)
        idx = (
            np.argpartition(flat, pool - 1)[:pool]
            if pool < flat.size
            else np.arange(flat.size)
        )
        idx = idx[np.argsort(flat[idx], kind="stable")]
        idx = idx[np.isfinite(flat[idx])]

        def decode(i: int) -> tuple[MoveKind, int, int, bool]:
            if i < n_reloc:
                a, b = divmod(i, S)
                return MoveKind.RELOCATE, int(R[a]), b, bool(r_tabu[a, b])
            if i < n_swap:
                a, b = divmod(i - n_reloc, M)
                return MoveKind.SWAP, int(R[a]), b, bool(s_tabu[a, b])
            a, b = divmod(i - n_swap, S)
            return MoveKind.TAILS, int(A[a]), b, bool(t_tabu[a, b])

        chosen = None
        evaluated = scanned = 0
        for i in idx:
            if evaluated >= candidates and (
                not improving_only or (chosen is not None and chosen[0] < now - _EPS)
            ):
                break
            scanned += 1
            kind, a, b, is_tabu = decode(int(i))
            move = self._changes(sched, kind, a, b)
            if move is None:
                continue
            changes, tabu_moves = move
            obj = sched.evaluate(changes)
            if obj is None:
                repaired = self._repair(sched, changes, tabu_moves)
                if repaired is None:
                    continue
                changes = repaired
                obj = sched.evaluate(changes)
                if obj is None:
                    continue
            evaluated += 1
            v = _score(obj, objective, self.n)
            if is_tabu and v >= best - _EPS:
                continue
            if chosen is None or v < chosen[0] - _EPS:
                chosen = (v, changes, tabu_moves)
        if chosen is None or (improving_only and chosen[0] >= now - _EPS):
            return []
        value, changes, applied = chosen
        used = set(changes)
        sched.apply(changes)
        current = value
        done = 0
        tries = 0
        for i in idx[scanned:] if extra else ():
            if done >= extra or tries >= 2 * extra:
                break
            kind, a, b, is_tabu = decode(int(i))
            if is_tabu or flat[i] >= current - _EPS:
                continue
            ra = int(
                self.slots.robot[a] if kind is MoveKind.TAILS else self.visits.robot[a]
            )
            rb = int(
                self.visits.robot[b] if kind is MoveKind.SWAP else self.slots.robot[b]
            )
            if ra in used or rb in used:
                continue
            move = self._changes(sched, kind, a, b)
            if move is None:
                continue
            changes, tabu_moves = move
            if used.intersection(changes):
                continue
            tries += 1
            obj = sched.evaluate(changes)
            if obj is None or _score(obj, objective, self.n) >= current - _EPS:
                continue
            sched.apply(changes)
            current = _score(obj, objective, self.n)
            used.update(changes)
            applied = applied + tabu_moves
            done += 1
        return applied

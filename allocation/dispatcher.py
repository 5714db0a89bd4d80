"""The two-level dispatcher (thesis §3.2) and the static allocation it runs.

Level 1: a task at or above the urgent threshold is auctioned at once by CNP among the
robots online now, each bidding from the point where its started work ends; the winners
take it before their queued work. Level 2: every batch period, the pool of other tasks
is allocated in one static batch from the ends of the robots' queues, by CNP, Tabu
seeded by CNP, or ``auto``, which searches only while the predicted gain pays for the
compute it costs (Eq. 3.5-3.8, the trade-off of Fig. 3.16). Tasks a robot has
started are never taken from it.

A task with a deadline is urgent by its slack as well as its priority: once less
than ``urgent_slack_s`` would be left after its carry, it is auctioned at once. By
default (``objective`` and ``replan_queued`` ``"auto"``) deadlines also count without
being asked: a batch or auction that holds a task with a deadline minimises lateness,
and the batch allocates queued work again with the pool, as it does when a robot
stands idle while others have work queued. With
an energy model, robots report their state of charge (``set_charge``) and are given
only work they can finish and still reach a charger with the reserve; work nobody
can afford waits in the pool.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from allocation import _kernel
from allocation.bound import lower_bound
from allocation.contract_net import Award, CNPResult, contract_net
from allocation.cost import Problem, QueueCosts
from allocation.energy import EnergyBudget, EnergyModel
from allocation.errors import InfeasibleTask, InvalidInput, InvalidPlan
from allocation.oracle import TravelTimeOracle
from allocation.problem import Objective, Objectives, Plan, Robot, Task, _point
from allocation.ruin import Recreate
from allocation.schedule import Schedule
from allocation.stop import (
    FirstOf,
    MaxIterations,
    MaxRuntime,
    NetGain,
    OutOfReach,
    SearchState,
)
from allocation.tabu_search import SearchResult, default_stop, tabu_search

_PROBE_ITERATIONS = 10  # the short search whose gain predicts the rest's (Eq. 3.8)
# a re-plan that must beat the kept queues is judged by its rate of gain from this
# many iterations on (ten took the whole 0.2 s budget on a busy floor's batch)
_REACH_ITERATIONS = 3
_BOUND_MAX_TASKS = 400  # above this the lower bound costs more than a batch should
# regret is weighed among this many of the new tasks at a time when the queued work
# is priced in place (all 200 of a floor's tasks at once took 6 s, regret over all)
_KEPT_WINDOW = 8
# past this many new tasks they are auctioned, not inserted by regret (3 ms a task:
# half a second for a busy floor's first batch, whose search then started from CNP)
_KEPT_INSERTED = 32

__all__ = [
    "AllocationResult",
    "Decision",
    "Dispatcher",
    "DispatcherParams",
    "Method",
    "Quote",
    "allocate",
]

Method = Literal["cnp", "tabu", "auto"]
Point = tuple[float, float]
Auto = Literal["auto"]


@dataclass(frozen=True)
class AllocationResult:
    """A static allocation: the plan, its objectives, CNP's on the same input, and why.

    ``method`` is what produced the plan (``auto`` resolves to ``cnp`` or ``tabu``).
    ``bound_s``: a lower bound on the objective over every plan (None where it is not
    computed: an energy budget, or more than ``_BOUND_MAX_TASKS`` tasks), so the plan
    is at most ``gap`` above optimal.
    """

    plan: Plan
    objective: Objective
    objectives: Objectives
    cnp_objectives: Objectives
    method: str
    compute_s: float
    iterations: int
    awards: tuple[Award, ...]
    reason: str
    bound_s: float | None = None

    @property
    def gap(self) -> float | None:
        """How far above the lower bound the plan is, as a fraction (None: no bound)."""
        if self.bound_s is None:
            return None
        value = self.objectives.of(self.objective)
        if self.bound_s <= 0:
            return 0.0 if value <= 1e-9 else None
        return max(0.0, value / self.bound_s - 1.0)


def _bound(problem: Problem, objective: Objective) -> float | None:
    """A lower bound on ``objective`` over every plan of ``problem``, or None where
    it is not computed (an energy budget; no tasks, or more than
    ``_BOUND_MAX_TASKS``)."""
    if problem.energy is not None or not 0 < len(problem.tasks) <= _BOUND_MAX_TASKS:
        return None
    return lower_bound(problem, objective)


def _with_bound(res: AllocationResult, bound: float | None) -> AllocationResult:
    """``res`` with the lower bound on its objective, and the gap in its reason."""
    if bound is None:
        return res
    res = replace(res, bound_s=bound)
    gap = res.gap
    if gap is None:
        return res
    return replace(
        res,
        reason=f"{res.reason}; at most {100 * gap:.1f}% above optimal "
        f"(lower bound {bound:.1f} s)",
    )


def _result(
    cnp: CNPResult,
    objective: Objective,
    plan: Plan,
    objectives: Objectives,
    method: str,
    compute_s: float,
    iterations: int,
    reason: str,
) -> AllocationResult:
    """``plan`` as the allocation, with CNP's objectives and awards beside it."""
    return AllocationResult(
        plan,
        objective,
        objectives,
        cnp.objectives,
        method,
        compute_s,
        iterations,
        cnp.awards,
        reason,
    )


def _cnp_result(
    cnp: CNPResult, objective: Objective, compute_s: float, iterations: int, reason: str
) -> AllocationResult:
    """CNP's plan as the allocation, with what was spent deciding on it."""
    return _result(
        cnp, objective, cnp.plan, cnp.objectives, "cnp", compute_s, iterations, reason
    )


def _start_result(
    start: Schedule,
    cnp: CNPResult,
    objective: Objective,
    compute_s: float,
    iterations: int,
    reason: str,
) -> AllocationResult:
    """A given start plan (not CNP's) as the allocation, CNP's objectives beside it."""
    plan, objectives = start.plan(), start.objectives
    return _result(
        cnp, objective, plan, objectives, "kept", compute_s, iterations, reason
    )


def allocate(
    problem: Problem,
    method: Method = "auto",
    objective: Objective | str = Objective.COMPLETION,
    time_budget_s: float = 0.5,
    seed: int = 0,
    initial: Sequence[Sequence[int]] | None = None,
    need: float = 0.0,
) -> AllocationResult:
    """Allocate every task of ``problem`` by ``method`` under ``objective``.

    ``tabu`` searches from the CNP plan until its stopping rule or the time budget.
    ``auto`` first runs a short probe of the search: if what it saved does not exceed
    the compute it took (Eq. 3.8), CNP's plan is returned; otherwise Tabu runs on while
    each window of search saves more seconds of objective than it spends. The result
    carries a lower bound on the objective and says how far above it the plan is.

    ``initial``: queues (task indices per robot) the search starts from instead of
    CNP's plan where they cost less, such as the work queued before this batch.
    ``need``: the least saving over ``initial`` a plan must bring to be used; ``auto``
    stops once its rate of gain says it would not get there within the budget, and
    returns its start.
    """
    start = None if initial is None else Schedule(problem, initial)
    objective = Objective(objective)
    bound = _bound(problem, objective)
    res = _allocate(problem, method, objective, time_budget_s, seed, start, need, bound)
    return _with_bound(res, bound)


def _allocate(
    problem: Problem,
    method: Method,
    objective: Objective,
    time_budget_s: float,
    seed: int,
    initial: Schedule | None = None,
    need: float = 0.0,
    bound: float | None = None,
) -> AllocationResult:
    """:func:`allocate` without the bound in the result; ``initial`` already
    scheduled. Under ``auto`` a start that meets ``bound`` is optimal: no search
    runs."""
    if method not in ("cnp", "tabu", "auto"):
        raise InvalidInput(f"method: must be cnp, tabu or auto, not {method!r}")
    if not (time_budget_s >= 0 and math.isfinite(time_budget_s)):
        raise InvalidInput("time_budget_s: must be finite and >= 0")
    if not (need >= 0 and math.isfinite(need)):
        raise InvalidInput("need: must be finite and >= 0")
    cnp = contract_net(problem, objective)
    if method == "cnp" or not problem.tasks:
        return _cnp_result(cnp, objective, cnp.compute_s, 0, "CNP as asked")
    start, named = cnp.schedule, "CNP"
    if initial is not None and initial.objectives.of(objective) < cnp.objectives.of(
        objective
    ):
        start, named = initial, "the queues as they were"
    base = start.objectives.of(objective)
    if initial is not None and start is not initial:
        # CNP's plan already saves part of what a plan must save over ``initial``
        need = max(0.0, need - (initial.objectives.of(objective) - base))
    optimal = bound is not None and base <= bound + 1e-9 * max(1.0, abs(bound))
    if method == "auto" and optimal:
        note = f"{named}'s plan meets the lower bound: optimal, no search"
        spent = cnp.compute_s
        if start is cnp.schedule:
            return _cnp_result(cnp, objective, spent, 0, note)
        return _start_result(start, cnp, objective, spent, 0, note)
    if method == "tabu":
        res = tabu_search(
            problem,
            objective,
            start.queues,
            stop=default_stop(time_budget_s),
            seed=seed,
        )
        return _result(
            cnp,
            objective,
            res.plan,
            res.objectives,
            "tabu",
            cnp.compute_s + res.compute_s,
            res.iterations,
            f"Tabu from {named}: {base - res.objectives.of(objective):.1f} s "
            f"better in {res.compute_s * 1e3:.1f} ms",
        )
    early = (  # a start the search must beat by ``need``: judged from a few steps
        (OutOfReach(base, need, time_budget_s, min_iterations=_REACH_ITERATIONS),)
        if need > 0
        else ()
    )
    probe = tabu_search(
        problem,
        objective,
        start.queues,
        stop=FirstOf(
            MaxIterations(_PROBE_ITERATIONS), MaxRuntime(time_budget_s), *early
        ),
        seed=seed,
    )
    gain = base - probe.objectives.of(objective)
    spent = cnp.compute_s + probe.compute_s
    reach = OutOfReach(base, need, time_budget_s, probe.compute_s)
    if gain <= probe.compute_s or reach(_after(probe, objective)):
        why = (
            f"{gain:.3f} s for {probe.compute_s * 1e3:.1f} ms of compute (Eq. 3.8)"
            if gain <= probe.compute_s
            else f"{gain:.1f} s for {probe.compute_s * 1e3:.1f} ms, at a rate that "
            f"would not save the {need:.1f} s needed within the budget"
        )
        note = f"auto: {probe.iterations} search iterations saved {why}"
        if start is cnp.schedule:
            return _cnp_result(cnp, objective, spent, probe.iterations, note)
        return _start_result(start, cnp, objective, spent, probe.iterations, note)
    stop = FirstOf(
        NetGain(window_s=max(0.02, probe.compute_s)),
        default_stop(max(0.0, time_budget_s - probe.compute_s)),
        *((reach,) if need > 0 else ()),
    )
    res = tabu_search(problem, objective, probe.schedule.queues, stop=stop, seed=seed)
    total = base - res.objectives.of(objective)
    frm = "" if start is cnp.schedule else f" from {named}"
    return _result(
        cnp,
        objective,
        res.plan,
        res.objectives,
        "tabu",
        spent + res.compute_s,
        probe.iterations + res.iterations,
        f"auto: search{frm} saved {total:.1f} s for "
        f"{(probe.compute_s + res.compute_s) * 1e3:.1f} ms (Eq. 3.8)",
    )


def _after(res: SearchResult, objective: Objective) -> SearchState:
    """What a stopping rule that already counts ``res``' compute sees at its end."""
    best = res.objectives.of(objective)
    return SearchState(res.iterations, 0.0, best, best, 0)


AUCTION_SHORTLIST = 8
"""Robots a one-robot urgent auction prices in full (:meth:`Dispatcher._shortlist`)."""


@dataclass(frozen=True)
class DispatcherParams:
    """Knobs of the two-level dispatcher (thesis §3.2).

    ``objective``: what allocation minimises; ``"auto"`` is ``lateness`` for work
    that holds a task with a deadline and ``completion`` otherwise.
    ``replan_queued``: each batch allocates the robots' queued, unstarted work
    again together with the pool (a task due soon can then go ahead of work queued
    before it), as long as both fit in ``max_batch``; ``"auto"`` does so when the
    pool or the queues hold a task with a deadline, or when a robot stands idle
    beside queued work (a batch then runs with an empty pool too, and changes
    nothing unless an idle robot is given work). Work booked with :meth:`assign`
    is never moved. ``queue_move_gain``: a re-plan moves queued work only if it
    saves more than this share of the objective over keeping the queues as they
    were (the pool's new tasks inserted where they cost least); plans of equal
    cost would otherwise shuffle queued tasks between robots at every batch.
    """

    urgent_threshold: int = 80
    batch_period_s: float = 5.0
    method: Method = "auto"
    objective: Objective | str = "auto"
    time_budget_s: float = 0.2
    seed: int = 0
    max_batch: int = 200
    urgent_slack_s: float = 120.0
    replan_queued: bool | Auto = "auto"
    queue_move_gain: float = 0.01

    def __post_init__(self) -> None:
        if not 0 <= self.urgent_threshold <= 101:
            raise InvalidInput("urgent_threshold: must be between 0 and 101")
        if not (self.batch_period_s > 0 and math.isfinite(self.batch_period_s)):
            raise InvalidInput("batch_period_s: must be a positive number")
        if self.method not in ("cnp", "tabu", "auto"):
            raise InvalidInput("method: must be cnp, tabu or auto")
        if not (self.time_budget_s >= 0 and math.isfinite(self.time_budget_s)):
            raise InvalidInput("time_budget_s: must be finite and >= 0")
        if self.max_batch < 1:
            raise InvalidInput("max_batch: must be at least 1")
        if not (self.urgent_slack_s >= 0 and math.isfinite(self.urgent_slack_s)):
            raise InvalidInput("urgent_slack_s: must be finite and >= 0")
        if self.objective != "auto":
            try:
                object.__setattr__(self, "objective", Objective(self.objective))
            except ValueError:
                names = ", ".join(o.value for o in Objective)
                raise InvalidInput(
                    f"objective: must be auto, {names}, not {self.objective!r}"
                ) from None
        if self.replan_queued not in (True, False, "auto"):
            raise InvalidInput("replan_queued: must be true, false or auto")
        if not 0 <= self.queue_move_gain < 1:
            raise InvalidInput("queue_move_gain: must be at least 0 and below 1")

    def objective_for(self, tasks: Sequence[Task]) -> Objective:
        """The objective allocating ``tasks`` minimises (``auto`` resolved)."""
        if isinstance(self.objective, Objective):
            return self.objective
        due = any(t.deadline is not None for t in tasks)
        return Objective.LATENESS if due else Objective.COMPLETION


@dataclass(frozen=True)
class Quote:
    """What a task would take: its robots, when it would start and finish (s, the
    caller's clock), and the robot-seconds of travel it would cost."""

    robots: tuple[str, ...]
    start: float
    finish: float
    travel: float


@dataclass(frozen=True)
class Decision:
    """One allocation decision: level, method, what went where, its cost, and why."""

    level: int
    time: float
    method: str
    assignments: Mapping[str, tuple[str, ...]]
    objectives: Objectives
    cnp_objectives: Objectives
    compute_s: float
    awards: tuple[Award, ...]
    reason: str
    objective: Objective = Objective.COMPLETION


@dataclass
class _RobotState:
    position: Point
    available_at: float
    online: bool = True
    queue: list[str] = field(default_factory=list)
    active: str | None = None
    soc: float = 1.0
    teams: bool = True  # it may join a team


class Dispatcher:
    """Owns robots' queues and the pool; the runtime reports what robots do.

    ``submit`` and ``tick`` allocate; ``start``, ``finish``, ``abort``, ``set_offline``
    and ``set_online`` keep the dispatcher's view of the fleet true. Times are the
    caller's clock in seconds. ``energy`` and ``chargers``: the batteries' model and
    where robots charge (None: batteries never run down).
    """

    def __init__(
        self,
        robots: Sequence[Robot],
        oracle: TravelTimeOracle,
        params: DispatcherParams | None = None,
        energy: EnergyModel | None = None,
        chargers: Sequence[Point] = (),
    ) -> None:
        _kernel.warm()  # compiled (or loaded) now, not in the first batch
        self.params = params or DispatcherParams()
        self.oracle = oracle
        self.energy = energy
        self.chargers: tuple[Point, ...] = tuple(chargers)
        self.pace = 1.0
        self._robots = {
            r.id: _RobotState(r.position, r.available_at, teams=r.teams) for r in robots
        }
        if len(self._robots) != len(robots):
            raise InvalidInput("robots: ids must be unique")
        self._tasks: dict[str, Task] = {}
        self._holders: dict[str, list[str]] = {}
        self._pool: list[str] = []
        self._legs: dict[tuple[float, float, float, float], float] = {}
        self._next_batch = -math.inf
        self._next_slack = -math.inf  # pooled tasks' slack is checked once a second
        self._starved: set[str] = set()
        self._pinned: set[str] = set()  # booked on robots the client named
        self._retry_at: dict[str, float] = {}  # an auction nobody could afford

    # -- views -------------------------------------------------------------------

    @property
    def pool(self) -> tuple[str, ...]:
        """Ids of tasks waiting for the next batch, in arrival order."""
        return tuple(self._pool)

    @property
    def starved(self) -> tuple[str, ...]:
        """Pooled tasks the last batch left because no robot had the charge."""
        return tuple(t for t in self._pool if t in self._starved)

    def queue(self, robot_id: str) -> tuple[str, ...]:
        """Tasks assigned to ``robot_id`` and not started, in order."""
        return tuple(self._state(robot_id).queue)

    def active(self, robot_id: str) -> str | None:
        """The task ``robot_id`` has started, if any."""
        return self._state(robot_id).active

    def robots_of(self, task_id: str) -> tuple[str, ...]:
        """Robots holding ``task_id`` (queued or started); empty while it is pooled."""
        return tuple(self._holders.get(task_id, ()))

    def next_task(self, robot_id: str) -> str | None:
        """The head of the robot's queue when it has nothing started, else None."""
        st = self._state(robot_id)
        return st.queue[0] if st.online and st.active is None and st.queue else None

    def online(self) -> list[str]:
        """Ids of robots online."""
        return [rid for rid, st in self._robots.items() if st.online]

    def _state(self, robot_id: str) -> _RobotState:
        try:
            return self._robots[robot_id]
        except KeyError:
            raise InvalidInput(f"robot: unknown id {robot_id!r}") from None

    # -- allocation --------------------------------------------------------------

    def submit(self, task: Task, now: float) -> Decision | None:
        """Take a new task: urgent ones are auctioned now, others wait for the batch."""
        if task.id in self._tasks:
            raise InvalidInput(f"task {task.id!r}: already submitted")
        if task.robots_required > len(self._robots):
            raise InfeasibleTask(
                task.id,
                f"needs {task.robots_required} robots but the "
                f"fleet has {len(self._robots)}",
            )
        self._tasks[task.id] = task
        return self._route(task.id, now)

    def set_charge(self, robot_id: str, soc: float) -> None:
        """The robot's state of charge now, in [0, 1]."""
        if not 0.0 <= soc <= 1.0:
            raise InvalidInput(f"robot {robot_id!r}: charge must lie in [0, 1]")
        self._state(robot_id).soc = float(soc)

    def set_chargers(self, chargers: Sequence[Point]) -> None:
        """The chargers in service (one went offline or came back)."""
        self.chargers = tuple(chargers)

    def set_pace(self, factor: float) -> None:
        """How much longer than the oracle's times work takes now (congestion): a
        deadline is planned as if it were that much nearer."""
        if not (factor > 0 and math.isfinite(factor)):
            raise InvalidInput("pace: must be a positive number")
        self.pace = float(factor)

    def slack(self, task: Task, now: float) -> float:
        """Seconds to spare, in the oracle's time, if ``task`` were picked up now:
        its time to the deadline at the current pace, less its carry (inf
        without a deadline)."""
        if task.deadline is None:
            return math.inf
        carry = self._leg(task.pickup, task.dropoff)
        return (task.deadline - now) / self.pace - carry

    def _planned(self, task: Task, now: float) -> Task:
        """``task`` as plans see it: its deadline nearer by the pace."""
        if task.deadline is None or self.pace == 1.0:
            return task
        return replace(task, deadline=now + (task.deadline - now) / self.pace)

    def _leg(self, a: Point, b: Point) -> float:
        key = (a[0], a[1], b[0], b[1])
        t = self._legs.get(key)
        if t is None:
            t = self._legs[key] = float(self.oracle.times([a], [b])[0, 0])
        return t

    def _urgent(self, task: Task, now: float) -> bool:
        return (
            task.priority >= self.params.urgent_threshold
            or self.slack(task, now) < self.params.urgent_slack_s
        )

    def _route(self, task_id: str, now: float) -> Decision | None:
        task = self._tasks[task_id]
        if self._urgent(task, now) and task.robots_required <= len(self.online()):
            decision = self._auction(task, now)
            if decision is not None:
                return decision
        self._pool.append(task_id)
        return None

    def _free_robots(self, ids: list[str], now: float) -> list[Robot]:
        """The robots ``ids`` as the allocator sees them, free after started work."""
        return [
            Robot(
                rid,
                self._robots[rid].position,
                max(now, self._robots[rid].available_at),
                self._robots[rid].teams,
            )
            for rid in ids
        ]

    def _auction(self, task: Task, now: float) -> Decision | None:
        """Level 1: CNP among the online robots, ahead of their queued work; None
        when no robot (or team) has the charge for it."""
        ids = self.online()
        objective = self.params.objective_for([task])
        if self.energy is None and task.robots_required == 1:
            ids = self._shortlist(ids, task, objective, now)
        robots = self._free_robots(ids, now)
        energy = None
        if self.energy is not None:
            # it goes before queued work, which must still fit after it
            ends = self._queue_ends(ids, now)
            energy = self._budget(robots, [task], ends)
        problem = Problem.build(robots, [self._planned(task, now)], self.oracle, energy)
        res = contract_net(problem, objective)
        winners = res.plan.robots_of(task.id)
        if not winners:
            return None
        for rid in winners:
            self._robots[rid].queue.insert(0, task.id)
        self._holders[task.id] = list(winners)
        why = (
            f"priority {task.priority} >= {self.params.urgent_threshold}"
            if task.priority >= self.params.urgent_threshold
            else f"{self.slack(task, now):.0f} s of slack to its deadline"
        )
        return Decision(
            1,
            now,
            "cnp",
            {task.id: winners},
            res.objectives,
            res.objectives,
            res.compute_s,
            res.awards,
            f"urgent: {why}, auctioned at once{self._alone_note({task.id: winners})}",
            objective,
        )

    def _alone_note(self, assignments: Mapping[str, Sequence[str]]) -> str:
        """What an explanation says of robots that work alone when it places a
        team task: they were left out of its team."""
        if not any(len(r) > 1 for r in assignments.values()):
            return ""
        alone = [rid for rid, st in self._robots.items() if not st.teams]
        if not alone:
            return ""
        return f"; {', '.join(alone)} work alone, so no team includes them"

    def _shortlist(
        self, ids: list[str], task: Task, objective: Objective, now: float
    ) -> list[str]:
        """The robots that can win a one-robot auction: those whose bid key (the
        arrival at the pickup, or for ``travel`` the drive there) is among the
        ``AUCTION_SHORTLIST`` best, ties kept, in fleet order. CNP's bid for one
        robot grows with that key alone, so the winner, the runner-up and the
        objectives are what the whole fleet's auction gives; the auction's cost
        then grows with the work, not the fleet. ``makespan`` bids also weigh
        the queues' ends: that auction keeps every robot."""
        if len(ids) <= AUCTION_SHORTLIST or objective is Objective.MAKESPAN:
            return ids
        robots = self._robots
        states = [robots[rid] for rid in ids]
        where = [s.position for s in states]
        drive = np.asarray(self.oracle.times(where, [task.pickup]), dtype=float)[:, 0]
        key = drive
        if objective is not Objective.TRAVEL:
            free = np.fromiter((s.available_at for s in states), float, len(states))
            key = drive + np.maximum(now, free)
        cut = np.partition(key, AUCTION_SHORTLIST - 1)[AUCTION_SHORTLIST - 1]
        return [ids[k] for k in np.flatnonzero(key <= cut).tolist()]

    def _budget(
        self,
        robots: Sequence[Robot],
        tasks: Sequence[Task],
        ends: Mapping[str, tuple[Point, float, float]],
    ) -> EnergyBudget:
        """What each robot may spend on new work after what it holds: its charge
        above the reserve, less its started and queued work. Work is priced at
        free-flow times; it takes ``pace`` times longer, so what may be spent is
        scaled down by the pace."""
        model = self.energy
        assert model is not None
        budget = [
            model.usable_wh(self._robots[r.id].soc) / max(1.0, self.pace)
            - ends[r.id][2]
            for r in robots
        ]
        return EnergyBudget.of(
            model,
            budget,
            [t.dropoff for t in tasks],
            [r.position for r in robots],
            self.chargers,
            self.oracle,
        )

    def assign(self, task: Task, now: float, robots: Sequence[str]) -> Decision:
        """Book ``task`` on the named robots (the client chose them), after their
        started work: before queued work if urgent, else after it."""
        if task.id in self._tasks:
            raise InvalidInput(f"task {task.id!r}: already submitted")
        ids = list(dict.fromkeys(robots))
        if len(ids) != task.robots_required:
            raise InvalidInput(
                f"assign_to: names {len(ids)} robots but the task needs "
                f"{task.robots_required}"
            )
        for rid in ids:
            if not self._state(rid).online:
                raise InvalidInput(f"assign_to: robot {rid!r} is offline")
            if len(ids) > 1 and not self._state(rid).teams:
                raise InvalidInput(
                    f"assign_to: robot {rid!r} works alone and cannot join a team"
                )
        self._tasks[task.id] = task
        urgent = task.priority >= self.params.urgent_threshold
        for rid in ids:
            q = self._robots[rid].queue
            if urgent:
                q.insert(0, task.id)
            else:
                q.append(task.id)
        self._holders[task.id] = ids
        self._pinned.add(task.id)
        return Decision(
            0,
            now,
            "assigned",
            {task.id: tuple(ids)},
            Objectives(0.0, 0.0, 0.0),
            Objectives(0.0, 0.0, 0.0),
            0.0,
            (),
            "assign_to: the client named the robots",
        )

    def quote(self, task: Task, now: float) -> Quote:
        """Who would take ``task`` now and when it would finish, booking nothing:
        the auction of level 1 run from the ends of the robots' queues."""
        ids = self.online()
        if task.robots_required > len(ids):
            raise InfeasibleTask(
                task.id,
                f"needs {task.robots_required} robots but {len(ids)} are online",
            )
        ends = self._queue_ends(ids, now)
        robots = [
            Robot(rid, ends[rid][0], ends[rid][1], self._robots[rid].teams)
            for rid in ids
        ]
        problem = Problem.build(robots, [task], self.oracle)
        res = contract_net(problem, self.params.objective_for([task]))
        winners = res.plan.robots_of(task.id)
        carry = float(self.oracle.times([task.pickup], [task.dropoff])[0, 0])
        arrive = self.oracle.times([ends[r][0] for r in winners], [task.pickup])[:, 0]
        start = max(
            float(ends[r][1]) + float(a) for r, a in zip(winners, arrive, strict=True)
        )
        travel = float(arrive.sum()) + carry * len(winners)
        return Quote(tuple(winners), start, start + carry, travel)

    def forget(self, task_id: str) -> None:
        """Drop an ended task (no robot holds it) from memory."""
        if task_id not in self._holders and task_id not in self._pool:
            self._tasks.pop(task_id, None)
            self._pinned.discard(task_id)
            self._retry_at.pop(task_id, None)

    def tick(self, now: float) -> Decision | None:
        """Run the level-2 batch if its period has passed and the pool holds work."""
        for tid in list(self._pool) if now >= self._next_slack else ():
            self._next_slack = now + 1.0
            task = self._tasks[tid]
            if (
                task.deadline is not None
                and self._retry_at.get(tid, -math.inf) <= now
                and self.slack(task, now) < self.params.urgent_slack_s
                and task.robots_required <= len(self.online())
            ):
                self._pool.remove(tid)
                decision = self._auction(task, now)
                if decision is not None:
                    self._retry_at.pop(tid, None)
                    return decision
                # nobody has the charge: not again before robots have charged a
                # while (each auction prices the whole fleet's queues)
                self._retry_at[tid] = now + self.params.batch_period_s
                self._pool.append(tid)
        if now < self._next_batch:
            return None
        self._next_batch = now + self.params.batch_period_s
        return self.batch(now)

    def batch(self, now: float) -> Decision | None:
        """Allocate the pool now, from the ends of the online robots' queues."""
        ids = self.online()
        todo = [t for t in self._pool if self._tasks[t].robots_required <= len(ids)]
        idle = (
            self._idle_beside_work(ids, now)
            if self.params.replan_queued is not False
            else set()
        )
        if not ids or not (todo or idle):
            return None
        if len(todo) > self.params.max_batch:
            # the most urgent, then the oldest; the rest wait for the next batch
            order = {t: k for k, t in enumerate(self._pool)}
            todo = sorted(todo, key=lambda t: (-self._tasks[t].priority, order[t]))
            todo = todo[: self.params.max_batch]
        before: dict[str, tuple[str, ...]] = {}
        queued = self._movable(ids)
        held = [self._tasks[t] for t in todo + queued]
        objective = self.params.objective_for(held)
        replan = self.params.replan_queued
        if replan == "auto":
            replan = bool(idle) or any(t.deadline is not None for t in held)
        saved = {rid: list(self._robots[rid].queue) for rid in ids}
        if replan and queued and len(queued) + len(todo) <= self.params.max_batch:
            for tid in queued:
                before[tid] = tuple(self._holders.get(tid, ()))
            for rid in ids:  # what the client booked on named robots stays
                q = self._robots[rid].queue
                q[:] = [t for t in q if t in self._pinned]
            todo = queued + todo
        ends = self._queue_ends(ids, now)
        robots = [
            Robot(rid, ends[rid][0], ends[rid][1], self._robots[rid].teams)
            for rid in ids
        ]
        tasks = [self._planned(self._tasks[t], now) for t in todo]
        energy = self._budget(robots, tasks, ends) if self.energy is not None else None
        problem = Problem.build(robots, tasks, self.oracle, energy)
        kept = (
            self._kept(problem, objective, saved, before)
            if before and energy is None
            else None
        )
        # what a re-plan must save over the kept queues to move queued work
        need = (
            0.0
            if kept is None
            else kept.objectives.of(objective) * self.params.queue_move_gain
        )
        res = allocate(
            problem,
            self.params.method,
            objective,
            self.params.time_budget_s,
            self.params.seed,
            None if kept is None else kept.queues,
            need,
        )
        queues = {rid: list(res.plan.queue(rid)) for rid in ids}
        if kept is not None and not (
            res.objectives.of(objective) < kept.objectives.of(objective) - need
        ):
            # the queued work stays where it was: moving it saves too little
            queues = {
                r.id: [problem.tasks[k].id for k in kept.queues[i]]
                for i, r in enumerate(problem.robots)
            }
        assignments: dict[str, list[str]] = {}
        for rid in ids:
            for tid in queues[rid]:
                self._robots[rid].queue.append(tid)
                assignments.setdefault(tid, []).append(rid)
        for tid, holders in before.items():
            if tid not in assignments:  # unaffordable now: it keeps its robots
                for rid in holders:
                    self._robots[rid].queue.append(tid)
                assignments[tid] = list(holders)
        for tid, rids in assignments.items():
            self._holders[tid] = rids
        changed = {
            t: tuple(r)
            for t, r in assignments.items()
            if t not in before or set(before[t]) != set(r)
        }
        if len(before) == len(todo) and not any(
            idle & set(r) for r in changed.values()
        ):
            # a batch only for the idle robots that gives them nothing: keep the
            # queues as they were, so ties do not move work between busy robots
            for rid, q in saved.items():
                self._robots[rid].queue[:] = q
            for tid, holders in before.items():
                self._holders[tid] = list(holders)
            return None
        taken = set(assignments)
        self._pool = [t for t in self._pool if t not in taken]
        self._starved = {t for t in todo if t not in taken}
        if not changed:
            return None  # nobody can afford any of it yet, or nothing moved
        reason = res.reason
        if self.params.objective == "auto" and objective is Objective.LATENESS:
            reason = f"deadlines in the batch: lateness objective; {reason}"
        if self.params.replan_queued == "auto" and before:
            why = "a robot stands idle" if idle else "deadlines"
            reason = f"{reason}; queued work planned again with the pool ({why})"
        reason += self._alone_note(changed)
        return Decision(
            2,
            now,
            res.method,
            changed,
            res.objectives,
            res.cnp_objectives,
            res.compute_s,
            res.awards,
            reason,
            objective,
        )

    def _kept(
        self,
        problem: Problem,
        objective: Objective,
        saved: dict[str, list[str]],
        before: dict[str, tuple[str, ...]],
    ) -> Schedule | None:
        """The queued work kept where it was: each robot's queue in its old order,
        the pool's new tasks inserted where they cost least, or past
        ``_KEPT_INSERTED`` of them auctioned by CNP from the queues' ends (None
        where that plan cannot be made). A re-plan is used only if it beats this
        by ``queue_move_gain``; the search starts from it where it beats CNP."""
        index = {t.id: k for k, t in enumerate(problem.tasks)}
        try:
            old_only = [
                [index[t] for t in saved[r.id] if t in before] for r in problem.robots
            ]
            sched = Schedule(problem, old_only, partial=True)
        except (InvalidPlan, KeyError):
            return None
        new = [k for k, t in enumerate(problem.tasks) if t.id not in before]
        if len(new) > _KEPT_INSERTED:
            # many new tasks: auctioned from the ends of the queues, as a batch
            # that does not plan queued work again allocates them
            return contract_net(problem, objective, initial=sched.queues).schedule
        if new and not Recreate(problem, objective).insert(
            sched, new, window=_KEPT_WINDOW
        ):
            return None
        try:
            return Schedule(problem, sched.queues)
        except InvalidPlan:
            return None

    def _movable(self, ids: list[str]) -> list[str]:
        """Queued, unstarted work of robots ``ids`` that a batch may move: all but
        what the client booked on robots it named."""
        return [
            t
            for t in dict.fromkeys(t for rid in ids for t in self._robots[rid].queue)
            if t not in self._pinned
        ]

    def _idle_beside_work(self, ids: list[str], now: float) -> set[str]:
        """The robots that stand free while another robot has work queued it has
        not started (that work may be better given away): with nothing queued, or
        with a team task next whose team-mate is still busy (the team's start
        slips with the slowest member's work, and the waiting robot's time may be
        better spent); empty when there is no such work."""
        if not self._movable(ids):
            return set()
        return {
            rid
            for rid in ids
            if (st := self._robots[rid]).active is None
            and st.available_at <= now
            and (not st.queue or self._waits_for_team(rid))
        }

    def _waits_for_team(self, robot_id: str) -> bool:
        """Whether the robot's next task is a team task, not booked on named robots,
        that a team-mate cannot start yet (busy, or other work queued first)."""
        tid = self._robots[robot_id].queue[0]
        if tid in self._pinned or self._tasks[tid].robots_required < 2:
            return False
        return any(
            (m := self._robots[h]).active is not None or m.queue[:1] != [tid]
            for h in self._holders.get(tid, ())
            if h != robot_id
        )

    def _queued(
        self, ids: list[str], robots: list[Robot]
    ) -> tuple[dict[str, int], Schedule] | None:
        """The queued (unstarted) work of robots ``ids`` as one schedule, and each
        queued task's index in it; None when nothing is queued. :class:`InvalidPlan`
        when a team task has a member missing from ``ids``."""
        queued = sorted({t for rid in ids for t in self._robots[rid].queue})
        if not queued:
            return None
        tasks = [self._tasks[t] for t in queued]
        index = {t: k for k, t in enumerate(queued)}
        queues = [[index[t] for t in self._robots[rid].queue] for rid in ids]
        # only the legs of the queues: a full matrix over every queued task grows
        # with the square of the backlog
        if len(self._legs) > 100_000:  # robots' positions make new keys each batch
            self._legs.clear()
        costs = QueueCosts.along(robots, tasks, queues, self.oracle, self._legs)
        energy = None
        if self.energy is not None:
            # the work alone: no drive to a charger after it, no budget to keep to
            energy = EnergyBudget(
                self.energy,
                np.full(len(robots), np.inf),
                np.zeros(len(tasks)),
                np.zeros(len(robots)),
            )
        problem = Problem(tuple(robots), tuple(tasks), costs, energy)
        return index, Schedule(problem, queues)

    def _queue_ends(
        self, ids: list[str], now: float
    ) -> dict[str, tuple[Point, float, float]]:
        """Where and when each robot finishes its queued work (estimated), and the
        energy (Wh) its started and queued work will still take (0 without an
        energy model)."""
        robots = self._free_robots(ids, now)
        started = {r.id: self._started_wh(r.id, now) for r in robots}
        got = self._queued(ids, robots)
        if got is None:
            return {r.id: (r.position, r.available_at, started[r.id]) for r in robots}
        _, sched = got
        out = {}
        for k, rid in enumerate(ids):
            q = self._robots[rid].queue
            pos = self._tasks[q[-1]].dropoff if q else robots[k].position
            out[rid] = (pos, sched.end[k], started[rid] + sched.energy_wh[k])
        return out

    def finish_estimates(self, now: float) -> dict[str, float]:
        """When each started or queued task should end, at free-flow speed (the
        caller's clock); pooled tasks have no estimate yet."""
        ids = self.online()
        out = {
            st.active: max(now, st.available_at)
            for st in (self._robots[r] for r in ids)
            if st.active is not None
        }
        try:
            got = self._queued(ids, self._free_robots(ids, now))
        except InvalidPlan:  # a team task with a member offline: no estimate
            return out
        if got is not None:
            index, sched = got
            for t, k in index.items():
                out[t] = sched.finish[k]
        return out

    def _started_wh(self, robot_id: str, now: float) -> float:
        """An upper bound on what the started task still costs the robot: carrying
        power until it is due to be free."""
        st = self._robots[robot_id]
        if self.energy is None or st.active is None:
            return 0.0
        return self.energy.carrying_w * max(0.0, st.available_at - now) / 3600.0

    # -- what the fleet reports --------------------------------------------------

    def start(
        self, task_id: str, now: float, positions: Mapping[str, Point] | None = None
    ) -> None:
        """The task's robots set off for it; it can no longer be reallocated.

        ``positions`` (where each robot is now) refines when they will be free.
        """
        holders = self._holders.get(task_id)
        if not holders:
            raise InvalidInput(f"task {task_id!r}: not assigned to any robot")
        for rid in holders:
            st = self._robots[rid]
            if st.active is not None or not st.queue or st.queue[0] != task_id:
                raise InvalidInput(
                    f"task {task_id!r}: robot {rid!r} cannot start it now"
                )
        task = self._tasks[task_id]
        pos = {
            rid: (positions or {}).get(rid, self._robots[rid].position)
            for rid in holders
        }
        arrive = self.oracle.times([pos[r] for r in holders], [task.pickup])[:, 0]
        carry = float(self.oracle.times([task.pickup], [task.dropoff])[0, 0])
        begin = max(
            max(now, self._robots[r].available_at) + float(a)
            for r, a in zip(holders, arrive, strict=True)
        )
        self._pinned.discard(task_id)  # started: no batch would move it now
        for rid in holders:
            st = self._robots[rid]
            st.queue.pop(0)
            st.active = task_id
            st.position = task.dropoff
            st.available_at = begin + carry

    def finish(self, task_id: str, now: float) -> None:
        """The task is done: its robots are free at its dropoff from ``now``."""
        task = self._tasks.get(task_id)
        if task is None:
            raise InvalidInput(f"task {task_id!r}: unknown")
        for rid in self._holders.pop(task_id, []):
            st = self._robots[rid]
            if st.active == task_id:
                st.active = None
                st.position = task.dropoff
                st.available_at = now

    def abort(
        self, task_id: str, now: float, positions: Mapping[str, Point] | None = None
    ) -> None:
        """Drop a task wherever it stands (canceled or failed); it is not requeued."""
        self._pinned.discard(task_id)
        if task_id in self._pool:
            self._pool.remove(task_id)
        for rid in self._holders.pop(task_id, []):
            st = self._robots[rid]
            if task_id in st.queue:
                st.queue.remove(task_id)
            if st.active == task_id:
                st.active = None
                st.available_at = now
                if positions and rid in positions:
                    st.position = positions[rid]

    def requeue(
        self,
        task_id: str,
        now: float,
        positions: Mapping[str, Point] | None = None,
        pickup: Point | None = None,
    ) -> Decision | None:
        """Take a task back from its robots (a member failed) and allocate it again;
        ``pickup``: where its load now lies, if a team set it down on the way."""
        self.abort(task_id, now, positions)
        if pickup is not None:
            self._tasks[task_id] = replace(self._tasks[task_id], pickup=pickup)
        return self._route(task_id, now)

    def task(self, task_id: str) -> Task:
        """The task as the dispatcher holds it (its pickup moves if its load did)."""
        try:
            return self._tasks[task_id]
        except KeyError:
            raise InvalidInput(f"task {task_id!r}: unknown") from None

    def batch_due(self, now: float) -> bool:
        """Whether :meth:`tick` at ``now`` runs the batch (a caller may then tell
        it where free robots stand, :meth:`locate`)."""
        return now >= self._next_batch

    def locate(self, positions: Mapping[str, Point]) -> None:
        """Where robots with no task started stand now: between tasks they move
        aside and park, and work is priced from where they are, not from their last
        dropoff (an idle robot parked 50 m from it was given a team's load as if it
        stood there). A robot with a task started keeps its estimate."""
        for rid, pos in positions.items():
            st = self._state(rid)
            if st.active is None:
                st.position = _point(pos, f"robot {rid}.position")

    def set_offline(
        self, robot_id: str, now: float, position: Point | None = None
    ) -> list[str]:
        """Take a robot out of service; what it held goes back to be allocated again.

        Returns the ids of the released tasks (they are re-routed: urgent ones
        auctioned at once among the robots still online, others pooled).
        """
        st = self._state(robot_id)
        st.online = False
        if position is not None:
            st.position = position
        released = ([st.active] if st.active else []) + list(st.queue)
        for tid in released:
            self.abort(tid, now)
        for tid in released:
            self._route(tid, now)
        return released

    def set_online(
        self, robot_id: str, now: float, position: Point | None = None
    ) -> None:
        """Return a robot to service, free from ``now`` at ``position``."""
        st = self._state(robot_id)
        st.online = True
        st.available_at = now
        if position is not None:
            st.position = position

"""Contract Net Protocol allocation (thesis §3.3.2, Fig. 3.1).

Tasks are announced one at a time, by priority (highest first), then release time.
Every robot bids its marginal cost of doing the task after its current queue, under the
chosen objective; the auctioneer awards the task to the lowest bid, or, for a team task,
to the L_j robots whose joint cost is lowest. A team starts when its last member
arrives, so the slowest member sets everyone's wait: the auctioneer tries each robot as
the last to arrive and completes the team with the cheapest robots that arrive before.

Under ``lateness`` tasks are announced by deadline first (earliest due date), and a
bid is the weighted tardiness the task would have, plus its completion as the
tie-break. With an energy budget, a robot bids only for work it can finish and
still reach a charger with its reserve; a task nobody can take is left out of the
plan (``CNPResult.unassigned``) for a later round.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from allocation.cost import Problem
from allocation.energy import EnergyBudget
from allocation.problem import LATENESS_TIE, Objective, Objectives, Plan
from allocation.schedule import Schedule

__all__ = ["Award", "CNPResult", "announcement_order", "contract_net"]


@dataclass(frozen=True)
class Award:
    """One contract: who won a task, at what cost, and the best bid that lost.

    ``cost`` is the winners' joint marginal cost under the objective (s); ``start_s``
    when the team is complete at the pickup; ``runner_up`` the lowest losing bid.
    """

    task_id: str
    robots: tuple[str, ...]
    cost: float
    start_s: float
    finish_s: float
    runner_up: tuple[str, float] | None


@dataclass(frozen=True)
class CNPResult:
    """A CNP plan with its objectives, contracts and compute time."""

    plan: Plan
    objectives: Objectives
    awards: tuple[Award, ...]
    compute_s: float
    schedule: Schedule
    unassigned: tuple[str, ...] = ()


def announcement_order(
    problem: Problem,
    subset: Sequence[int] | None = None,
    objective: Objective | str = Objective.COMPLETION,
) -> list[int]:
    """Task indices by priority (high first), then release time, then input order;
    under ``lateness``, tasks with a deadline first, earliest due first."""
    idx = range(len(problem.tasks)) if subset is None else subset
    tasks = problem.tasks
    if Objective(objective) is Objective.LATENESS:
        due = problem.deadlines
        return sorted(
            idx,
            key=lambda j: (due[j], -tasks[j].priority, tasks[j].release_time, j),
        )
    return sorted(idx, key=lambda j: (-tasks[j].priority, tasks[j].release_time, j))


def contract_net(
    problem: Problem,
    objective: Objective | str = Objective.COMPLETION,
    order: Sequence[int] | None = None,
    initial: Sequence[Sequence[int]] | None = None,
) -> CNPResult:
    """Allocate every task of ``problem`` by CNP, appending to each robot's queue.

    ``initial`` queues (task indices) are kept and bid after; tasks they hold
    are not announced again. ``order`` overrides the announcement order.
    """
    t0 = time.perf_counter()
    objective = Objective(objective)
    m, n = len(problem.tasks), len(problem.robots)
    costs = problem.costs
    fn = costs.from_node
    carry = costs.carry
    weights = problem.weights
    queues = (
        [list(q) for q in initial] if initial is not None else [[] for _ in range(n)]
    )
    held = {t for q in queues for t in q}
    sched0 = Schedule(problem, queues, partial=True)
    end = np.array(sched0.end, dtype=float)
    last = np.array(
        [q[-1] if q else m + r for r, q in enumerate(queues)], dtype=np.int64
    )
    makespan = sched0.makespan
    robot_ids = [r.id for r in problem.robots]
    deadlines = problem.deadlines
    energy = problem.energy
    if energy is not None:
        # energy spent on the queues so far, without the drive to a charger after
        back = energy.model.drive_wh
        spent = np.array(
            [
                e - (back(float(energy.to_charger_s[q[-1]])) if q else 0.0)
                for e, q in zip(sched0.energy_wh, queues, strict=True)
            ]
        )
        required = problem.required
    awards = []
    skipped: list[int] = []
    todo = [
        j
        for j in (
            announcement_order(problem, objective=objective) if order is None else order
        )
        if j not in held
    ]
    solo = problem.solo
    for j in todo:
        L = problem.tasks[j].robots_required
        arrival = end + fn[last, j]
        if L > 1 and solo.any():  # those that work alone do not bid for a team
            arrival = np.where(solo, np.inf, arrival)
        if energy is not None:
            arrival = np.where(
                _affordable(energy, spent, end, arrival, float(carry[j]), j, L),
                arrival,
                np.inf,
            )
            if int(np.isfinite(arrival).sum()) < L:
                skipped.append(j)
                continue
        done = arrival + carry[j]
        if L == 1:
            if objective is Objective.TRAVEL:
                bid = done - end
            elif objective is Objective.COMPLETION:
                bid = weights[j] * done
            elif objective is Objective.LATENESS:
                with np.errstate(invalid="ignore"):  # inf - inf: a robot that can't
                    late = np.maximum(done - deadlines[j], 0.0)
                bid = np.where(
                    np.isfinite(done),
                    weights[j] * (late + LATENESS_TIE * done),
                    np.inf,
                )
            else:
                bid = np.maximum(done - makespan, 0.0) + 1e-6 * (done - end)
            order_r = np.argsort(bid, kind="stable")
            r = int(order_r[0])
            team, start, cost = [r], float(arrival[r]), float(bid[r])
            runner = (
                (robot_ids[int(order_r[1])], float(bid[order_r[1]]))
                if n > 1 and np.isfinite(bid[order_r[1]])
                else None
            )
        else:
            team, start, cost, runner = _award_team(
                objective,
                L,
                arrival,
                end,
                float(carry[j]),
                float(weights[j]),
                makespan,
                robot_ids,
                float(deadlines[j]),
            )
        finish = start + float(carry[j])
        for r in team:
            if energy is not None:
                empty = float(fn[last[r], j])
                spent[r] += energy.model.work_wh(
                    finish - end[r], empty, float(carry[j]), 1.0 / int(required[j])
                )
            queues[r].append(j)
            end[r] = finish
            last[r] = j
        makespan = max(makespan, finish)
        awards.append(
            Award(
                problem.tasks[j].id,
                tuple(robot_ids[r] for r in team),
                cost,
                start,
                finish,
                runner,
            )
        )
    schedule = Schedule(
        problem,
        queues,
        partial=initial is not None or len(todo) < m or bool(skipped),
    )
    return CNPResult(
        schedule.plan(),
        schedule.objectives,
        tuple(awards),
        time.perf_counter() - t0,
        schedule,
        tuple(problem.tasks[j].id for j in skipped),
    )


def _affordable(
    energy: EnergyBudget,
    spent: np.ndarray,
    end: np.ndarray,
    arrival: np.ndarray,
    carry: float,
    j: int,
    L: int,
) -> np.ndarray:
    """Which robots could take task ``j`` after their queues and still reach a
    charger with their reserve (waits for a team are counted at the arrival)."""
    model = energy.model
    empty = arrival - end
    need = (
        spent
        + (
            model.moving_w * (empty + carry)
            + (model.carrying_w - model.moving_w) * carry / L
        )
        / 3600.0
        + model.drive_wh(float(energy.to_charger_s[j]))
    )
    return np.isfinite(arrival) & (need <= energy.budget_wh + 1e-9)


def _award_team(
    objective: Objective,
    L: int,
    arrival: np.ndarray,
    end: np.ndarray,
    carry: float,
    weight: float,
    makespan: float,
    robot_ids: list[str],
    deadline: float = np.inf,
) -> tuple[list[int], float, float, tuple[str, float] | None]:
    """Cheapest team of ``L`` robots for one task; see the module docstring.
    Robots with an infinite ``arrival`` cannot take it."""
    by_arrival = np.argsort(arrival, kind="stable")
    best: tuple[float, float, list[int]] | None = None
    second: tuple[float, list[int]] | None = None
    for i in range(L - 1, len(by_arrival)):
        slow = int(by_arrival[i])
        s = float(arrival[slow])
        if not np.isfinite(s):
            break
        earlier = by_arrival[:i]
        if objective is Objective.TRAVEL:
            # each member's cost is s - end[r] + carry: prefer those free latest
            pick = earlier[np.argsort(-end[earlier], kind="stable")[: L - 1]]
            team = [int(r) for r in pick] + [slow]
            cost = float(sum(s - end[r] for r in team) + L * carry)
        else:
            team = [int(r) for r in earlier[: L - 1]] + [slow]
            if objective is Objective.COMPLETION:
                cost = weight * (s + carry)
            elif objective is Objective.LATENESS:
                done = s + carry
                cost = weight * (max(done - deadline, 0.0) + LATENESS_TIE * done)
            else:
                cost = max(s + carry - makespan, 0.0) + 1e-6 * float(
                    sum(s - end[r] for r in team)
                )
        if best is None or cost < best[0] - 1e-12:
            if best is not None:
                second = (best[0], best[2])
            best = (cost, s, team)
        elif second is None or cost < second[0]:
            second = (cost, team)
    assert best is not None  # L <= n is checked when the problem is built
    runner = None
    if second is not None:
        loser = next((r for r in second[1] if r not in best[2]), second[1][-1])
        runner = (robot_ids[loser], second[0])
    return sorted(best[2]), best[1], best[0], runner

"""Ruin and recreate: every task goes back on distinct robots, a team goes to the
cheapest team, and the search with it escapes where the plain moves get stuck."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from allocation import (
    EuclideanOracle,
    InvalidInput,
    MaxIterations,
    Objective,
    Problem,
    Robot,
    Schedule,
    TabuParams,
    Task,
    contract_net,
    tabu_search,
)
from allocation.ruin import Recreate, related_tasks
from tests.conftest import random_problem


def test_every_ruined_task_goes_back_on_distinct_robots(
    rng: np.random.Generator,
) -> None:
    """After each ruin and recreate the plan holds every task on L_j distinct robots,
    and the incrementally kept objectives equal a fresh evaluation."""
    p = random_problem(rng, 5, 30, team_share=0.3)
    rec = Recreate(p, Objective.TRAVEL)
    sched = Schedule(p, contract_net(p, "travel").schedule.queues)
    for _ in range(40):
        tasks = related_tasks(rec, sched, int(rng.integers(1, 8)), rng)
        assert len(set(tasks)) == len(tasks)
        work = rec.ruin(sched, tasks)
        assert not any(set(tasks) & set(q) for q in work.queues)
        assert rec.insert(work, tasks)
        fresh = Schedule(p, work.queues)  # InvalidPlan if a task is held wrongly
        assert work.objectives.as_dict() == pytest.approx(fresh.objectives.as_dict())
        sched = fresh


def test_regret_within_a_window_places_every_task_and_a_full_window_is_regret(
    rng: np.random.Generator,
) -> None:
    """Inserting many tasks with regret weighed among a few at a time still places
    every task on distinct robots; a window as long as the tasks is plain regret."""
    p = random_problem(rng, 6, 40, team_share=0.2)
    rec = Recreate(p, Objective.COMPLETION)
    empty = [[] for _ in p.robots]
    tasks = list(range(len(p.tasks)))
    plain = Schedule(p, empty, partial=True)
    assert rec.insert(plain, tasks)
    full = Schedule(p, empty, partial=True)
    assert rec.insert(full, tasks, window=len(tasks))
    assert full.queues == plain.queues
    for window in (1, 4):
        part = Schedule(p, empty, partial=True)
        assert rec.insert(part, tasks, window=window)
        fresh = Schedule(p, part.queues)  # InvalidPlan if a task is held wrongly
        assert sorted(t for q in fresh.queues for t in q) == sorted(
            t for t in tasks for _ in range(int(rec.req[t]))
        )


@pytest.mark.parametrize("objective", [Objective.TRAVEL, Objective.COMPLETION])
def test_a_team_task_goes_to_the_cheapest_team(objective: Objective) -> None:
    """Into a plan with one queued task per robot, a two-robot task goes to the pair
    and slots that cost least, waiting for the later member included."""
    robots = [
        Robot("near-late", (0.0, 0.0), 80.0),
        Robot("near", (2.0, 0.0), 0.0),
        Robot("mid", (12.0, 0.0), 0.0),
        Robot("far", (40.0, 0.0), 0.0),
    ]
    tasks = [Task(f"q{i}", (3.0 * i, 5.0), (3.0 * i, 8.0)) for i in range(4)]
    tasks.append(Task("lift", (1.0, 2.0), (1.0, 30.0), robots_required=2))
    p = Problem.build(robots, tasks, EuclideanOracle(1.0))
    base = [[0], [1], [2], [3]]
    best = np.inf
    for pair in itertools.combinations(range(4), 2):
        for slots in itertools.product(range(2), repeat=2):
            queues = [list(q) for q in base]
            for r, k in zip(pair, slots, strict=True):
                queues[r].insert(k, 4)
            try:
                best = min(best, Schedule(p, queues).value(objective))
            except Exception:
                continue
    rec = Recreate(p, objective)
    sched = Schedule(p, base, partial=True)
    assert rec.insert(sched, [4])
    assert sched.value(objective) == pytest.approx(best)


def test_ruin_and_recreate_gets_the_search_out_of_team_local_optima() -> None:
    """On team-heavy instances the plain moves stall well above where the search with
    ruin and recreate ends, for the same number of iterations."""
    gains = []
    for seed in range(3):
        p = random_problem(np.random.default_rng(seed), 5, 40, team_share=0.25)
        plain = tabu_search(
            p, "travel", params=TabuParams(ruin_size=0), stop=MaxIterations(120)
        )
        ruined = tabu_search(p, "travel", stop=MaxIterations(120))
        gains.append(1 - ruined.objectives.travel_s / plain.objectives.travel_s)
    assert min(gains) >= 0.0
    assert np.mean(gains) > 0.03


def test_bad_ruin_size() -> None:
    """TabuParams names a negative ruin size."""
    with pytest.raises(InvalidInput, match="ruin_size"):
        TabuParams(ruin_size=-1)


def test_single_robot_plans_search_as_before(rng: np.random.Generator) -> None:
    """Without team tasks there is no ruin and recreate: the same plan as with it off,
    iteration for iteration."""
    p = random_problem(rng, 6, 40)
    a = tabu_search(p, "completion", stop=MaxIterations(60), seed=3)
    b = tabu_search(
        p, "completion", params=TabuParams(ruin_size=0), stop=MaxIterations(60), seed=3
    )
    assert a.plan == b.plan and a.objectives == b.objectives


@pytest.mark.parametrize("objective", [Objective.TRAVEL, Objective.COMPLETION])
def test_compiled_pricing_gives_the_numpy_options(objective: Objective) -> None:
    """Each robot's cheapest slot per start, compiled (numba is installed here),
    gives the numpy pass's insertion options exactly: prices and placements, solo
    and team tasks, into empty and part-filled plans, with robots that work alone."""
    from allocation import _kernel

    assert _kernel._compiled() is not None
    compared = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        p = random_problem(rng, 7, 36, team_share=0.3)
        if seed % 2:
            p.solo[:2] = True  # two robots that take no team task
        rec = Recreate(p, objective)
        sched = Schedule(p, [[] for _ in p.robots], partial=True)
        order = [int(t) for t in rng.permutation(len(p.tasks))]
        for k, t in enumerate(order):
            slots = rec._slots(sched)
            got = rec._options(sched, slots, t)
            want = rec._options(sched, slots, t, reference=True)
            assert got == want, (seed, t)
            compared += 1
            if k % 3 == 0 and got:  # fill the plan as the recreate would
                rec.insert(sched, [t])
    assert compared > 150


def test_compiled_team_pick_is_the_stable_sort() -> None:
    """The compiled pick of each row's L cheapest robots is a stable argsort's
    first L: ties to the first robot, inf before NaN, NaN last, L up to n."""
    from allocation import _kernel

    assert _kernel._compiled() is not None
    rng = np.random.default_rng(12)
    for trial in range(2000):
        k, n = int(rng.integers(1, 8)), int(rng.integers(1, 12))
        size = int(rng.integers(1, n + 1))
        if trial % 2:
            values = [0.0, 1.0, 2.0, np.inf, np.nan, 3.5]
            prices = rng.choice(values, size=(k, n))
        else:
            prices = rng.uniform(0, 5, (k, n))
        want = np.argsort(prices, axis=1, kind="stable")[:, :size]
        np.testing.assert_array_equal(_kernel.cheapest_team(prices, size), want)


@pytest.mark.parametrize("objective", [Objective.TRAVEL, Objective.COMPLETION])
def test_insertion_slots_are_every_gap_of_every_queue(objective: Objective) -> None:
    """The slots, built at once, are each queue's gaps in order as a walk along
    the queues lists them: robot, position, the node before and the task after,
    when the node before ends, and the weight queued from there on (1 for
    travel); empty queues, a plan with no entries, and a full plan."""
    rng = np.random.default_rng(4)
    p = random_problem(rng, 6, 30, team_share=0.2)
    rec = Recreate(p, objective)
    m = len(p.tasks)
    full = Schedule(p, contract_net(p, objective).schedule.queues)
    part = rec.ruin(full, list(range(0, m, 2)))
    plans = [Schedule(p, [[] for _ in p.robots], partial=True), part, full]
    plans.append(rec.ruin(full, [t for t in range(m) if t not in full.queues[0]]))
    for sched in plans:
        want: list[list[float]] = [[] for _ in range(6)]
        for r, q in enumerate(sched.queues):
            nodes = [m + r, *q]
            for k, u in enumerate(nodes):
                behind = sum(p.weights[t] for t in q[k:])
                want[0].append(r)
                want[1].append(k)
                want[2].append(u)
                want[3].append(q[k] if k < len(q) else m)
                want[4].append(sched.finish[u] if k else p.available[r])
                want[5].append(behind if objective is Objective.COMPLETION else 1.0)
        got = rec._slots(sched)
        for a, b in zip(got[:4], want[:4], strict=True):
            assert a.tolist() == b
        np.testing.assert_array_equal(got[4], want[4])
        np.testing.assert_allclose(got[5], want[5], rtol=1e-12, atol=1e-12)


def test_allocation_runs_where_numba_is_not_installed() -> None:
    """allocation/ stays a numpy and scipy library: with numba missing it imports,
    the pricing kernel is off and a dispatcher's batch still places every task."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "from allocation import Dispatcher, EuclideanOracle, Robot, Task, _kernel\n"
        "robots = [Robot(f'r{i}', (float(i), 0.0)) for i in range(3)]\n"
        "d = Dispatcher(robots, EuclideanOracle(1.0))\n"
        "assert _kernel._compiled() is None\n"
        "for k in range(6):\n"
        "    d.submit(Task(f't{k}', (k * 2.0, 5.0), (k * 2.0, 9.0)), 0.0)\n"
        "d.tick(10.0)\n"
        "print(sorted(t for r in robots for t in d.queue(r.id)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        check=False,
        env={k: v for k, v in os.environ.items() if k != "DISPATCHER_NO_KERNEL"},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str([f"t{k}" for k in range(6)])

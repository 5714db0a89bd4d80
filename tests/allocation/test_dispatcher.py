"""The two-level dispatcher and allocate(): urgent now, batch later, never steal."""

from __future__ import annotations

import numpy as np
import pytest

from allocation import (
    Dispatcher,
    DispatcherParams,
    EuclideanOracle,
    InfeasibleTask,
    InvalidInput,
    MaxIterations,
    Objective,
    OutOfReach,
    Robot,
    Schedule,
    SearchState,
    Task,
    allocate,
    contract_net,
    queues_of,
    tabu_search,
)
from tests.conftest import random_problem


@pytest.fixture
def fleet() -> list[Robot]:
    """Four robots along the x axis, 10 m apart."""
    return [Robot(f"r{i}", (10.0 * i, 0.0)) for i in range(4)]


def _dispatcher(fleet: list[Robot], **kwargs) -> Dispatcher:
    return Dispatcher(fleet, EuclideanOracle(1.0), DispatcherParams(**kwargs))


def test_urgent_task_is_assigned_at_once(fleet: list[Robot]) -> None:
    """Priority at or above the threshold is auctioned on submit, to the nearest."""
    d = _dispatcher(fleet)
    decision = d.submit(Task("hot", (21.0, 1.0), (25.0, 1.0), priority=80), now=0.0)
    assert decision is not None and decision.level == 1
    assert decision.assignments == {"hot": ("r2",)}
    assert d.next_task("r2") == "hot" and d.pool == ()


def test_other_tasks_wait_for_the_batch(fleet: list[Robot]) -> None:
    """Below the threshold a task is pooled; tick allocates the pool every period."""
    d = _dispatcher(fleet, batch_period_s=5.0)
    assert d.tick(0.0) is None  # empty pool: nothing to do, but the period starts
    assert d.submit(Task("a", (1.0, 1.0), (2.0, 1.0)), now=0.5) is None
    assert d.pool == ("a",)
    assert d.tick(3.0) is None  # period not over
    decision = d.tick(5.0)
    assert decision is not None and decision.level == 2
    assert decision.assignments == {"a": ("r0",)} and d.pool == ()


def test_urgent_task_jumps_the_queue_but_not_a_started_task(fleet: list[Robot]) -> None:
    """The urgent task goes after the started one and before queued ones."""
    d = _dispatcher(fleet[:1], batch_period_s=1.0, method="cnp")
    for k in range(3):
        d.submit(Task(f"q{k}", (float(k), 1.0), (float(k), 2.0)), now=0.0)
    d.tick(0.0)
    first = d.next_task("r0")
    d.start(first, now=0.0)
    d.submit(Task("hot", (5.0, 5.0), (6.0, 6.0), priority=95), now=1.0)
    assert d.active("r0") == first
    assert d.queue("r0")[0] == "hot"
    assert d.next_task("r0") is None  # busy until the started task finishes
    d.finish(first, now=4.0)
    assert d.next_task("r0") == "hot"


def test_batch_never_moves_started_tasks(fleet: list[Robot]) -> None:
    """Later batches append to queues; a started task stays with its robots."""
    d = _dispatcher(fleet, batch_period_s=1.0, method="tabu")
    for k in range(8):
        d.submit(Task(f"t{k}", (float(5 * k), 3.0), (float(5 * k), 6.0)), now=0.0)
    d.tick(0.0)
    started = {}
    for rid in d.online():
        task = d.next_task(rid)
        if task is not None and d.robots_of(task) == (rid,):
            d.start(task, now=0.0)
            started[rid] = task
    for k in range(8, 16):
        d.submit(Task(f"t{k}", (float(3 * k), 8.0), (float(3 * k), 9.0)), now=0.5)
    d.tick(1.0)
    for rid, task in started.items():
        assert d.active(rid) == task
        assert d.robots_of(task) == (rid,)


def test_team_task_goes_to_enough_robots(fleet: list[Robot]) -> None:
    """A team task is held by exactly robots_required robots, all starting together."""
    d = _dispatcher(fleet, batch_period_s=1.0)
    d.submit(Task("lift", (15.0, 2.0), (15.0, 8.0), robots_required=3), now=0.0)
    decision = d.tick(0.0)
    assert decision is not None and len(decision.assignments["lift"]) == 3
    for rid in decision.assignments["lift"]:
        assert d.next_task(rid) == "lift"


def test_offline_robot_releases_its_work(fleet: list[Robot]) -> None:
    """Offline robots pool what they held; a team waits until enough are online."""
    d = _dispatcher(fleet[:2], batch_period_s=1.0)
    d.submit(Task("pair", (5.0, 2.0), (5.0, 8.0), robots_required=2), now=0.0)
    d.tick(0.0)
    d.start("pair", now=0.0)
    released = d.set_offline("r1", now=2.0)
    assert released == ["pair"] and d.pool == ("pair",)
    assert d.active("r0") is None and d.active("r1") is None
    assert d.tick(3.0) is None  # one robot online: the pair cannot be served
    d.set_online("r1", now=4.0, position=(1.0, 1.0))
    decision = d.tick(4.0)
    assert decision is not None and set(decision.assignments["pair"]) == {"r0", "r1"}


def test_bad_calls_are_refused(fleet: list[Robot]) -> None:
    """Duplicate ids, teams beyond the fleet and unknown robots are clear errors."""
    d = _dispatcher(fleet)
    d.submit(Task("x", (1.0, 1.0), (2.0, 2.0)), now=0.0)
    with pytest.raises(InvalidInput, match="already submitted"):
        d.submit(Task("x", (1.0, 1.0), (2.0, 2.0)), now=0.0)
    with pytest.raises(InfeasibleTask, match="needs 5 robots"):
        d.submit(Task("huge", (1.0, 1.0), (2.0, 2.0), robots_required=5), now=0.0)
    with pytest.raises(InvalidInput, match="unknown id 'ghost'"):
        d.queue("ghost")
    with pytest.raises(InvalidInput, match="not assigned"):
        d.start("x", now=0.0)
    with pytest.raises(InvalidInput, match="batch_period_s"):
        DispatcherParams(batch_period_s=0.0)


@pytest.mark.parametrize("method", ["cnp", "tabu", "auto"])
def test_allocate_reports_every_objective(
    method: str, rng: np.random.Generator
) -> None:
    """allocate() returns a valid plan, all three objectives, and CNP's beside."""
    p = random_problem(rng, 5, 20, team_share=0.1)
    res = allocate(p, method, Objective.TRAVEL, time_budget_s=0.2)
    assert res.method in ("cnp", "tabu")
    assert res.objectives.travel_s <= res.cnp_objectives.travel_s + 1e-9
    for t in p.tasks:
        assert len(res.plan.robots_of(t.id)) == t.robots_required
    assert res.reason


def test_auto_keeps_cnp_when_search_cannot_pay() -> None:
    """Where ten iterations save nothing (CNP's plan is locally optimal, though
    the bound cannot prove it), auto returns CNP's plan."""
    p = random_problem(np.random.default_rng(8), 3, 3, team_share=0.4)
    res = allocate(p, "auto", Objective.COMPLETION)
    assert res.method == "cnp" and "Eq. 3.8" in res.reason
    assert res.gap is not None and res.gap > 0
    assert res.objectives == res.cnp_objectives


def test_auto_runs_no_search_when_cnp_meets_the_lower_bound() -> None:
    """With one robot and one task CNP's plan is optimal, and the lower bound
    proves it: auto returns it without searching, and says so."""
    p = random_problem(np.random.default_rng(0), 1, 1)
    res = allocate(p, "auto")
    assert res.method == "cnp" and res.iterations == 0
    assert "meets the lower bound: optimal, no search" in res.reason
    assert res.gap == 0.0
    # asked for Tabu by name, it searches all the same
    assert allocate(p, "tabu").iterations > 0


def test_auto_searches_when_it_pays(rng: np.random.Generator) -> None:
    """On 10 x 40 one iteration saves far more than it costs, so auto runs Tabu."""
    p = random_problem(rng, 10, 40)
    res = allocate(p, "auto", Objective.TRAVEL, time_budget_s=0.5)
    assert res.method == "tabu"
    assert res.objectives.travel_s < res.cnp_objectives.travel_s


@pytest.mark.parametrize("objective", [Objective.TRAVEL, Objective.COMPLETION])
def test_auto_starts_from_a_given_plan_that_beats_cnp(
    objective: Objective, rng: np.random.Generator
) -> None:
    """Given queues better than CNP's (a searched plan), auto starts there: the
    result is never worse than them, and says where it started."""
    p = random_problem(rng, 8, 40, team_share=0.1)
    good = allocate(p, "tabu", objective, time_budget_s=0.3)
    assert good.objectives.of(objective) < good.cnp_objectives.of(objective)
    queues = queues_of(p, good.plan)
    res = allocate(p, "auto", objective, time_budget_s=0.2, initial=queues)
    assert res.objectives.of(objective) <= good.objectives.of(objective) + 1e-9
    assert res.cnp_objectives == good.cnp_objectives
    if res.method == "tabu":
        assert "from the queues as they were" in res.reason
    else:
        assert res.method == "kept" and res.plan == good.plan
    # a plan worse than CNP's is not a start: the search starts from CNP
    bad = [[] for _ in p.robots]
    for j, t in enumerate(p.tasks):
        for r in range(t.robots_required):
            bad[r].append(j)
    res = allocate(p, "auto", objective, time_budget_s=0.2, initial=bad)
    assert res.method in ("cnp", "tabu") and "queues as they were" not in res.reason


def test_auto_stops_when_it_cannot_save_what_a_move_needs(
    rng: np.random.Generator,
) -> None:
    """Asked to save far more than its rate of gain could in the budget, the search
    stops after its probe and returns the start, saying why."""
    p = random_problem(rng, 10, 60)
    start = tabu_search(p, Objective.TRAVEL, stop=MaxIterations(1))
    cnp = contract_net(p, Objective.TRAVEL)
    assert start.objectives.travel_s < cnp.objectives.travel_s
    queues = queues_of(p, start.plan)
    need = 1e3 * start.objectives.travel_s  # out of reach at any rate
    res = allocate(
        p, "auto", Objective.TRAVEL, time_budget_s=2.0, initial=queues, need=need
    )
    assert res.method == "kept" and res.plan == start.plan
    assert "would not save" in res.reason
    assert res.compute_s < 1.0  # the probe, not the 2 s budget
    with pytest.raises(InvalidInput, match="need"):
        allocate(p, "auto", initial=queues, need=-1.0)


def test_a_start_from_cnp_needs_only_what_cnp_has_not_saved() -> None:
    """Where the given queues cost more than CNP's plan, the search starts from
    CNP, and the saving it must find is what is left of ``need`` after CNP's own
    lead: a need that lead covers never stops the search for being out of reach."""
    p = random_problem(np.random.default_rng(6), 6, 30)
    bad = [[] for _ in p.robots]
    for j in range(len(p.tasks)):
        bad[0].append(j)  # everything on one robot: far worse than CNP
    worse = Schedule(p, bad).value(Objective.TRAVEL)
    cnp = contract_net(p, Objective.TRAVEL)
    lead = worse - cnp.objectives.travel_s
    assert lead > 0
    covered = allocate(
        p, "tabu", Objective.TRAVEL, time_budget_s=0.2, initial=bad, need=0.5 * lead
    )
    assert "from CNP" in covered.reason
    res = allocate(
        p, "auto", Objective.TRAVEL, time_budget_s=2.0, initial=bad, need=0.5 * lead
    )
    assert "would not save" not in res.reason
    assert res.objectives.travel_s <= worse - 0.5 * lead


def test_out_of_reach_extrapolates_the_rate_of_gain() -> None:
    """Gaining 10 s in 1 s of a 5 s budget reaches 40 s but not 60 s, unless the
    gains are falling off; once the need is met it never stops the search, nor
    before its least iterations."""
    state = SearchState(10, 0.5, 90.0, 90.0, 0)
    assert not OutOfReach(100.0, 40.0, 5.0, spent_s=0.5)(state)
    assert OutOfReach(100.0, 60.0, 5.0, spent_s=0.5)(state)
    assert not OutOfReach(100.0, 10.0, 0.0)(state)
    assert not OutOfReach(100.0, 60.0, 5.0, spent_s=0.5, min_iterations=11)(state)
    # 9 s of the 10 came in the first 0.1 s: 1 s in the last 0.25 s, 4 s a second
    # over the 4 s left reach 26 s, not 40
    slowing = SearchState(10, 0.5, 90.0, 90.0, 0, ((0.0, 100.0), (0.1, 91.0)))
    assert OutOfReach(100.0, 40.0, 5.0, spent_s=0.5)(slowing)
    assert not OutOfReach(100.0, 25.0, 5.0, spent_s=0.5)(slowing)
    assert OutOfReach(100.0, 60.0, 5.0, spent_s=0.5, min_iterations=10)(state)
    with pytest.raises(InvalidInput, match="OutOfReach"):
        OutOfReach(100.0, -1.0, 5.0)
    with pytest.raises(InvalidInput, match="min_iterations"):
        OutOfReach(100.0, 1.0, 5.0, min_iterations=-1)


def _due_behind_queued_work(**params: object) -> tuple[Dispatcher, object]:
    """One robot with two far tasks queued; then a task due in 130 s arrives,
    which would end 7 s late behind them (and is not urgent yet: 128 s slack)."""
    d = Dispatcher(
        [Robot("r", (0.0, 0.0))], EuclideanOracle(1.0), DispatcherParams(**params)
    )
    d.submit(Task("a", (-60.0, 0.0), (-61.0, 0.0)), 0.0)
    d.submit(Task("b", (-62.0, 0.0), (-63.0, 0.0)), 0.0)
    d.batch(0.0)
    assert d.queue("r") == ("a", "b")
    assert d.submit(Task("c", (10.0, 0.0), (11.0, 0.0), deadline=130.0), 1.0) is None
    return d, d.batch(1.0)


def test_deadlines_count_by_default() -> None:
    """With the default settings the batch plans for the deadline: the lateness
    objective, and queued work planned again so the due task goes first; the
    explanation says so."""
    d, decision = _due_behind_queued_work()
    assert d.queue("r") == ("c", "a", "b")
    assert decision is not None and decision.objective is Objective.LATENESS
    assert "deadlines in the batch" in decision.reason
    assert "queued work planned again" in decision.reason
    d, decision = _due_behind_queued_work(replan_queued=False)
    assert d.queue("r") == ("a", "b", "c")  # what it did by default before


def test_without_deadlines_auto_minimises_completion() -> None:
    """No task has a deadline: ``auto`` is the completion objective, and queued
    work stays where it was; an objective asked for is kept."""
    d = _dispatcher([Robot("r", (0.0, 0.0))])
    d.submit(Task("a", (5.0, 0.0), (6.0, 0.0)), 0.0)
    decision = d.batch(0.0)
    assert decision is not None and decision.objective is Objective.COMPLETION
    assert "deadlines" not in decision.reason
    params = DispatcherParams(objective="makespan")
    assert params.objective_for([Task("t", (0, 0), (1, 0), deadline=5.0)]) is (
        Objective.MAKESPAN
    )
    with pytest.raises(InvalidInput, match="objective"):
        DispatcherParams(objective="fastest")


def _idle_beside_queued(**params: object) -> tuple[Dispatcher, object]:
    """r0 carries a long load with b queued behind it, because r1 was busy for
    longer still; r1's task is canceled, so r1 stands idle while b waits."""
    d = Dispatcher(
        [Robot("r0", (0.0, 0.0)), Robot("r1", (30.0, 0.0))],
        EuclideanOracle(1.0),
        DispatcherParams(**params),
    )
    d.submit(Task("a", (1.0, 0.0), (1.0, 100.0)), 0.0)
    d.submit(Task("c", (31.0, 0.0), (31.0, 200.0)), 0.0)
    d.batch(0.0)
    d.start("a", 0.0)
    d.start("c", 0.0)
    d.submit(Task("b", (3.0, 0.0), (4.0, 0.0)), 1.0)
    d.batch(1.0)
    assert d.queue("r0") == ("b",)
    d.abort("c", 5.0, {"r1": (31.0, 5.0)})
    return d, d.batch(6.0)


def test_an_idle_robot_takes_work_queued_behind_a_busy_one() -> None:
    """By default a batch plans queued work again when a robot stands idle beside
    it, even with nothing new in the pool; ``replan_queued`` off does not."""
    d, decision = _idle_beside_queued()
    assert decision is not None and decision.assignments == {"b": ("r1",)}
    assert "a robot stands idle" in decision.reason
    assert d.queue("r1") == ("b",) and d.queue("r0") == ()
    d, decision = _idle_beside_queued(replan_queued=False)
    assert decision is None and d.queue("r0") == ("b",)


def test_work_booked_on_named_robots_is_never_moved() -> None:
    """``assign_to`` books the robots the client named: replanning queued work
    leaves it with them, however idle another robot is."""
    d = _dispatcher([Robot("r0", (0.0, 0.0)), Robot("r1", (30.0, 0.0))])
    d.assign(Task("a", (1.0, 0.0), (1.0, 100.0)), 0.0, ["r0"])
    d.start("a", 0.0)
    d.assign(Task("b", (29.0, 0.0), (28.0, 0.0)), 0.0, ["r0"])  # r1 is nearer
    assert d.batch(1.0) is None
    assert d.queue("r0") == ("b",) and d.queue("r1") == ()


def test_robots_waiting_on_busy_team_mates_take_a_team_task_together() -> None:
    """Two team tasks wait behind long loads, one on r0 and r1, one on r2 and r3.
    r0's and r2's loads are canceled: each then stands free with a team task next
    whose team-mate is busy for minutes. By default a batch plans the queues
    again, and the two waiting robots take one task together now."""
    d = _dispatcher([Robot(f"r{k}", (2.0 * k, 0.0)) for k in range(4)])
    for k in range(4):
        d.submit(Task(f"load{k}", (2.0 * k, 0.0), (2.0 * k, 500.0)), 0.0)
    d.batch(0.0)
    for k in range(4):
        d.start(f"load{k}", 0.0)
    d.submit(Task("x", (0.0, 500.0), (0.0, 520.0), robots_required=2), 1.0)
    d.submit(Task("y", (6.0, 500.0), (6.0, 520.0), robots_required=2), 1.0)
    d.batch(1.0)
    assert set(d.robots_of("x")) == {"r0", "r1"}
    assert set(d.robots_of("y")) == {"r2", "r3"}
    d.abort("load0", 5.0, {"r0": (3.0, 250.0)})
    d.abort("load2", 5.0, {"r2": (3.0, 250.0)})
    decision = d.batch(6.0)
    assert decision is not None and "a robot stands idle" in decision.reason
    assert set(d.robots_of("x")) == {"r0", "r2"}


@pytest.mark.parametrize("objective", ["completion", "travel", "lateness"])
def test_an_urgent_auction_of_a_shortlist_decides_as_the_whole_fleet(
    objective: str,
) -> None:
    """A one-robot urgent auction prices only the robots that can win it, yet its
    winner, runner-up and objectives are those of CNP over every free robot,
    whatever the robots' work ahead of it."""
    from allocation import Problem, contract_net

    rng = np.random.default_rng(3)
    robots = [Robot(f"r{i}", tuple(rng.uniform(0, 60, 2))) for i in range(12)]
    oracle = EuclideanOracle(1.0)
    d = Dispatcher(robots, oracle, DispatcherParams(objective=objective))
    now = 0.0
    for k in range(40):
        t = Task(
            f"t{k}",
            tuple(rng.uniform(0, 60, 2)),
            tuple(rng.uniform(0, 60, 2)),
            priority=90,
            deadline=(now + float(rng.uniform(20, 80)))
            if objective == "lateness"
            else None,
        )
        free = d._free_robots(d.online(), now)
        full = contract_net(
            Problem.build(free, [t], oracle), d.params.objective_for([t])
        )
        dec = d.submit(t, now)
        assert dec is not None
        assert dec.assignments[t.id] == full.plan.robots_of(t.id)
        assert dec.awards == full.awards
        assert dec.objectives == full.objectives
        winner = dec.assignments[t.id][0]
        if d.active(winner) is None:
            d.start(t.id, now)  # it sets off: busy until a time of its own
        now += float(rng.uniform(0, 3))
    assert sum(d.active(r.id) is not None for r in robots) >= 6  # busy ones bid


def test_work_is_priced_from_where_a_free_robot_was_located() -> None:
    """Between tasks robots move aside and park: told where a free robot stands
    (``locate``), the next batch prices its work from there, not from its last
    dropoff; a robot on a started task keeps its estimate, and a bad position or an
    unknown robot is refused by name."""

    def run(parked: tuple[float, float] | None) -> tuple[str, ...]:
        d = _dispatcher([Robot("r0", (0.0, 0.0)), Robot("r1", (20.0, 0.0))])
        d.assign(Task("a", (1.0, 0.0), (2.0, 0.0)), 0.0, ["r0"])
        d.start("a", 0.0)
        d.finish("a", 5.0)  # r0 is believed at (2, 0) now
        if parked is not None:
            d.locate({"r0": parked})
        d.submit(Task("b", (35.0, 0.0), (36.0, 0.0)), 6.0)
        assert d.batch_due(6.0)
        d.tick(6.0)
        return d.robots_of("b")

    assert run(None) == ("r1",)  # 15 m against 33 m from r0's last dropoff
    assert run((40.0, 0.0)) == ("r0",)  # parked 5 m from the pickup

    d = _dispatcher([Robot("r0", (0.0, 0.0)), Robot("r1", (20.0, 0.0))])
    d.assign(Task("long", (0.0, 0.0), (0.0, 100.0)), 0.0, ["r0"])
    d.start("long", 0.0)
    d.locate({"r0": (19.0, 0.0)})  # on its way: it still ends at (0, 100)
    d.submit(Task("c", (18.0, 0.0), (17.0, 0.0)), 1.0)
    d.batch(1.0)
    assert d.robots_of("c") == ("r1",)
    with pytest.raises(InvalidInput, match="r9"):
        d.locate({"r9": (1.0, 1.0)})
    with pytest.raises(InvalidInput, match=r"r1\.position"):
        d.locate({"r1": (float("nan"), 1.0)})

"""Guided PIBT (``sim.traffic.pibt``, ``sim.traffic.guidance``) and the executor
driving with it (``ExecutorParams(traffic="pibt")``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.simulation import Simulation
from sim import World, generate_scenario, parse_scenario
from sim.errors import SimError
from sim.executor import Executor, ExecutorParams, Job, Phase
from sim.executor.planned import survey
from sim.traffic import (
    DependencyGraph,
    FloorGraph,
    Guidance,
    PibtAgent,
    check_layout,
    rollout,
)
from sim.traffic.pibt import pibt_step

PIBT = ExecutorParams(traffic="pibt")


def _grid(nx: int, ny: int, blocked: tuple[tuple[int, int], ...] = ()) -> FloorGraph:
    free = np.ones((ny, nx), dtype=bool)
    for ix, iy in blocked:
        free[iy, ix] = False
    return FloorGraph(free, 1.0)


def _agents(
    guide: Guidance, pairs: list[tuple[int, int]], priorities: list[float] | None = None
) -> list[PibtAgent]:
    out = []
    for k, (start, goal) in enumerate(pairs):
        prio = priorities[k] if priorities else float(k) / len(pairs)
        out.append(PibtAgent(start, guide.table(goal), prio, 0.0, -1, goal))
    return out


def _check_steps(g: FloorGraph, paths: list[list[int]]) -> None:
    """No two agents on one cell, none swap, every step a move or a wait."""
    steps = len(paths[0])
    for k in range(steps):
        cells = [p[k] for p in paths]
        assert len(set(cells)) == len(cells), f"vertex conflict at step {k}"
        if k == 0:
            continue
        for p in paths:
            assert p[k] == p[k - 1] or p[k] in g.neighbours(p[k - 1])
        moves = {(p[k - 1], p[k]) for p in paths if p[k] != p[k - 1]}
        for u, v in moves:
            assert (v, u) not in moves, f"swap at step {k}"


def test_guided_table_is_the_cheapest_cost_with_lanes() -> None:
    """Along row 0 (+x lane) a move costs 1, against it 3: the cost-to-go from the
    left end to the right is 4 on a 5-cell row, from the right end to the left 12,
    or less round another row if that is cheaper."""
    g = _grid(5, 1)
    guide = Guidance.lanes(g, against=3.0)
    assert guide.table(4)[0] == pytest.approx(4.0)
    assert guide.table(0)[4] == pytest.approx(12.0)
    two = Guidance.lanes(_grid(5, 2), against=3.0)
    # down the -x lane of row 1: up (column 4 runs +y: 1), 4 along (4), down
    # (column 0 runs +y: against, 3)
    assert two.table(0)[4] == pytest.approx(8.0)
    with pytest.raises(ValueError, match="against"):
        Guidance.lanes(g, against=0.5)


def test_tables_go_round_closed_floor() -> None:
    """A closed cell in the middle of a corridor row: the way round it is longer,
    and a goal beyond a wall of closed cells is out of reach."""
    g = _grid(5, 3)
    guide = Guidance.lanes(g, against=1.0)
    open_cost = guide.table(14)[0]
    wall = frozenset({2, 7, 12})
    assert open_cost == pytest.approx(6.0)
    assert np.isinf(guide.table(14, wall)[0])
    assert guide.table(14, frozenset({7}))[0] == pytest.approx(6.0)
    exit_ = guide.exit_table(frozenset({0, 1, 5, 6}))
    assert exit_[0] == pytest.approx(2.0) and exit_[2] == 0.0


def test_the_compiled_guidance_search_gives_scipys_tables() -> None:
    """The compiled search (a heap over the reversed moves, closed cells skipped)
    gives, to the bit, what scipy's search on the matrix without the closed cells
    gives: lanes, racks, closed floor, a closed goal, several sources; and it is
    called with the argument types it was compiled with at warm-up."""
    from sim.traffic import guidance as module

    if module._kernels() is None:
        pytest.skip("numba is not installed here: only scipy's search runs")
    rng = np.random.default_rng(4)
    blocked = tuple((int(x), int(y)) for x, y in rng.integers(0, 12, (20, 2)))
    g = _grid(14, 12, blocked)
    guide = Guidance.lanes(g, against=2.5)
    free = [c for c in range(14 * 12) if g.is_free(c)]
    for k in range(60):
        closed = frozenset(rng.choice(free, int(rng.integers(0, 40)), replace=False))
        sources = [int(c) for c in rng.choice(free, 1 + k % 3)]
        if k % 7 == 0:
            closed = closed | {sources[0]}
        got = guide._dijkstra(sources, closed)
        want = guide._dijkstra(sources, closed, reference=True)
        assert np.array_equal(got, want)
        for c in closed - set(sources):  # never entered
            assert np.isinf(got[c])
    # called with the types it was warmed with: it never compiles inside a plan
    assert len(module._kernels()[0].signatures) == 1


def test_the_compiled_rollout_gives_the_python_rollouts_paths() -> None:
    """The compiled rollout (PIBT's recursion on a stack) moves every agent as the
    Python one does, step by step, and leaves the agents as it does: crowded floors
    with racks, lanes or none, agents with no goal, tied priorities, floor closed
    to some agents (they leave it by their way out) and floor closed step by step;
    and it is called with the argument types it was compiled with at warm-up."""
    import copy
    import random

    from sim.traffic import pibt_kernel

    if pibt_kernel.kernel() is None:
        pytest.skip("numba is not installed here: only the Python rollout runs")
    pushed = 0
    for seed in range(300):
        rnd = random.Random(seed)
        nx, ny = rnd.randint(3, 12), rnd.randint(3, 10)
        blocked = tuple(
            (rnd.randrange(nx), rnd.randrange(ny)) for _ in range(nx * ny // 6)
        )
        g = _grid(nx, ny, blocked)
        guide = Guidance.lanes(g, rnd.choice([1.0, 3.0]))
        free = [c for c in range(nx * ny) if g.is_free(c)]
        wall = frozenset(rnd.sample(free, min(3, len(free))))
        agents = []
        for start in rnd.sample(free, rnd.randint(1, max(1, len(free) * 2 // 3))):
            goal = rnd.choice(free)
            dist = None if rnd.random() < 0.15 else guide.table(goal)
            prio = rnd.random() * 10 if seed % 3 else float(rnd.randint(0, 2))
            closed = wall if rnd.random() < 0.3 else frozenset()
            a = PibtAgent(
                start, dist, prio, rnd.random(), rnd.randint(-1, 7),
                goal if dist is not None else -1, closed,
            )  # fmt: skip
            if start in closed:
                a.exit = guide.exit_table(closed)
            agents.append(a)
        shut = {k: frozenset(rnd.sample(free, rnd.randint(0, 3))) for k in range(13)}
        steps, tie = rnd.randint(1, 12), rnd.randint(0, 5000)
        closed_at = shut.__getitem__ if seed % 2 else None
        ours, theirs = copy.deepcopy(agents), copy.deepcopy(agents)
        got = rollout(g.adjacency, guide.costs, g.nx, ours, steps, closed_at, 0.25, tie)
        want = rollout(
            g.adjacency, guide.costs, g.nx, theirs, steps, closed_at, 0.25, tie,
            reference=True,
        )  # fmt: skip
        assert got == want, f"seed {seed}"
        assert [(a.cell, a.heading, a.priority, a.exit is None) for a in ours] == [
            (a.cell, a.heading, a.priority, a.exit is None) for a in theirs
        ], f"seed {seed}"
        pushed += sum(p[-1] != p[0] for p in got)
    assert pushed > 1000  # the agents moved: the floors were not all locked solid
    assert len(pibt_kernel.kernel().signatures) == 1


def test_the_higher_priority_agent_pushes_the_other_round_a_bypass() -> None:
    """Head-on in a corridor with a three-cell bypass beside it: the urgent agent
    pushes the other, which gives way into the bypass, and both get through
    (priority inheritance with backtracking, where plain prioritised moves would
    lock)."""
    g = _grid(7, 2, blocked=tuple((ix, 1) for ix in (0, 1, 5, 6)))
    guide = Guidance.lanes(g, against=1.0)
    agents = _agents(guide, [(0, 6), (6, 0)], [10.0, 1.0])
    paths = rollout(g.adjacency, guide.costs, g.nx, agents, 20)
    _check_steps(g, paths)
    assert paths[0][-1] == 6 and paths[1][-1] == 0
    assert {9, 10, 11} & set(paths[1])  # it went round through the bypass


def test_a_crowd_on_an_open_floor_reaches_every_goal() -> None:
    """Twenty agents with goals shuffled over a 10x6 floor with racks: each reaches
    its goal within the rollout (it may be pushed off again later), with no
    conflict at any step (AIJ 2022, Thm. 2: every pair of adjacent cells lies on a
    cycle here), and most stay there."""
    racks = tuple((ix, iy) for ix in (2, 3, 6, 7) for iy in (2, 3))
    g = _grid(10, 6, racks)
    cells = [c for c in range(60) if g.is_free(c)]
    rng = np.random.default_rng(3)
    starts = [int(c) for c in rng.choice(cells, 20, replace=False)]
    goals = [int(c) for c in rng.permutation(starts)]
    guide = Guidance.lanes(g, against=2.0)
    agents = _agents(guide, list(zip(starts, goals, strict=True)))
    paths = rollout(g.adjacency, guide.costs, g.nx, agents, 80)
    _check_steps(g, paths)
    assert all(goal in p for p, goal in zip(paths, goals, strict=True))
    assert sum(p[-1] == goal for p, goal in zip(paths, goals, strict=True)) >= 15


def test_a_ring_waits_instead_of_rotating() -> None:
    """Four agents on a 2x2 square, each wanting the next one's cell: a rotation
    would need each to enter a cell before its occupant left, so all four wait;
    the dependency graph of the result has no cycle."""
    g = _grid(2, 2)
    guide = Guidance.lanes(g, against=1.0)
    # 0 -> 1 -> 3 -> 2 -> 0, clockwise
    agents = _agents(guide, [(0, 1), (1, 3), (3, 2), (2, 0)])
    out = pibt_step(g.adjacency, guide.costs, g.nx, agents)
    assert out == [0, 1, 3, 2]
    adg = DependencyGraph(
        g,
        {str(i): [a.cell, o] for i, (a, o) in enumerate(zip(agents, out, strict=True))},
    )
    assert not adg.has_cycle()


def test_following_is_allowed_and_ordered_by_the_dependency_graph() -> None:
    """A train of three agents in a row moves at once, each into the cell the next
    leaves: the dependency graph makes each wait for the one ahead."""
    g = _grid(6, 1)
    guide = Guidance.lanes(g, against=1.0)
    agents = _agents(guide, [(0, 3), (1, 4), (2, 5)])
    paths = rollout(g.adjacency, guide.costs, g.nx, agents, 3)
    _check_steps(g, paths)
    assert [p[1] for p in paths] == [1, 2, 3]
    adg = DependencyGraph(g, {str(i): p for i, p in enumerate(paths)})
    assert not adg.has_cycle()
    assert not adg.ready("0") and adg.ready("2")


def test_closed_cells_are_left_and_never_entered() -> None:
    """A cell closed from step 1 on (a team about to drive over it): the agent on
    it moves off first, and nobody enters it."""
    g = _grid(4, 3)
    guide = Guidance.lanes(g, against=1.0)
    agents = _agents(guide, [(5, 5), (4, 6)], [1.0, 5.0])
    closed = frozenset({5})
    paths = rollout(g.adjacency, guide.costs, g.nx, agents, 6, lambda k: closed)
    _check_steps(g, paths)
    assert all(5 not in (p[k] for p in paths) for k in range(1, 7))


def test_turns_cost_less_than_a_wait() -> None:
    """With headings, an agent facing away from its goal still moves towards it
    (a turn costs under a step) rather than waiting."""
    g = _grid(3, 1)
    guide = Guidance.lanes(g, against=1.0)
    a = PibtAgent(1, guide.table(2), 1.0, 0.0, 4, 2)  # faces -x, goal at +x
    assert pibt_step(g.adjacency, guide.costs, g.nx, [a], turn_penalty=0.45) == [2]


@pytest.mark.slow
def test_pibt_runs_a_generated_warehouse_to_the_end() -> None:
    """Every task of a small generated warehouse of single-robot tasks, all posted
    at once, done under PIBT traffic with no collision."""
    sc = generate_scenario(10, 40, 0.0, seed=2, rows=3, blocks=2, cross_aisle_m=3.5)
    sim = Simulation(sc, seed=0, executor=ExecutorParams(traffic="pibt"))
    m = sim.run(1500.0).metrics
    assert m["tasks_completed"] == m["tasks_total"] == 40
    assert sum(m["collisions"].values()) == 0
    traffic = m["traffic"]
    assert traffic["mode"] == "pibt"
    assert traffic["pibt_step_ms"] > 0
    lost = traffic["lost_robot_s"]
    assert lost["team_members_waiting"] == 0  # single-robot work only
    assert 0 <= lost["idle_while_work_waits"] <= 10 * m["sim_time_s"]
    assert lost["waiting_in_traffic"] == traffic["waiting_s"]


def test_a_pibt_run_calls_its_compiled_parts_as_they_were_compiled() -> None:
    """A generated warehouse with team tasks under PIBT calls the compiled rollout
    and guidance search with the types they were warmed with: neither compiles
    again inside a plan. In a fresh process, so other tests' calls do not count."""
    code = """
from app.simulation import Simulation
from sim import generate_scenario
from sim.executor import ExecutorParams
from sim.traffic import guidance, pibt_kernel
sc = generate_scenario(10, 20, 0.2, seed=1, rows=3, blocks=2, cross_aisle_m=3.5)
sim = Simulation(sc, seed=0, executor=ExecutorParams(traffic="pibt"))
m = sim.run(60.0).metrics
assert m["traffic"]["pibt_step_ms"] > 0
kernels = [pibt_kernel.kernel(), guidance._kernels()[0]]
print(*[len(k.signatures) if k is not None else "none" for k in kernels])
"""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    if "none" in out.stdout.split():
        pytest.skip("numba is not installed here: the Python passes run")
    assert out.stdout.split() == ["1", "1"]


def test_pibt_is_a_traffic_mode_and_others_are_refused() -> None:
    """The params name the three policies and refuse others with the field named."""
    assert ExecutorParams(traffic="pibt").traffic == "pibt"

    with pytest.raises(SimError, match="traffic must be one of"):
        ExecutorParams(traffic="lacam")


def test_check_layout_finds_dead_ends_and_bridges() -> None:
    """Two 3x3 rooms joined by a one-cell corridor with a spur: the corridor's
    cells are bridges (cut vertices), the spur's tip a dead end; an open room is
    clean."""
    free = np.zeros((3, 9), dtype=bool)
    free[:, 0:3] = True
    free[:, 6:9] = True
    free[1, 3:6] = True  # the corridor, row 1
    free[0, 4] = True  # a spur below its middle
    rep = check_layout(FloorGraph(free, 1.0))
    assert rep.dead_ends == (4,)
    assert set(rep.cut_vertices) == {11, 12, 13, 14, 15}
    assert rep.components == 1 and not rep.clean
    assert check_layout(_grid(4, 4)).clean


def test_the_cli_reports_the_layout(capsys: pytest.CaptureFixture[str]) -> None:
    """``dispatcher check-layout`` on a shipped scenario: one JSON report."""
    import json

    from app.cli import main

    assert main(["check-layout", "warehouse-demo", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["cells"] > 100 and rep["clean"] is True
    assert main(["check-layout", "no-such-scenario"]) == 2
    assert "no such file" in capsys.readouterr().err


# -- teams among PIBT robots -------------------------------------------------------


def _team_world(robots: list[tuple[str, list[float]]]) -> World:
    return World(
        parse_scenario(
            {
                "name": "pibt-team",
                "map": {"width": 30.0, "height": 12.0, "resolution": 0.25},
                "robots": [{"id": rid, "pose": pose} for rid, pose in robots],
            }
        )
    )


def test_a_member_waiting_at_its_slot_stands_and_is_not_pushed() -> None:
    """A gathering member that reached its slot is what stands in the plan, not an
    idle robot PIBT may push off (it was pushed, and its team never formed)."""
    world = _team_world(
        [("m1", [5.0, 4.0, 0.0]), ("m2", [14.0, 9.0, 0.0]), ("s1", [9.0, 2.0, 0.0])]
    )
    ex = Executor(world, PIBT)
    ex.assign(Job("team", ("m1", "m2"), (5.5, 6.0), (24.0, 6.0), spacing=2.0))
    run = ex.fleet.tasks["team"]
    assert run.team is not None
    while ex.time < 120 and not run.team.at_slot:
        ex.step()
    assert run.team.at_slot, "a member should reach its slot first"
    waiting = ex.fleet.robots[next(iter(run.team.at_slot))]
    st = ex._ctx.traffic
    assert st is not None
    sv = survey(ex._ctx, st, ex.fleet.points_of(slice(None)))
    assert waiting.id in {sid for sid, _, _ in sv.statics}
    assert waiting.id not in {a.id for _, a, _ in sv.movers}


def test_a_team_carrying_past_robots_never_waits_on_them_in_a_circle() -> None:
    """A team carries along the floor while robots cross its way under PIBT: no
    plan's dependency graph has a cycle (a robot entering the team's cell of the
    step before, as the team enters its, made each wait for the other), and all is
    done, the carry within a millimetre: the team's controller counts on the
    robots to keep out of its way (``cooperative``)."""
    world = _team_world(
        [
            ("m1", [3.0, 5.0, 0.0]),
            ("m2", [3.0, 7.5, 0.0]),
            ("s1", [15.0, 1.5, np.pi / 2]),
            ("s2", [17.5, 10.5, -np.pi / 2]),
        ]
    )
    ex = Executor(world, PIBT)
    ex.assign(Job("team", ("m1", "m2"), (5.0, 6.0), (26.0, 6.0), spacing=2.0))
    ex.assign(Job("a", ("s1",), (15.0, 2.5), (15.0, 10.5)))
    ex.assign(Job("b", ("s2",), (17.5, 9.5), (17.5, 1.5)))
    st = ex._ctx.traffic
    assert st is not None
    seen, done, checked, cooperative = -1, set(), 0, set()
    while ex.time < 600 and len(done) < 3:
        done |= {e.task for e in ex.step() if e.kind == "completed"}
        run = ex.fleet.tasks.get("team")
        if run is not None and run.team is not None and run.team.controller:
            cooperative.add(run.team.controller.cooperative)
        if st.replans != seen and st.adg is not None and "team:team" in st.plans:
            seen = st.replans
            assert not st.adg.has_cycle()
            checked += 1
    assert done == {"team", "a", "b"}
    assert checked > 0
    assert cooperative == {True}
    assert ex.records[0].carry_max_interdistance_error_m < 1e-3
    assert ex.team_wait_s > 0  # the first member at its slot waited for the other
    assert ex.driving_s > 0
    assert world.collisions.robot_robot == 0


def test_a_team_on_floor_another_team_gathers_on_can_still_leave() -> None:
    """A team carrying off its pickup while a second team starts gathering beside
    it: the carrier's body lies on floor the gathering team holds. It moves off
    and delivers, rather than standing until the other team has gone (in quick-20
    it stood for good: a member of the other team was on its far side)."""
    world = _team_world(
        [
            ("a1", [12.0, 6.0, np.pi]),
            ("a2", [14.5, 6.0, np.pi]),
            ("b1", [2.0, 6.0, 0.0]),
            ("b2", [27.0, 9.0, np.pi]),
        ]
    )
    ex = Executor(world, PIBT)
    ex.assign(Job("a", ("a1", "a2"), (13.25, 6.0), (3.0, 9.5), spacing=2.5))
    run = ex.fleet.tasks["a"]
    while ex.time < 120 and not run.lifted:
        ex.step()
    assert run.lifted, "team a should lift its load first"
    ex.assign(Job("b", ("b1", "b2"), (16.0, 6.0), (26.0, 3.0), spacing=2.0))
    done: dict[str, float] = {}
    while ex.time < 400 and len(done) < 2:
        done |= {e.task: ex.time for e in ex.step() if e.kind == "completed"}
    assert set(done) == {"a", "b"}
    assert done["a"] < done["b"], "team a waited for team b to leave"
    assert world.collisions.robot_robot == 0


@pytest.mark.parametrize("mode", ["pibt", "planned"])
def test_the_watchdog_sends_a_robot_stalled_on_its_plan_off_on_its_own(
    mode: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A robot whose planned drive never moves it (something the plan cannot see
    holds it) is found by the watchdog and driven on its own, and its task ends;
    before, it waited for good."""
    import sim.executor.single as single

    drive = single.targets

    def stuck_on_plans(ctx, rows, points):  # type: ignore[no-untyped-def]
        goals, final, which = drive(ctx, rows, points)
        for i, k in enumerate(rows):
            r = ctx.fleet.robots[k]
            if r.id == "a" and r.plan_limit is not None:
                goals[i], final[i] = np.nan, False  # held still
        return goals, final, which

    monkeypatch.setattr(single, "targets", stuck_on_plans)
    world = _team_world([("a", [3.0, 3.0, 0.0]), ("b", [3.0, 9.0, 0.0])])
    params = ExecutorParams(traffic=mode, traffic_watchdog_s=10.0)
    ex = Executor(world, params)
    ex.assign(Job("t", ("a",), (8.0, 3.0), (20.0, 6.0)))
    ex.assign(Job("u", ("b",), (8.0, 9.0), (20.0, 9.0)))
    events: list[str] = []
    done: set[str] = set()
    while ex.time < 200 and len(done) < 2:
        for e in ex.step():
            events.append(e.kind)
            if e.kind == "completed":
                done.add(e.task or "")
    assert done == {"t", "u"}
    assert ex.fleet.counts.rescues >= 1 and "stalled" in events


def test_diagonals_are_taken_only_past_clear_corners() -> None:
    """On 8-connected cells an agent crosses open floor diagonally, but not past a
    corner cell someone stands on (it would pass closer than a cell apart)."""
    free = np.ones((3, 3), dtype=bool)
    g = FloorGraph(free, 1.0, diagonal=True)
    guide = Guidance.lanes(g, against=1.0)
    alone = PibtAgent(0, guide.table(4), 1.0, 0.0, -1, 4)
    assert pibt_step(g.adjacency, guide.costs, g.nx, [alone]) == [4]
    mover = PibtAgent(0, guide.table(4), 1.0, 0.0, -1, 4)
    corner = PibtAgent(1, None, 0.0)  # idle, standing beside the diagonal
    out = pibt_step(g.adjacency, guide.costs, g.nx, [mover, corner])
    assert out[0] != 4  # round by a straight move instead


def test_pibt_crowd_on_diagonal_cells_keeps_corners_clear() -> None:
    """A crowd on an open 8-connected floor: no diagonal move passes a corner cell
    another agent is on before or after the step, and every goal is reached."""
    free = np.ones((6, 6), dtype=bool)
    g = FloorGraph(free, 1.0, diagonal=True)
    guide = Guidance.lanes(g, against=1.0)
    pairs = [(0, 35), (35, 0), (5, 30), (30, 5), (14, 21), (21, 14)]
    agents = _agents(guide, pairs)
    paths = rollout(g.adjacency, guide.costs, g.nx, agents, 16)
    for k in range(1, 17):
        cells_before = {p[k - 1] for p in paths}
        cells_after = {p[k] for p in paths}
        for p in paths:
            for c in g.corners(p[k - 1], p[k]):
                assert c not in cells_before and c not in cells_after
    assert [p[-1] for p in paths] == [goal for _, goal in pairs]


def test_a_team_held_short_of_its_spot_sets_down_as_near_as_it_gets() -> None:
    """Something on the spot keeps a carrying team 0.2 m short of it (here its
    controller stops it there). It sets down as near as it gets once it has stood
    a stall window, even under PIBT's plans a second apart: each plan used to
    clear its progress window, so it stood there for good (dense-40)."""
    from dataclasses import replace as with_

    world = _team_world([("m1", [3.0, 5.0, 0.0]), ("m2", [3.0, 7.5, 0.0])])
    ex = Executor(world, PIBT)
    ex.assign(Job("team", ("m1", "m2"), (5.0, 6.0), (20.0, 6.0), spacing=2.0))
    run = ex.fleet.tasks["team"]
    assert run.team is not None
    while ex.time < 300 and not run.team.final:
        ex.step()
    ctl = run.team.controller
    assert run.team.final and ctl is not None
    step = ctl.step

    def held_short(*args: object, **kwargs: object) -> tuple:
        u, rep = step(*args, **kwargs)
        if rep.goal_distance < 0.2:  # the spot's obstacle: no closer than this
            return u * 0.0, with_(rep, goal_distance=0.2)
        return u, rep

    ctl.step = held_short  # type: ignore[method-assign]
    st = ex._ctx.traffic
    assert st is not None
    plans, done = st.replans, set()
    while ex.time < 360 and "team" not in done:
        done |= {e.task for e in ex.step() if e.kind == "completed"}
    assert done == {"team"}
    assert st.replans > plans  # plans went on while it stood
    err = ex.records[0].final_position_error_m
    assert err is not None and 0.15 < err < 0.3


def test_a_member_kept_off_its_slot_under_pibt_still_lets_its_team_form() -> None:
    """A robot stopped just past a member's slot, on the member's way in, keeps it
    short of the slot. Its team-mate waits at its own; after a watchdog period
    boxed in the member counts as there and the team forms (S1 sorts the shape
    out). Under plans made every few seconds it was never seen stuck, and the team
    gathered for good (dense-80, a member standing in a team-mate's way)."""
    world = _team_world(
        [("m1", [5.0, 4.0, 0.0]), ("m2", [14.0, 9.0, 0.0]), ("x", [28.0, 1.0, 0.0])]
    )
    ex = Executor(world, PIBT)
    ex.assign(Job("team", ("m1", "m2"), (8.0, 6.0), (24.0, 6.0), spacing=2.0))
    run = ex.fleet.tasks["team"]
    team = run.team
    assert team is not None and team.slots is not None
    k = run.members.index(ex.fleet.by_id["m2"].index)
    slot = team.slots[k]
    away = (slot - np.array([8.0, 6.0])) / np.hypot(*(slot - np.array([8.0, 6.0])))
    x = ex.fleet.by_id["x"].index
    world.poses[x, :2] = slot + 0.8 * away - world.model.offset * np.array([1.0, 0])
    ex.fleet.estimate[x] = world.poses[x]
    ex.set_offline("x")
    while ex.time < 150 and run.phase is Phase.GATHERING:
        ex.step()
    assert run.phase is not Phase.GATHERING
    assert len(team.at_slot) == 2


def test_robots_stand_with_their_bodies_on_their_cells_centres() -> None:
    """Under PIBT a robot done with its work stands with its body, not its control
    point (a wheel offset ahead), on its cell's centre: two robots on neighbouring
    cells facing apart would otherwise stand 0.4 m nearer than the cells allow."""
    sc = generate_scenario(6, 6, 0.0, seed=3, rows=3, blocks=2, cross_aisle_m=3.5)
    sim = Simulation(sc, seed=0, executor=PIBT)
    m = sim.run(400.0).metrics
    assert m["tasks_completed"] == m["tasks_total"] == 6
    robots = sim.executor.fleet.robots
    for _ in range(2000):  # until every robot is idle (moved aside, parked)
        if all(r.goal is None for r in robots):
            break
        sim.tick()
    for _ in range(100):
        sim.tick()
    assert all(r.goal is None for r in robots)
    st = sim.executor.traffic.state
    assert st is not None
    g = st.graph
    poses = sim.world.poses
    offsets = []
    for r in robots:
        body = poses[r.index, :2]
        cell = g.cell_at(body)
        assert cell is not None
        offsets.append(float(np.hypot(*(body - np.array(g.center(cell))))))
    assert max(offsets) < 0.06, offsets


def test_a_robot_on_its_goal_cell_is_not_pushed_off_before_it_arrives(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On its goal's cell a robot still has its goal point to reach (within
    ``arrive_m``; a cell is 1.25 m): it outranks every robot still on its way, on
    the cell and once back on it, so PIBT sends the others round (pushed off, it
    came back round for minutes on dense-40's dock row). Robots leaving floor
    closed to them still go first."""
    import sim.executor.pibt as executor_pibt

    seen: list[list[tuple[int, int, float, float]]] = []
    real = executor_pibt.rollout

    def spy(adjacent, move_cost, nx, agents, *args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append([(a.cell, a.goal, a.priority, a.base) for a in agents])
        return real(adjacent, move_cost, nx, agents, *args, **kwargs)

    monkeypatch.setattr(executor_pibt, "rollout", spy)
    world = _team_world([("a", [5.0, 6.0, 0.0]), ("b", [1.5, 6.0, 0.0])])
    ex = Executor(world, PIBT)
    ex.assign(Job("b-trip", ("b",), (28.0, 6.0), (28.0, 2.0)))
    for _ in range(100):  # b on its way a while: its priority grows
        ex.step()
    ex.assign(Job("a-trip", ("a",), (5.45, 6.3), (25.0, 2.0)))
    while ex.time < 20.0 and ex.phase("a-trip") is Phase.TO_PICKUP:
        ex.step()
    assert ex.phase("a-trip") is Phase.CARRYING
    at_goal = [
        (prio, base, others)
        for agents in seen
        for (cell, goal, prio, base), others in (
            (agents[k], [x for j, x in enumerate(agents) if j != k])
            for k in range(len(agents))
        )
        if cell == goal >= 0
    ]
    assert at_goal, "robot a should have planned from its goal cell"
    for prio, base, others in at_goal:
        # (a robot leaving floor closed to it, +500, outranks everyone)
        on_the_way = [p for cell, goal, p, _ in others if 0 <= goal != cell and p < 500]
        assert all(prio > p and base > p for p in on_the_way), (prio, base, others)

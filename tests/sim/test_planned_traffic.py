"""Planned traffic in the executor (``ExecutorParams(traffic="planned")``) and the
library pieces it added: bodies that hold cells off the grid, team shapes as
footprints, members that share their team's floor, idle robots pushed aside."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.simulation import Simulation
from sim import World, generate_scenario, parse_scenario
from sim.errors import SimError
from sim.executor import ExecEvent, Executor, ExecutorParams, Job, planned
from sim.executor.state import Phase
from sim.traffic import (
    Agent,
    DependencyGraph,
    FloorGraph,
    Hold,
    ReservationConflict,
    ReservationTable,
    find_conflicts,
    footprints,
    plan_fleet,
    plan_path,
)

PLANNED = ExecutorParams(traffic="planned")


def _open(nx: int, ny: int) -> FloorGraph:
    return FloorGraph(np.ones((ny, nx), dtype=bool), 1.0)


def _cell(g: FloorGraph, ix: int, iy: int) -> int:
    return iy * g.nx + ix


# -- the library ---------------------------------------------------------------


def test_a_hold_covers_the_start_then_the_cell_and_the_goal_after() -> None:
    """A robot between cells holds both where it stands, its own once it has
    driven onto its centre; at an off-grid goal it holds the cells round it as
    well as its own, from when it arrives."""
    g = _open(6, 1)
    hold = Hold(frozenset({0, 1}), frozenset({5}), 4)
    cover = footprints(g, [0, 0, 1, 2, 3, 4, 4], 0, hold)
    assert cover[0] == {0, 1} and cover[1] == {0}
    assert cover[2] == {1} and cover[4] == {3}
    assert cover[5] == cover[6] == {4, 5}


def test_a_team_shape_footprint_holds_only_its_members_cells() -> None:
    """A two-robot team as offsets: it covers the two ends, not the disc round
    them, so a robot may stand between... nowhere it covers."""
    g = _open(7, 7)
    shape = ((-1, 0), (1, 0))
    table = ReservationTable(g)
    table.reserve("team", [_cell(g, 3, 3)], 0, shape)
    assert table.holder(_cell(g, 2, 3), 4) == "team"
    assert table.holder(_cell(g, 4, 3), 4) == "team"
    assert table.holder(_cell(g, 3, 4), 4) is None
    with pytest.raises(ReservationConflict):
        table.reserve("robot", [_cell(g, 4, 4), _cell(g, 4, 3)], 0)


def test_members_share_their_teams_floor_and_keep_others_out() -> None:
    """Members may enter the floor their team holds; nobody else may, and members
    keep apart from each other."""
    g = _open(5, 5)
    table = ReservationTable(g, shares={"m1": "zone", "m2": "zone"})
    table.reserve("zone", [_cell(g, 2, 2)], 0, 1.0)
    table.reserve("m1", [_cell(g, 0, 2), _cell(g, 1, 2)], 0)  # into the zone
    with pytest.raises(ReservationConflict):
        table.reserve("other", [_cell(g, 0, 1), _cell(g, 1, 2)], 0)
    with pytest.raises(ReservationConflict):
        table.reserve("m2", [_cell(g, 1, 1), _cell(g, 1, 2)], 0)  # m1's cell
    assert table.free_after([_cell(g, 1, 2)], "other") is None  # parked for good


def test_free_after_is_the_step_the_last_other_agent_leaves() -> None:
    g = _open(4, 1)
    table = ReservationTable(g)
    table.reserve("a", [0, 1, 2], 0, park=False)
    assert table.free_after([1], "b") == 2
    assert table.free_after([3], "b") == 0


def test_an_idle_robot_in_the_way_is_pushed_aside() -> None:
    """An agent with nowhere to be (``anywhere``) planned after one that must pass
    through its cell steps off the line and parks where nobody needs it."""
    free = np.zeros((2, 6), dtype=bool)
    free[0, :] = True
    free[1, 3] = True  # a bay beside the aisle
    g = FloorGraph(free, 1.0)
    mover = Agent("m", _cell(g, 0, 0), _cell(g, 5, 0))
    idle = Agent("i", _cell(g, 3, 0), _cell(g, 3, 0), anywhere=True)
    paths, stuck = plan_fleet(g, [mover, idle])
    assert stuck == []
    assert paths["m"][-1] == _cell(g, 5, 0)
    assert paths["i"][-1] == _cell(g, 3, 1)  # into the bay
    assert not find_conflicts(g, paths)
    assert not DependencyGraph(g, paths).has_cycle()


def test_a_committed_window_ends_where_the_agent_may_wait() -> None:
    """With ``commit``, a path is cut at the horizon, at a cell nobody planned
    later needs (so holding it until the next plan is safe)."""
    from sim.traffic import PlanParams

    g = _open(20, 1)
    table = ReservationTable(g)
    path = plan_path(g, table, Agent("a", 0, 19), 0, PlanParams(horizon=5, commit=True))
    assert path == [0, 1, 2, 3, 4, 5]


# -- the executor --------------------------------------------------------------


def _scenario(robots: list[tuple[str, list[float]]], racks: list[list[float]]) -> Any:
    return parse_scenario(
        {
            "name": "planned",
            "map": {"width": 30.0, "height": 12.0, "resolution": 0.25, "racks": racks},
            "robots": [{"id": rid, "pose": pose} for rid, pose in robots],
        }
    )


def _run(ex: Executor, max_time: float, done: int) -> list[ExecEvent]:
    events: list[ExecEvent] = []
    while ex.time < max_time:
        events.extend(ex.step())
        if sum(e.kind == "completed" for e in events) >= done:
            break
    return events


def test_traffic_mode_is_validated() -> None:
    with pytest.raises(SimError, match="traffic must be"):
        ExecutorParams(traffic="fast")


def test_a_planned_robot_picks_and_drops() -> None:
    """One robot on planned cells: the same phases as ever, and it ends on the
    dropoff point, off the grid's centres."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0])], []))
    ex = Executor(world, PLANNED)
    events = ex.assign(Job("t", ("a",), (10.3, 2.2), (20.1, 8.4)))
    events += _run(ex, 200, 1)
    assert [e.detail for e in events if e.kind == "phase"] == ["to_pickup", "carrying"]
    assert events[-1].kind == "completed"
    assert np.hypot(*(world.points[0] - (20.1, 8.4))) < 0.15
    assert ex.replans >= 2  # a plan per goal at least


def test_head_on_in_a_one_lane_aisle_resolves_without_a_give_up() -> None:
    """Two robots swap ends through an aisle one robot wide: the plan sends one
    through first while the other waits outside, no deadlock, no collision."""
    racks = [[8.0, 0.0, 22.0, 4.8], [8.0, 6.45, 22.0, 12.0]]  # aisle 1.65 m wide
    y = 5.625  # the row of cells through it
    world = World(_scenario([("a", [3.0, y, 0.0]), ("b", [27.0, y, np.pi])], racks))
    ex = Executor(world, PLANNED)
    ex.assign(Job("ta", ("a",), (4.0, y), (26.0, y)))
    ex.assign(Job("tb", ("b",), (26.0, y), (4.0, y)))
    events = _run(ex, 400, 2)
    done = {e.task for e in events if e.kind == "completed"}
    assert done == {"ta", "tb"}
    assert not [e for e in events if e.kind == "failed"]
    assert ex.deadlocks == 0
    assert world.collisions.robot_robot == 0 and world.collisions.robot_rack == 0


def test_a_small_dense_warehouse_runs_to_the_end_on_planned_traffic() -> None:
    """Every task posted at once in a small generated warehouse: all done, no
    collision, no deadlock episode, and the simulate JSON's traffic keys."""
    sc = generate_scenario(6, 12, 0.0, seed=1, rows=3, blocks=1, cross_aisle_m=3.5)
    sim = Simulation(sc, seed=0, executor=PLANNED)
    m = sim.run(1500).metrics
    assert m["tasks_completed"] == m["tasks_total"] == 12
    assert sum(m["collisions"].values()) == 0
    assert m["deadlocks"]["detected"] == 0
    traffic = m["traffic"]
    assert traffic["mode"] == "planned"
    assert traffic["replans"] > 0 and traffic["planned_travel_s"] > 0
    assert traffic["waiting_s"] >= 0


# -- diagonal moves --------------------------------------------------------------


def test_a_diagonal_move_holds_the_cells_beside_it() -> None:
    """Crossing a 2 x 2 block diagonally passes closer than a cell to both other
    cells: nobody may stand on them or cross the other diagonal in that step."""
    g = FloorGraph(np.ones((2, 2), dtype=bool), 1.0, diagonal=True)
    assert set(g.corners(0, 3)) == {1, 2} and g.corners(0, 1) == ()
    table = ReservationTable(g)
    table.reserve("a", [0, 3], 0, park=False)
    assert table.holder(1, 0) == "a" and table.holder(2, 0) == "a"
    with pytest.raises(ReservationConflict):
        table.reserve("b", [1, 2], 0, park=False)  # the other diagonal


def test_no_diagonal_cuts_past_a_blocked_cell() -> None:
    free = np.ones((2, 2), dtype=bool)
    free[0, 1] = False
    g = FloorGraph(free, 1.0, diagonal=True)
    assert 3 not in g.neighbours(0)
    path = plan_path(g, ReservationTable(g), Agent("a", 0, 3))
    assert path == [0, 2, 3]


def test_diagonal_plans_keep_an_acyclic_order_and_robots_apart() -> None:
    """Random agents on an 8-connected floor: the plan's order of passage (corners
    included) has no cycle, and executing it move by move in random order never
    puts two agents on one cell or one beside another's diagonal."""
    import random

    rng = random.Random(3)
    g = FloorGraph(np.ones((6, 6), dtype=bool), 1.0, diagonal=True)
    for trial in range(20):
        cells = rng.sample(range(36), 10)
        agents = [Agent(f"a{k}", cells[2 * k], cells[2 * k + 1]) for k in range(5)]
        paths, _ = plan_fleet(g, agents)
        adg = DependencyGraph(g, paths)
        assert not adg.has_cycle(), trial
        at = {a: p[0] for a, p in paths.items()}
        for _ in range(500):
            if adg.finished():
                break
            for a in rng.sample(list(paths), len(paths)):
                if not adg.ready(a):
                    continue
                m = adg.complete(a)
                beside = set(g.corners(m.src, m.dst)) | {m.dst}
                assert not beside & {c for b, c in at.items() if b != a}, trial
                at[a] = m.dst
        assert adg.finished(), trial


def test_a_team_and_single_robots_crossing_keep_the_team_whole() -> None:
    """A two-robot team carries across the floor while two robots cross its way:
    every task is done, the team is never released short-handed or failed, and
    nobody touches."""
    world = World(
        _scenario(
            [
                ("m1", [3.0, 5.0, 0.0]),
                ("m2", [3.0, 7.5, 0.0]),
                ("s1", [15.0, 1.5, np.pi / 2]),
                ("s2", [17.5, 10.5, -np.pi / 2]),
            ],
            [],
        )
    )
    ex = Executor(world, PLANNED)
    ex.assign(Job("team", ("m1", "m2"), (5.0, 6.0), (26.0, 6.0), spacing=2.0))
    ex.assign(Job("a", ("s1",), (15.0, 2.5), (15.0, 10.5)))
    ex.assign(Job("b", ("s2",), (17.5, 9.5), (17.5, 1.5)))
    events = _run(ex, 600, 3)
    assert {e.task for e in events if e.kind == "completed"} == {"team", "a", "b"}
    assert not [e for e in events if e.kind in ("failed", "released")]
    assert world.collisions.robot_robot == 0


# -- one-way lanes -------------------------------------------------------------


def test_a_one_way_aisle_is_driven_only_its_way() -> None:
    """Two one-robot aisles, the lower declared one-way +x: a robot going -x
    takes the upper one, though the lower is its straight way."""
    sc = parse_scenario(
        {
            "name": "one-way",
            "map": {
                "width": 30.0,
                "height": 12.0,
                "racks": [[8, 0, 22, 3.55], [8, 5.2, 22, 6.05], [8, 7.7, 22, 12]],
                "one_way": [{"rect": [8, 3.55, 22, 5.2], "direction": "+x"}],
            },
            "robots": [{"id": "a", "pose": [26.0, 4.375, np.pi]}],
        }
    )
    world = World(sc)
    ex = Executor(world, PLANNED)
    ex.assign(Job("t", ("a",), (25.0, 4.375), (4.0, 4.375)))
    ys = []
    events: list[ExecEvent] = []
    while ex.time < 300 and not any(e.kind == "completed" for e in events):
        events.extend(ex.step())
        if 14.0 < world.points[0][0] < 16.0:
            ys.append(float(world.points[0][1]))
    assert any(e.kind == "completed" for e in events)
    assert ys and min(ys) > 6.0  # through the upper aisle


@pytest.mark.parametrize(
    ("lane", "message"),
    [
        ({"rect": [8, 3, 22, 5], "direction": "x"}, "direction"),
        ({"rect": [8, 3, 40, 5], "direction": "+x"}, r"one_way\[0\] extends beyond"),
        ({"rect": [8, 5, 22, 3], "direction": "-y"}, r"one_way\[0\] needs x_min"),
    ],
)
def test_one_way_lanes_are_validated(lane: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_scenario(
            {
                "name": "bad",
                "map": {"width": 30.0, "height": 12.0, "one_way": [lane]},
                "robots": [{"id": "a", "pose": [1.0, 1.0, 0.0]}],
            }
        )


@pytest.mark.parametrize("reference", [False, True])
def test_gate_pairs_are_the_dense_pairs(reference: bool) -> None:
    """The gate check's pairs from the grid (or a k-d tree) are those the dense
    distance matrix gives, in its order, the test strict at the gate."""
    from sim.neighbours import SMALL, pairs_near

    def _pairs_near(at, pts, gate):
        return pairs_near(at, pts, gate, reference=reference)

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 30, (200, 2))
    on_gate = pts[:5] + np.array([0.6, 0.0])
    at = np.vstack([rng.uniform(0, 30, (150, 2)), on_gate])
    gate = 0.6  # the last five targets sit on the gate of a robot
    ks, js = _pairs_near(at, pts, gate)
    d = np.hypot(pts[None, :, 0] - at[:, None, 0], pts[None, :, 1] - at[:, None, 1])
    dk, dj = np.nonzero(d < gate)
    assert len(pts) > SMALL and len(ks) > 0
    assert ks.tolist() == dk.tolist() and js.tolist() == dj.tolist()
    # a crowd round one target: more robots within the gate than the tree is
    # first asked for, all of them found
    crowd = np.vstack([pts, at[3] + rng.uniform(-0.4, 0.4, (30, 2))])
    ks, js = _pairs_near(at, crowd, gate)
    d = np.hypot(crowd[None, :, 0] - at[:, None, 0], crowd[None, :, 1] - at[:, None, 1])
    dk, dj = np.nonzero(d < gate)
    assert int((dk == 3).sum()) > 20
    assert ks.tolist() == dk.tolist() and js.tolist() == dj.tolist()


def test_holds_taken_together_are_those_claimed_body_by_body() -> None:
    """The survey's holds, covered for every robot at once, are the cells each body
    wins claimed one body at a time: nearest claimant, a team before a robot, ties
    to the lesser id; robots at the floor's edge and on a cell's corners included."""
    from sim.executor.planned import _covered, _own

    rng = np.random.default_rng(3)
    g = FloorGraph(np.ones((14, 20), dtype=bool), 0.8)
    for trial in range(20):
        pts = rng.uniform(-0.3, [16.3, 11.5], (40, 2))
        pts[:4] = np.round(pts[:4] / 0.4) * 0.4  # on cell edges: distance ties
        pts[4] = pts[5]  # two robots on one point: the lesser id wins
        bodies: list[tuple[str, Any, float, int]] = [
            (f"r{k:02d}" if k % 3 else f"q{k}", pts[k], 1.2, 1) for k in range(40)
        ]
        bodies.append(("team:t", rng.uniform(2, [14, 9], (3, 2)), 1.2, 0))
        bodies.append(("r-far", pts[7], 0.5 + trial * 0.05, 1))
        claims: dict[int, tuple[int, float, str]] = {}
        for bid, pt, reach, rank in bodies:
            for c, d in zip(*_covered(g, pt, reach), strict=True):
                if c not in claims or (rank, d, bid) < claims[c]:
                    claims[c] = (rank, d, bid)
        want: dict[str, set[int]] = {b[0]: set() for b in bodies}
        for c, (_, _, bid) in claims.items():
            want[bid].add(c)
        got = _own(g, bodies)
        assert {b: set(cs) for b, cs in got.items()} == want
        assert sum(len(cs) for cs in got.values()) == len(claims) > 0


def test_the_plan_key_changes_with_a_goal_a_task_or_a_robot_going_offline() -> None:
    """What a plan was made for: a goal moved by a centimetre or more, a task taken
    or a phase passed, a robot offline all ask for a new plan; a goal moved by a
    millimetre, or nothing, does not."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0]), ("b", [4.0, 2.0, 0.0])], []))
    ex = Executor(world, PLANNED)
    ctx = ex._ctx
    idle = planned._key(ctx)
    assert planned._key(ctx) == idle
    ex.assign(Job("t", ("a",), (10.3, 2.2), (20.1, 8.4)))
    working = planned._key(ctx)
    assert working != idle
    a = ex.fleet.robots[0]
    assert a.goal is not None
    a.goal = a.goal + np.array([0.001, 0.0])
    assert planned._key(ctx) == working
    a.goal = a.goal + np.array([0.02, 0.0])
    moved = planned._key(ctx)
    assert moved != working
    ex.fleet.tasks["t"].phase = Phase.CARRYING
    carrying = planned._key(ctx)
    assert carrying != moved
    ex.fleet.robots[1].online = False
    assert planned._key(ctx) != carrying


def test_robots_with_no_parking_place_drive_back_to_where_they_started() -> None:
    """A floor with no parking places: each robot, its task done, drives back to
    the cell centre nearest where it started, the other robot staying on its own."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0]), ("b", [2.6, 9.4, 0.0])], []))
    ex = Executor(world, ExecutorParams(traffic="pibt"))
    ex.assign(Job("t", ("b",), (10.3, 8.2), (20.1, 8.4)))
    _run(ex, 200, 1)
    while ex.time < 260:
        ex.step()
    st = ex.traffic.state
    for k, start in enumerate([(2.0, 2.0), (2.6, 9.4)]):
        cell = st.graph.cell_at(start)
        assert cell is not None
        home = st.graph.center(cell)
        assert np.hypot(*(world.points[k] - home)) < 0.3, k

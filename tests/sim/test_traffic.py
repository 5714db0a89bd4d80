"""Planned traffic: the reservation table, space-time planning, and the dependency
graph that keeps the planned order of passage under delays."""

from __future__ import annotations

import random

import numpy as np
import pytest

from sim.traffic import (
    Agent,
    DependencyGraph,
    FloorGraph,
    PlanParams,
    ReservationConflict,
    ReservationTable,
    find_conflicts,
    plan_fleet,
    plan_path,
)


def _open(nx: int, ny: int) -> FloorGraph:
    return FloorGraph(np.ones((ny, nx), dtype=bool), 1.0)


@pytest.fixture
def one_lane() -> FloorGraph:
    """Two 3 x 5 rooms joined by a 6-cell aisle one robot wide (row 2)."""
    free = np.zeros((5, 12), dtype=bool)
    free[:, :3] = True
    free[:, 9:] = True
    free[2, 3:9] = True
    return FloorGraph(free, 1.0)


def _cell(g: FloorGraph, ix: int, iy: int) -> int:
    return iy * g.nx + ix


# -- the reservation table ---------------------------------------------------


def test_a_held_cell_is_refused_to_another_agent() -> None:
    """Vertex conflict: a second path through a cell held at that step is refused,
    and the refusal leaves nothing of it held."""
    g = _open(5, 1)
    table = ReservationTable(g)
    table.reserve("a", [0, 1, 2, 3], 0)
    with pytest.raises(ReservationConflict):
        table.reserve("b", [4, 3, 2], 0)  # b at 2 at step 2, as a is
    assert table.holder(4, 0) is None and table.holder(2, 2) == "a"
    table.reserve("b", [4], 10)  # later, after a parked at 3: 4 is free
    assert table.holder(4, 11) == "b"


def test_a_swap_is_an_edge_conflict() -> None:
    """Two agents trading cells in one step are refused even without sharing a
    cell at a whole step."""
    g = _open(2, 1)
    table = ReservationTable(g)
    table.reserve("a", [0, 1], 0, park=False)
    with pytest.raises(ReservationConflict, match="cannot hold"):
        table.reserve("b", [1, 0], 0, park=False)


def test_team_footprints_reserve_every_cell_they_cover() -> None:
    """A team of footprint radius 1 holds the cells round its centre: a robot may
    not pass beside it, only clear of it."""
    g = _open(7, 7)
    table = ReservationTable(g)
    table.reserve("team", [_cell(g, 3, 3)], 0, radius=1)
    beside = _cell(g, 4, 3)
    assert table.holder(beside, 5) == "team"
    assert table.free([_cell(g, 5, 3)], 5, "robot")
    with pytest.raises(ReservationConflict):
        table.reserve("robot", [_cell(g, 5, 3), beside], 0)
    assert find_conflicts(
        g, {"team": [_cell(g, 3, 3)], "robot": [beside]}, radii={"team": 1}
    )


def test_releasing_frees_what_an_agent_held() -> None:
    g = _open(3, 1)
    table = ReservationTable(g)
    table.reserve("a", [0, 1, 2], 0)
    table.release("a")
    assert all(table.holder(c, t) is None for c in range(3) for t in range(5))
    table.reserve("b", [2, 1, 0], 0)  # the way a held is now b's


# -- planning ----------------------------------------------------------------


def test_head_on_in_a_one_lane_aisle_resolves(one_lane: FloorGraph) -> None:
    """Two robots meeting head-on in a one-robot aisle: the first (by priority)
    goes straight through, the second makes way for it, and both arrive,
    conflict-free."""
    g = one_lane
    a = Agent("a", _cell(g, 0, 2), _cell(g, 11, 2))
    b = Agent("b", _cell(g, 11, 2), _cell(g, 0, 2))
    paths, stuck = plan_fleet(g, [a, b])
    assert stuck == []
    assert paths["a"][-1] == a.goal and paths["b"][-1] == b.goal
    assert find_conflicts(g, paths) == []
    assert len(paths["a"]) == 12  # straight through, no wait
    assert len(paths["b"]) > 12  # it made way


def test_a_team_and_robots_crossing_plan_round_its_footprint() -> None:
    """A team (radius 1) crossing the paths of single robots: nobody enters its
    footprint, every agent arrives."""
    g = _open(9, 9)
    agents = [
        Agent("team", _cell(g, 1, 4), _cell(g, 7, 4), radius=1),
        Agent("r1", _cell(g, 4, 0), _cell(g, 4, 8)),
        Agent("r2", _cell(g, 5, 8), _cell(g, 5, 0)),
    ]
    paths, stuck = plan_fleet(g, agents)
    assert stuck == []
    assert find_conflicts(g, paths, radii={"team": 1}) == []
    assert all(paths[a.id][-1] == a.goal for a in agents)


@pytest.mark.parametrize("seed", range(25))
def test_random_small_grids_every_agent_arrives_without_conflict(seed: int) -> None:
    """Property: on random 8 x 8 grids with scattered shelves and up to five agents
    (distinct starts and goals in one free region), prioritized space-time
    planning brings everyone to its goal and the independent check finds no
    vertex or edge conflict."""
    rng = np.random.default_rng(seed)
    free = rng.random((8, 8)) > 0.15
    g = FloorGraph(free, 1.0)
    cells = [c for c in range(64) if g.is_free(c)]
    d = g.distances_to(cells[0])
    region = [c for c in cells if np.isfinite(d[c])]
    n = min(int(rng.integers(2, 6)), len(region) // 2)
    picks = rng.choice(len(region), size=2 * n, replace=False)
    agents = [
        Agent(f"a{k}", region[picks[2 * k]], region[picks[2 * k + 1]]) for k in range(n)
    ]
    paths, stuck = plan_fleet(g, agents, params=PlanParams(max_expansions=50_000))
    assert find_conflicts(g, paths) == []
    for a in agents:
        if a.id in paths:
            assert paths[a.id][0] == a.start and paths[a.id][-1] == a.goal
    # prioritized planning may give up on an agent whose way a parked one closes;
    # on these grids it does so rarely, and never silently
    assert len(stuck) <= 1 and set(stuck) | set(paths) == {a.id for a in agents}


def test_a_window_plans_conflicts_near_only() -> None:
    """With a horizon, reservations beyond it are ignored: the path still reaches
    the goal, along the plain shortest path past the window."""
    g = _open(20, 1)
    table = ReservationTable(g)
    table.reserve("far", [15], 15, park=False)  # in the way, but 15 steps ahead
    a = Agent("a", 0, 19)
    windowed = plan_path(g, table, a, 0, PlanParams(horizon=5))
    assert windowed == list(range(20))
    assert plan_path(g, table, a, 0) != list(range(20))  # the full plan waits


def test_one_way_lanes_drop_the_moves_against_them() -> None:
    """In a one-way aisle (+x), a robot going -x takes the other aisle."""
    free = np.zeros((3, 6), dtype=bool)
    free[0, :] = free[2, :] = True
    free[:, 0] = free[:, 5] = True
    g = FloorGraph(free, 1.0).one_way((0.5, 0.0, 5.5, 1.0), (1, 0))  # bottom: +x
    path = plan_path(g, ReservationTable(g), Agent("a", _cell(g, 5, 0), _cell(g, 0, 0)))
    assert path is not None and path[-1] == _cell(g, 0, 0)
    assert any(c // g.nx == 2 for c in path)  # went round by the top aisle
    with pytest.raises(ValueError, match="one axis step"):
        g.one_way((0, 0, 1, 1), (1, 1))


# -- the dependency graph ----------------------------------------------------


def _execute(
    g: FloorGraph,
    paths: dict[str, list[int]],
    radii: dict[str, int],
    delay: dict[str, float],
    seed: int,
) -> tuple[DependencyGraph, list[tuple[int, str]]]:
    """Run the plan move by move in random order with random stalls, only moves
    the graph allows; check no two footprints ever overlap. The order agents
    entered each cell in is returned."""
    rng = random.Random(seed)
    adg = DependencyGraph(g, paths, radii)
    at = {a: p[0] for a, p in paths.items()}
    entered: list[tuple[int, str]] = []
    for _ in range(10_000):
        if adg.finished():
            break
        agents = list(paths)
        rng.shuffle(agents)
        for a in agents:
            if adg.ready(a) and rng.random() >= delay.get(a, 0.0):
                m = adg.complete(a)
                at[a] = m.dst
                entered.append((m.dst, a))
        held: dict[int, str] = {}
        for a, cell in at.items():
            for c in g.disc(cell, radii.get(a, 0)):
                assert held.setdefault(c, a) == a, f"{a} and {held[c]} both on {c}"
    assert adg.finished()
    return adg, entered


def _crossing(g: FloorGraph) -> list[Agent]:
    """A team of radius 1 across the middle of a 9 x 9 floor, and three robots
    across its way and each other's."""
    return [
        Agent("team", _cell(g, 1, 4), _cell(g, 7, 4), radius=1),
        Agent("r1", _cell(g, 4, 0), _cell(g, 4, 8)),
        Agent("r2", _cell(g, 5, 8), _cell(g, 5, 0)),
        Agent("r3", _cell(g, 0, 0), _cell(g, 8, 8)),
    ]


def test_executing_the_graph_under_delays_never_collides() -> None:
    """Random stalls change who is early, never who goes first through a shared
    cell: executing by the graph keeps footprints apart and finishes."""
    g = _open(9, 9)
    agents = _crossing(g)
    paths, _ = plan_fleet(g, agents)
    radii = {"team": 1}
    adg = DependencyGraph(g, paths, radii)
    assert not adg.has_cycle()
    planned = _order_at_cells(g, paths, radii)
    for seed in range(10):
        delay = {a.id: random.Random(seed).random() * 0.8 for a in agents}
        _, entered = _execute(g, paths, radii, delay, seed)
        for cell, order in planned.items():
            got = [a for c, a in entered if c == cell]
            assert _dedupe(got) == _dedupe(order), cell


def _free_moves(adg: DependencyGraph, agent: str) -> int:
    """How many of the agent's next moves wait on nobody else (the executor's
    look-ahead)."""
    moves = adg.moves[agent]
    m = adg.next_move(agent)
    k = len(moves) if m is None else m.index
    n = 0
    for mv in moves[k:]:
        if not all(adg.moves[a][i].done for a, i in mv.after if a != agent):
            break
        n += 1
    return n


def test_only_touched_agents_have_new_moves_ready() -> None:
    """After moves complete, every agent whose free moves changed is among those
    the graph names as touched: the executor re-reads only those."""
    g = _open(9, 9)
    agents = [*_crossing(g), Agent("r4", _cell(g, 8, 0), _cell(g, 0, 8))]
    paths, _ = plan_fleet(g, agents)
    for seed in range(10):
        rng = random.Random(seed)
        adg = DependencyGraph(g, paths, {"team": 1})
        assert adg.take_touched() == set(paths)
        seen = {a: (adg.next_move(a), _free_moves(adg, a)) for a in paths}
        changed_any = False
        while not adg.finished():
            for a in rng.sample(list(paths), 2):
                if adg.ready(a):
                    adg.complete(a)
            now = {a: (adg.next_move(a), _free_moves(adg, a)) for a in paths}
            changed = {a for a in paths if now[a] != seen[a]}
            changed_any |= bool(changed - {a for a in paths if now[a][0] != seen[a][0]})
            assert changed <= adg.take_touched()
            seen = now
        assert changed_any  # some agent was freed by another's move


def test_a_delayed_robot_holds_its_successors_back(one_lane: FloorGraph) -> None:
    """The robot planned first through the aisle stalls where it starts: the other
    goes as far as the plan lets it, then waits, naming the one it waits for, and
    never takes a cell the stalled one is planned through first."""
    g = one_lane
    a = Agent("a", _cell(g, 0, 2), _cell(g, 11, 2))
    b = Agent("b", _cell(g, 11, 2), _cell(g, 0, 2))
    paths, _ = plan_fleet(g, [a, b])
    adg = DependencyGraph(g, paths)
    first_a = {
        c for c, order in _order_at_cells(g, paths, {}).items() if order[0] == "a"
    }
    taken = set()
    while adg.ready("b"):
        taken.add(adg.complete("b").dst)
    assert adg.next_move("b") is not None  # it could not finish without a
    assert adg.blocking("b") == ["a"]
    assert not taken & (first_a - {b.start})
    with pytest.raises(ValueError, match="before it was allowed"):
        adg.complete("b")
    while not adg.finished():
        progressed = False
        for agent in ("a", "b"):
            if adg.ready(agent):
                adg.complete(agent)
                progressed = True
        assert progressed, "the plan locked"


def test_the_graph_never_has_a_cycle_on_random_plans() -> None:
    """Built from conflict-free plans, the dependency graph is acyclic."""
    for seed in range(15):
        rng = np.random.default_rng(100 + seed)
        g = FloorGraph(rng.random((7, 7)) > 0.1, 1.0)
        cells = [c for c in range(49) if g.is_free(c)]
        d = g.distances_to(cells[0])
        region = [c for c in cells if np.isfinite(d[c])]
        n = min(4, len(region) // 2)
        picks = rng.choice(len(region), size=2 * n, replace=False)
        agents = [
            Agent(f"a{k}", region[picks[2 * k]], region[picks[2 * k + 1]])
            for k in range(n)
        ]
        paths, _ = plan_fleet(g, agents)
        assert not DependencyGraph(g, paths).has_cycle()


def test_robots_planned_cell_by_cell_get_the_graph_their_footprints_give() -> None:
    """The dependency graph's shortcut for one-cell agents orders every passage,
    corners of diagonal moves and waits included, as the general footprint path
    does (an agent whose footprint is the one offset (0, 0))."""
    g = _open(8, 8)
    rng = random.Random(4)
    steps = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    for _ in range(20):
        paths: dict[str, list[int]] = {}
        for k in range(6):
            x, y = rng.randrange(8), rng.randrange(8)
            path = [y * 8 + x]
            for _ in range(10):
                dx, dy = rng.choice(steps)
                x, y = min(7, max(0, x + dx)), min(7, max(0, y + dy))
                path.append(y * 8 + x)
            paths[f"a{k}"] = path
        fast = DependencyGraph(g, paths)
        slow = DependencyGraph(g, paths, {a: ((0, 0),) for a in paths})
        # what each move waits for (the order it is listed in means nothing)
        assert {
            a: [(m.src, m.dst, m.t, sorted(m.after)) for m in ms]
            for a, ms in fast.moves.items()
        } == {
            a: [(m.src, m.dst, m.t, sorted(m.after)) for m in ms]
            for a, ms in slow.moves.items()
        }
        assert any(
            len(m.after) > 1 for ms in fast.moves.values() for m in ms
        )  # agents wait for each other


def _order_at_cells(
    g: FloorGraph, paths: dict[str, list[int]], radii: dict[str, int]
) -> dict[int, list[str]]:
    """Who the plan brings onto each cell by a move, in planned order."""
    events: list[tuple[int, int, str]] = []
    for a, p in paths.items():
        for k in range(1, len(p)):
            if p[k] != p[k - 1]:
                events.append((k, p[k], a))
    out: dict[int, list[str]] = {}
    for _, cell, a in sorted(events):
        out.setdefault(cell, []).append(a)
    return out


def _dedupe(seq: list[str]) -> list[str]:
    out: list[str] = []
    for a in seq:
        if not out or out[-1] != a:
            out.append(a)
    return out

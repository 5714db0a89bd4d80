"""Shortest-path travel times and waypoints, and their per-cell cache."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import MapError, MapSpec, TravelTimes, Warehouse, generate_scenario
from sim.planning import Planner


@pytest.fixture
def one_aisle_oracle() -> TravelTimes:
    """A rack row across a 20 x 10 map with a gap at the right end; 1 m/s."""
    spec = MapSpec(width=20, height=10, resolution=0.25, racks=[(0.0, 4.5, 16.0, 5.5)])
    return TravelTimes(Warehouse.from_spec(spec, 0.5), speed=1.0)


def test_open_floor_time_is_close_to_straight_line() -> None:
    """Without racks, grid time is within the 8-connected detour (<= 8.3%) of Euclid."""
    wh = Warehouse.from_spec(MapSpec(width=30, height=30, resolution=0.25), 0.5)
    tt = TravelTimes(wh, speed=2.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(1, 29, size=(20, 2))
    times = tt.times(pts, pts)
    euclid = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)) / 2.0
    assert np.all(times >= euclid - 0.25)
    assert np.all(times <= euclid * 1.083 + 0.5)


def test_rack_forces_the_detour(one_aisle_oracle: TravelTimes) -> None:
    """Crossing the rack row takes the gap at the right end, not the straight line."""
    t = one_aisle_oracle.time((2.0, 2.0), (2.0, 8.0))
    assert t > 2 * math.hypot(15.0, 3.0)  # out to the gap beyond x=16.5 and back
    path = one_aisle_oracle.path((2.0, 2.0), (2.0, 8.0))
    assert path[0] == (2.0, 2.0) and path[-1] == (2.0, 8.0)
    assert max(x for x, _ in path) > 16.5
    wh = one_aisle_oracle.warehouse
    for x, y in path:
        assert wh.why_blocked((x, y)) is None


def test_path_length_matches_travel_time(one_aisle_oracle: TravelTimes) -> None:
    """The waypoints' polyline is as long as the travel time says (speed 1 m/s)."""
    a, b = (1.5, 1.5), (3.0, 9.0)
    path = np.array(one_aisle_oracle.path(a, b))
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    assert length == pytest.approx(one_aisle_oracle.time(a, b), rel=0.02)


def test_one_search_per_source_cell(one_aisle_oracle: TravelTimes) -> None:
    """Repeated and batched queries never search twice from the same cell; on the
    undirected grid a query from a new cell to a searched one needs no search."""
    tt = one_aisle_oracle
    sources = [(2.0, 2.0), (2.01, 2.02), (10.0, 8.0)]  # first two share a cell
    tt.times(sources, [(5.0, 8.0), (18.0, 5.0)])
    assert tt.searches == 2
    tt.times(sources, [(1.0, 1.0)])
    tt.time((10.0, 8.0), (2.0, 2.0))
    tt.path((2.0, 2.0), (5.0, 8.0))
    assert tt.searches == 2
    tt.time((5.0, 8.0), (2.0, 2.0))
    assert tt.searches == 2
    assert tt.time((5.0, 8.0), (2.0, 2.0)) == pytest.approx(
        tt.time((2.0, 2.0), (5.0, 8.0)), abs=1e-4
    )
    tt.time((18.0, 5.0), (1.0, 9.0))  # neither searched: one search, not two
    assert tt.searches == 3


def test_many_new_sources_are_searched_a_few_a_call_with_the_same_rows() -> None:
    """A query with more new source cells than one call takes (``_SEARCH_CHUNK``)
    searches them in several calls, so no call holds the interpreter long: every
    cached row and predecessor is the one a single call over them all gives."""
    from scipy.sparse.csgraph import dijkstra

    from sim.planning import _SEARCH_CHUNK

    spec = MapSpec(width=20, height=10, resolution=0.25, racks=[(0.0, 4.5, 16.0, 5.5)])
    tt = TravelTimes(Warehouse.from_spec(spec, 0.5), speed=1.0)
    rng = np.random.default_rng(5)
    pts = rng.uniform([1, 1], [19, 4], (3 * _SEARCH_CHUNK + 1, 2))
    far = rng.uniform([1, 6], [19, 9], (6 * _SEARCH_CHUNK, 2))
    tt.times(pts, far)  # fewer new cells among the sources: searched from them
    cells = sorted(set(tt.cells(pts)))
    assert len(cells) > 2 * _SEARCH_CHUNK and tt.searches == len(cells)
    dist, pred = dijkstra(
        tt._graph, directed=True, indices=cells, return_predecessors=True
    )
    for k, c in enumerate(cells):
        assert np.array_equal(tt._dist[c], dist[k].astype(np.float32))
        assert np.array_equal(tt._pred[c], pred[k].astype(np.int32))


def test_the_kept_searches_are_bounded_and_answers_stay_the_same() -> None:
    """Past ``max_searches`` the oldest searches are let go before the next call:
    the cache stays within one call's searches of the bound, and every answer,
    paths included, is what an oracle that keeps everything gives."""
    spec = MapSpec(width=20, height=10, resolution=0.25, racks=[(0.0, 4.5, 16.0, 5.5)])
    wh = Warehouse.from_spec(spec, 0.5)
    small = TravelTimes(wh, 1.0, cache_mb=1e-6)
    whole = TravelTimes(wh, 1.0)
    assert small.max_searches == 64 and whole.max_searches > 1000
    rng = np.random.default_rng(6)
    for _ in range(12):
        pts = rng.uniform([1, 1], [19, 4], (20, 2))
        far = rng.uniform([1, 6], [19, 9], (30, 2))
        np.testing.assert_array_equal(small.times(pts, far), whole.times(pts, far))
        np.testing.assert_array_equal(
            small.pairwise(pts, far[:20]), whole.pairwise(pts, far[:20])
        )
        assert small.path(pts[0], far[0]) == whole.path(pts[0], far[0])
        assert len(small._dist) <= small.max_searches + 31
        assert len(small._dist) == len(small._pred)
    assert len(whole._dist) > small.max_searches + 31
    with pytest.raises(ValueError, match="cache_mb"):
        TravelTimes(wh, 1.0, cache_mb=0.0)


def test_pairwise_times_are_the_matrix_diagonal_with_fewer_searches() -> None:
    """Each source's time to its own target equals the matrix entry (to the
    float32 cache's last bit either way round); pairs sharing a place search it
    once, not every new cell of one side; the helper gives the same for an
    oracle without ``pairwise``."""
    from allocation.oracle import EuclideanOracle, pairwise_times

    spec = MapSpec(width=20, height=10, resolution=0.25, racks=[(0.0, 4.5, 16.0, 5.5)])
    wh = Warehouse.from_spec(spec, 0.5)
    rng = np.random.default_rng(2)
    drops = [(1.0, 9.0), (18.0, 5.0)]  # two dropoffs, many pickups: 2 searches
    picks = [tuple(p) for p in rng.uniform([1, 1], [19, 4], (12, 2))]
    to = [drops[k % 2] for k in range(12)]
    tt = TravelTimes(wh, 1.0)
    got = tt.pairwise(picks, to)
    assert tt.searches == 2
    want = np.diagonal(TravelTimes(wh, 1.0).times(picks, to))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    same = tt.pairwise([(2.0, 2.0)], [(2.05, 2.02)])  # one cell: the straight line
    assert same[0] == pytest.approx(math.hypot(0.05, 0.02))
    assert len(tt.pairwise([], [])) == 0
    with pytest.raises(ValueError, match="as many"):
        tt.pairwise(picks, to[:3])
    with pytest.raises(MapError):
        tt.pairwise([(2.0, 2.0)], [(5.0, 5.0)])  # a target inside the rack
    euclid = EuclideanOracle(2.0)
    np.testing.assert_allclose(
        pairwise_times(euclid, picks, to), np.diagonal(euclid.times(picks, to))
    )
    np.testing.assert_allclose(pairwise_times(tt, picks, to), got)


def test_travel_times_are_symmetric(one_aisle_oracle: TravelTimes) -> None:
    """On an undirected grid, a to b takes as long as b to a."""
    pts = [(2.0, 2.0), (10.0, 8.0), (18.0, 5.0), (1.0, 9.0)]
    m = one_aisle_oracle.times(pts, pts)
    assert np.allclose(m, m.T, atol=1e-4)
    assert np.allclose(np.diag(m), 0.0)


def test_unreachable_target_is_an_error() -> None:
    """A target sealed off by a wall is inf in bulk and a MapError for a path."""
    spec = MapSpec(width=10, height=10, resolution=0.25, racks=[(4.0, 0.0, 5.0, 10.0)])
    tt = TravelTimes(Warehouse.from_spec(spec, 0.3), 1.0)
    assert tt.time((1, 5), (8, 5)) == math.inf
    with pytest.raises(MapError, match="cannot be reached"):
        tt.path((1, 5), (8, 5))
    with pytest.raises(MapError, match=r"dropoff \(8, 5\) cannot be reached"):
        tt.check_reachable((1, 5), (8, 5), "dropoff")


def test_speed_must_be_positive(one_aisle_oracle: TravelTimes) -> None:
    """A zero or infinite nominal speed is refused."""
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="speed"):
            TravelTimes(one_aisle_oracle.warehouse, bad)


def test_planned_path_is_string_pulled_and_clear(
    one_aisle_oracle: TravelTimes,
) -> None:
    """The planner's string pulling leaves few waypoints, no leg crosses a blocked
    cell, and the route is no longer than the grid path."""
    from sim.planning import Planner

    planner = Planner(one_aisle_oracle.warehouse)
    raw = one_aisle_oracle.path((2.0, 2.0), (2.0, 8.0))
    short = planner.plan((2.0, 2.0), (2.0, 8.0))
    assert short is not None
    assert short[0] == raw[0] and short[-1] == raw[-1]
    assert len(short) < len(raw)
    assert not planner.blocked(short)

    def length(p: list) -> float:
        arr = np.array(p)
        return float(np.hypot(*np.diff(arr, axis=0).T).sum())

    assert length(short) <= length(raw) + 1e-9
    assert planner.blocked([(2.0, 2.0), (2.0, 8.0)])  # straight through the rack


def test_team_grid_is_inflated_by_the_footprint() -> None:
    """A 4-robot square (offsets 1.41 m out) plus 0.5 m robots cannot pass a 3 m gap
    that a single robot passes."""
    from sim.planning import team_warehouse

    spec = MapSpec(
        width=30,
        height=12,
        resolution=0.25,
        racks=[(14.0, 0.0, 16.0, 4.5), (14.0, 7.5, 16.0, 12.0)],
    )
    single = Warehouse.from_spec(spec, 0.5)
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    team = team_warehouse(single, square, 0.5)
    assert team.inflation == pytest.approx(np.sqrt(2.0) + 0.5)
    left, right = (5.0, 6.0), (25.0, 6.0)
    assert single.reachable(single.cell_of(left), single.cell_of(right))
    assert not team.reachable(team.cell_of(left), team.cell_of(right))


def test_planner_draws_sensed_points_and_routes_around_them() -> None:
    """A wall of sensed points across the straight line: the path goes around it,
    ``blocked`` flags the old straight path, and the drawing is counted once."""
    from sim.planning import Planner

    wh = Warehouse(20.0, 10.0, 0.25, (), 0.6)
    planner = Planner(wh)
    straight = planner.plan((2.0, 5.0), (18.0, 5.0))
    assert straight is not None and len(straight) == 2
    wall = np.column_stack([np.full(25, 10.0), np.linspace(2.0, 8.0, 25)])
    assert planner.add_points(wall)
    assert not planner.add_points(wall)  # nothing new
    assert planner.blocked(straight)
    around = planner.plan((2.0, 5.0), (18.0, 5.0))
    assert around is not None and not planner.blocked(around)
    ys = [p[1] for p in around]
    assert max(ys) > 8.0 or min(ys) < 2.0
    # shut the gaps too: no way through
    planner.add_points(
        np.column_stack(
            [np.full(9, 10.0), np.r_[np.linspace(0, 2, 5), np.linspace(8, 10, 4)]]
        )
    )
    assert planner.plan((2.0, 5.0), (18.0, 5.0)) is None


def test_paths_to_one_goal_share_a_search_until_the_map_changes() -> None:
    """plan_to: clear paths as short as plan's from any start to a goal, one
    search per goal cell; a sensed wall makes the next path go round it, and a
    shut way gives None."""
    wh = Warehouse(20.0, 10.0, 0.25, ((6.0, 0.0, 7.0, 7.0),), 0.6)
    planner = Planner(wh)

    def length(p: list) -> float:
        arr = np.array(p)
        return float(np.hypot(*np.diff(arr, axis=0).T).sum())

    goal = (18.0, 5.0)
    for start in ((2.0, 2.0), (2.0, 8.0), (4.0, 5.0)):
        got = planner.plan_to(start, goal)
        ref = planner.plan(start, goal)
        assert got is not None and ref is not None
        assert got[0] == start and got[-1] == goal and not planner.blocked(got)
        assert length(got) <= 1.05 * length(ref)
    assert len(planner._trees) == 1
    straight = planner.plan_to((8.0, 5.0), goal)
    assert straight is not None and len(straight) == 2
    wall = np.column_stack([np.full(25, 12.0), np.linspace(2.0, 8.0, 25)])
    assert planner.add_points(wall)
    around = planner.plan_to((8.0, 5.0), goal)
    assert around is not None and len(around) > 2 and not planner.blocked(around)
    planner.add_points(
        np.column_stack(
            [np.full(9, 12.0), np.r_[np.linspace(0, 2, 5), np.linspace(8, 10, 4)]]
        )
    )
    assert planner.plan_to((8.0, 5.0), goal) is None


def test_batched_line_checks_match_one_by_one() -> None:
    """Smoothing checks every candidate line from a cell at once; each answer is
    the one the single-line check gives, sampled the same way."""
    sc = generate_scenario(50, 10, 0.1, seed=0, cross_aisle_m=3.5)
    pl = Planner(Warehouse.from_spec(sc.map, 0.55))
    rng = np.random.default_rng(0)
    size = [sc.map.width, sc.map.height]
    blocked = 0
    for _ in range(300):
        a = rng.uniform([1, 1], [size[0] - 1, size[1] - 1])
        ends = rng.uniform([0, 0], size, (int(rng.integers(1, 30)), 2))
        got = pl._lines_free(pl._free, a, ends)
        want = [pl._line_free(pl._free, (a[0], a[1]), (e[0], e[1])) for e in ends]
        assert got.tolist() == want
        blocked += len(want) - sum(want)
    assert blocked > 100  # racks were in the way of many


def test_the_grid_graph_holds_both_directions_of_every_edge() -> None:
    """The searches take it as directed (no symmetrising copy): that is only the
    same search if every edge is stored both ways, with the same weight."""
    from sim.warehouse import grid_graph

    spec = MapSpec(
        width=12, height=8, resolution=0.5, racks=[(3.0, 2.0, 4.0, 6.0), (7, 0, 8, 5)]
    )
    g = grid_graph(Warehouse.from_spec(spec, 0.4).free, 0.5)
    assert (g != g.T).nnz == 0 and g.nnz > 0


def test_a_pruned_grid_graph_searches_as_the_graph_of_the_smaller_mask() -> None:
    """Cells shut in a grid's graph (:class:`GridPruner`) give the searches the
    graph :func:`grid_graph` builds for the mask without them gives: the same
    distances and the same predecessors, from every source tried."""
    from scipy.sparse.csgraph import dijkstra

    from sim.warehouse import GridPruner, grid_graph

    spec = MapSpec(
        width=12, height=8, resolution=0.5, racks=[(3.0, 2.0, 4.0, 6.0), (7, 0, 8, 5)]
    )
    free = Warehouse.from_spec(spec, 0.4).free
    ny, nx = free.shape
    pruner = GridPruner(grid_graph(free, 0.5), nx)
    rng = np.random.default_rng(3)
    sources = np.flatnonzero(free.ravel())[::7]
    for share in (0.0, 0.02, 0.2, 0.6):
        shut = free & (rng.random(free.shape) < share)
        got = pruner.without(shut.ravel())
        want = grid_graph(free & ~shut, 0.5)
        for graph in (got, want):
            assert graph.shape == (nx * ny, nx * ny)
        kw = {"directed": True, "indices": sources, "return_predecessors": True}
        d1, p1 = dijkstra(got, **kw)
        d2, p2 = dijkstra(want, **kw)
        assert np.array_equal(d1, d2)
        assert np.array_equal(p1, p2)
        open_src = ~shut.ravel()[sources]
        assert np.isinf(d1[open_src][:, shut.ravel()]).all()


def test_paths_round_things_to_avoid_match_a_graph_built_for_them() -> None:
    """A plan round robots to avoid searches the pruned graph; it is the path a
    graph built from scratch for the same mask gives."""
    from sim.warehouse import grid_graph

    spec = MapSpec(width=20, height=10, resolution=0.5, racks=[(5.0, 3.0, 15.0, 4.0)])
    planner = Planner(Warehouse.from_spec(spec, 0.5))
    avoid = np.array([[8.0, 6.0], [12.0, 5.5], [3.0, 2.0]])
    got = planner.plan((1.0, 5.0), (19.0, 5.0), avoid=avoid, avoid_radius=1.0)
    built = Planner(Warehouse.from_spec(spec, 0.5))
    built._graph_for = lambda free: grid_graph(free, 0.5)  # type: ignore[method-assign]
    want = built.plan((1.0, 5.0), (19.0, 5.0), avoid=avoid, avoid_radius=1.0)
    assert got is not None and got == want
    assert all(np.hypot(x - 8.0, y - 6.0) > 1.0 for x, y in got[1:-1])


def test_a_long_way_round_is_found_past_the_first_search_limit() -> None:
    """Two points 1 m apart either side of a long rack row: the way round (about
    50 m) is beyond the first, bounded search, and the whole-floor search finds it,
    the same path a search without the bound gives."""
    import sim.planning as planning

    spec = MapSpec(width=30, height=10, resolution=0.25, racks=[(0.0, 4.5, 26.0, 5.5)])
    planner = Planner(Warehouse.from_spec(spec, 0.5))
    a, b = (2.0, 3.5), (2.0, 6.5)
    path = planner.plan(a, b)
    assert path is not None and max(x for x, _ in path) > 26.0
    length = float(np.hypot(*np.diff(np.array(path), axis=0).T).sum())
    assert length > planning._DETOUR * 3.0 + planning._DETOUR_M
    near = planner.plan((2.0, 3.5), (6.0, 3.0))
    bound, margin = planning._DETOUR, planning._DETOUR_M
    try:
        planning._DETOUR = planning._DETOUR_M = 1e9  # no bound
        assert planner.plan(a, b) == path
        assert planner.plan((2.0, 3.5), (6.0, 3.0)) == near
    finally:
        planning._DETOUR, planning._DETOUR_M = bound, margin

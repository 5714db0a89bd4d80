"""The fleet stepped at once: the vectorised drive against the per-robot one, and the
neighbour index against all pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.simulation import Simulation
from control import DiffDrive, offset_points
from sim import drive_kernel, generate_scenario
from sim.drive import (
    BEHIND,
    BODY_REACH,
    OBSTACLE,
    RACK,
    ROBOT,
    DriveParams,
    closest_velocities,
    closest_velocity,
    drive_command,
    drive_commands,
    lookahead_point,
)
from sim.executor import ExecutorParams, single
from sim.geometry import closest_on_rects
from sim.neighbours import RackIndex, pairs_near, pairs_within

MODEL = DiffDrive(0.1, 0.5, 0.2, 10.0)
PARAMS = [
    DriveParams(),
    DriveParams(robot_safety=1.1, keep_right=0.0),
    DriveParams(robot_safety=1.05, keep_right=0.0, body_safety=1.05),  # planned
]


def _case(rng: np.random.Generator) -> tuple:
    """A random crowd: poses, targets (some none), finals, and per robot the
    obstacle, rack and robot points it keeps clear of."""
    n = int(rng.integers(1, 14))
    poses = np.column_stack(
        [rng.uniform(0, 6, (n, 2)), rng.uniform(-math.pi, math.pi, n)]
    )
    targets = poses[:, :2] + rng.normal(0, 2, (n, 2))
    targets[rng.random(n) < 0.2] = np.nan
    final = rng.random(n) < 0.3
    on_goal = final & (rng.random(n) < 0.5)
    # on its goal, or just off it (the control point closes in as a point)
    targets[on_goal] = offset_points(poses[on_goal], MODEL.offset) + rng.normal(
        0, 0.1, (int(on_goal.sum()), 2)
    )
    which = rng.integers(0, len(PARAMS), n)
    per = []
    for i in range(n):
        d = np.hypot(*(poses[:, :2] - poses[i, :2]).T)
        others = [j for j in range(n) if j != i and d[j] < 3.0]
        per.append(
            (
                rng.uniform(0, 6, (int(rng.integers(0, 5)), 2)),
                rng.uniform(0, 6, (int(rng.integers(0, 4)), 2)),
                poses[others, :2].reshape(-1, 2),
            )
        )
    return poses, targets, final, which, per


def _flat(per: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    owner, pts, kind = [], [], []
    for i, group in enumerate(per):
        for arr, k in zip(group, (OBSTACLE, RACK, ROBOT), strict=True):
            owner += [i] * len(arr)
            pts += list(arr)
            kind += [k] * len(arr)
    return np.array(owner, int), np.array(pts).reshape(-1, 2), np.array(kind, int)


@pytest.mark.parametrize("seed", range(4))
def test_fleet_drive_matches_the_per_robot_drive(seed: int) -> None:
    """Random crowds (robots inside margins, on their goals, with no target):
    every command equals :func:`drive_command`'s for that robot alone."""
    rng = np.random.default_rng(seed)
    for _ in range(60):
        poses, targets, final, which, per = _case(rng)
        got = drive_commands(poses, targets, final, MODEL, PARAMS, which, *_flat(per))
        for i in range(len(poses)):
            t = None if np.isnan(targets[i, 0]) else targets[i]
            want = drive_command(
                poses[i], t, bool(final[i]), MODEL, PARAMS[which[i]], *per[i]
            )
            np.testing.assert_allclose(got[i], want, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_drive_gives_the_numpy_drive_commands(seed: int) -> None:
    """The compiled drive is there (numba is a dependency) and gives the numpy
    reference's commands on random crowds, with and without last turn rates, in
    the usual case and the rare ones (inside margins, every pair tried)."""
    assert drive_kernel.kernel() is not None
    assert (drive_kernel._BEHIND, drive_kernel._ROBOT) == (BEHIND, ROBOT)
    assert drive_kernel._BODY_REACH == BODY_REACH
    rng = np.random.default_rng(100 + seed)
    moved = 0
    for _ in range(60):
        poses, targets, final, which, per = _case(rng)
        flat = _flat(per)
        turning = rng.normal(0, 1, len(poses)) if rng.random() < 0.5 else None
        args = (poses, targets, final, MODEL, PARAMS, which, *flat, turning)
        got = drive_commands(*args)
        want = drive_commands(*args, reference=True)
        np.testing.assert_allclose(got, want, atol=1e-12)
        moved += int((np.abs(want).sum(axis=1) > 1e-9).sum())
    assert moved > 100  # the crowds drove, not only stood


def test_where_numba_cannot_compile_the_numpy_drive_runs_with_a_warning(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A machine where numba fails (a cache it cannot write, a compiler error):
    a warning, and the numpy drive, never a crash."""
    import numba

    def broken(**_: object) -> object:
        raise RuntimeError("cannot cache function: no locator available")

    monkeypatch.setattr(numba, "njit", broken)
    monkeypatch.setattr(drive_kernel, "_loaded", False)
    # every kernel the loader sets, so later tests get the compiled ones back
    for name in ("_kernel", "_look", "_rest"):
        monkeypatch.setattr(drive_kernel, name, None)
    with pytest.warns(RuntimeWarning, match="numpy drive runs: cannot cache"):
        assert drive_kernel.kernel() is None
    rng = np.random.default_rng(5)
    poses, targets, final, which, per = _case(rng)
    args = (poses, targets, final, MODEL, PARAMS, which, *_flat(per))
    np.testing.assert_array_equal(
        drive_commands(*args), drive_commands(*args, reference=True)
    )


def test_batched_qp_matches_the_single_qp_feasible_or_not() -> None:
    """The staged batch solve (as wanted, one violated row, every pair) finds the
    same optimum as trying every candidate, and the same infeasible problems."""
    rng = np.random.default_rng(7)
    k = 6
    a = rng.normal(size=(400, k, 2))
    b = rng.normal(scale=0.7, size=(400, k))
    valid = rng.random((400, k)) < 0.8
    x0 = rng.normal(size=(400, 2))
    got, ok = closest_velocities(x0, a, b, valid)
    for i in range(len(x0)):
        want = closest_velocity(x0[i], a[i][valid[i]], b[i][valid[i]])
        assert ok[i] == (want is not None)
        if want is not None:
            np.testing.assert_allclose(got[i], want, atol=1e-9)
    assert 0 < ok.sum() < len(ok)  # both kinds were tried


@pytest.mark.parametrize("reference", [False, True])
def test_pairs_within_matches_all_pairs(reference: bool) -> None:
    """The grid's pairs (and the k-d tree's) are exactly those all-pairs
    distances put under the radius, sorted by robot then neighbour."""
    rng = np.random.default_rng(3)
    for n in (0, 1, 2, 30, 300):
        c = rng.uniform(0, 40, (n, 2))
        i, j, d = pairs_within(c, 3.0, reference=reference)
        full = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))
        np.fill_diagonal(full, np.inf)
        wi, wj = np.nonzero(full < 3.0)
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == list(
            zip(wi.tolist(), wj.tolist(), strict=True)
        )
        np.testing.assert_allclose(d, full[wi, wj])


def test_compiled_robot_pairs_give_the_reference_pass() -> None:
    """The compiled grid query (numba is a dependency) gives the pairs, order and
    distances of the k-d tree pass: points exactly on the radius left out, points
    on one spot, a crowd with more pairs than the first try had room for, a sparse
    floor, and queries far off the points' extent."""
    from sim import neighbours

    assert neighbours._kernels() is not None
    rng = np.random.default_rng(11)
    line = np.column_stack([np.arange(0.0, 30.0, 1.5), np.zeros(20)])  # 1.5 apart
    cases = [
        line,
        np.zeros((5, 2)),
        rng.uniform(0, 1.0, (120, 2)),  # every robot near every other
        np.vstack([rng.uniform(0, 2000, (40, 2)), [[0.5, 0.5], [1.0, 0.5]]]),
        rng.uniform(-20, 60, (400, 2)),
    ]
    for c in cases:
        for radius in (1.5, 3.0):
            got = pairs_within(c, radius)
            want = pairs_within(c, radius, reference=True)
            for a, b in zip(got, want, strict=True):
                np.testing.assert_array_equal(a, b)
            at = np.vstack([c[::3] + 0.7, rng.uniform(-3000, 3000, (10, 2))])
            got = pairs_near(at, c, radius)
            want = pairs_near(at, c, radius, reference=True)
            for a, b in zip(got, want, strict=True):
                np.testing.assert_array_equal(a, b)
    assert len(pairs_near(np.zeros((0, 2)), line, 1.0)[0]) == 0
    lost = line.copy()
    lost[3] = np.nan  # a point with no position: the reference pass answers
    got = pairs_within(lost, 3.0)
    want = pairs_within(lost, 3.0, reference=True)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_rack_index_matches_every_rack() -> None:
    """The grid hash finds every rack within reach, with the closest points all
    racks at once give, including points far off the racks' extent."""
    rng = np.random.default_rng(4)
    lo = rng.uniform(0, 50, (40, 2))
    rects = np.column_stack([lo, lo + rng.uniform(0.5, 12, (40, 2))])
    index = RackIndex(rects, 3.0)
    pts = rng.uniform(-10, 70, (500, 2))
    owner, rack, closest, d = index.near(pts)
    every = closest_on_rects(pts, rects)
    dist = np.hypot(*(every - pts[:, None]).transpose(2, 0, 1))
    wo, wr = np.nonzero(dist < 3.0)
    assert owner.tolist() == wo.tolist() and rack.tolist() == wr.tolist()
    np.testing.assert_allclose(closest, every[wo, wr])
    np.testing.assert_allclose(d, dist[wo, wr])
    o2, _, _, d2 = index.near(pts, 1.0)
    assert (d2 < 1.0).all() and len(o2) == int((dist < 1.0).sum())


def test_compiled_rack_lookup_gives_the_numpy_pass() -> None:
    """The compiled rack lookup (numba is a dependency) finds the same racks, in
    the same order, with the same closest points and distances as the numpy pass,
    at full reach and less, for points on and off the racks' extent."""
    from sim import neighbours

    assert neighbours._kernels() is not None
    rng = np.random.default_rng(9)
    lo = rng.uniform(0, 50, (60, 2))
    rects = np.column_stack([lo, lo + rng.uniform(0.5, 12, (60, 2))])
    index = RackIndex(rects, 3.0)
    pts = rng.uniform(-10, 70, (700, 2))
    pts[:3] = rects[:3, :2]  # on a corner
    for reach in (None, 1.0, 3.0, 5.0):
        got = index.near(pts, reach)
        want = index.near(pts, reach, reference=True)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    assert len(index.near(pts[:0])[0]) == 0


def _per_robot(ctx, rows: list[int], seen: list[np.ndarray]) -> np.ndarray:
    """Commands the way the executor made them one robot at a time: all-pairs
    distances, every rack's closest point, then :func:`drive_command`."""
    fleet, params = ctx.fleet, ctx.params
    est = fleet.estimate
    c = est[:, :2]
    nearby = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))
    points = offset_points(est, fleet.model.offset)
    rack_pts = closest_on_rects(points, fleet.world.rack_rects)
    reach = params.sensing_range_m
    out = []
    for k in rows:
        r, p = fleet.robots[k], points[k]
        racks = rack_pts[k]
        racks = racks[np.hypot(*(racks - p).T) < reach]
        close = np.flatnonzero(nearby[k] < reach)
        robots = est[close[close != k], :2]
        target, final = None, False
        if r.backoff_until > fleet.time and r.backoff_dir is not None:
            target = p + r.backoff_dir
        elif r.path is not None and r.plan_limit != 0:
            path = r.path if r.plan_limit is None else r.path[: r.plan_limit + 1]
            look = params.drive.lookahead_m
            target, seg = lookahead_point(path, p, r.seg, look)
            end = path[-1]
            if r.stand and r.plan_limit is not None:
                th = est[k, 2]
                end = end + fleet.model.offset * np.array([np.cos(th), np.sin(th)])
            final = seg >= len(path) - 2 and bool(np.hypot(*(p - end)) < look)
            if final:
                target = end
        drive = params.drive if r.plan_limit is None else ctx.planned_drive
        out.append(
            drive_command(
                est[k],
                target,
                final,
                fleet.model,
                drive,
                seen[k],
                racks,
                robots,
                float(fleet.last_command[k, 1]),
            )
        )
    return np.array(out).reshape(-1, 2)


@pytest.mark.parametrize("traffic", ["reactive", "planned"])
def test_executor_fleet_step_matches_robot_by_robot(
    traffic: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """In a crowded generated warehouse, every tick's fleet commands equal the
    robot-by-robot ones (the index finding what all pairs found)."""
    worst = [0.0, 0]
    fleet_step = single.commands

    def checked(ctx, rows, seen, near):  # type: ignore[no-untyped-def]
        want = _per_robot(ctx, rows, seen)
        got = fleet_step(ctx, rows, seen, near)
        if len(rows):
            worst[0] = max(worst[0], float(np.abs(got - want).max()))
            worst[1] += 1
        return got

    monkeypatch.setattr(single, "commands", checked)
    sc = generate_scenario(16, 40, 0.1, seed=2, rows=4, cross_aisle_m=3.5)
    sim = Simulation(sc, seed=0, executor=ExecutorParams(traffic=traffic))
    sim.run(25.0)
    assert worst[1] >= 400
    assert worst[0] < 1e-9

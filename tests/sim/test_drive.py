"""Single-robot driving: the exact 2-D QP, lookahead, and the command's guarantees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import DiffDrive, wheel_speeds
from sim.drive import (
    DriveParams,
    closest_velocity,
    drive_command,
    lookahead_point,
    lookahead_points,
)

HUSKY = DiffDrive(0.165, 0.555, 0.2, 6.0)


def test_closest_velocity_matches_a_brute_force_search(
    rng: np.random.Generator,
) -> None:
    """Against a dense grid of feasible points, for random half-plane sets."""
    g = np.linspace(-2, 2, 401)
    grid = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    checked = 0
    for _ in range(60):
        m = int(rng.integers(1, 6))
        a = rng.normal(size=(m, 2))
        b = rng.uniform(-1.0, 0.3, m)
        want = rng.uniform(-1.5, 1.5, 2)
        x = closest_velocity(want, a, b)
        ok = (grid @ a.T >= b - 1e-12).all(axis=1)
        if not ok.any():
            continue
        checked += 1
        assert x is not None
        assert (a @ x >= b - 1e-7).all()
        best = np.hypot(*(grid[ok] - want).T).min()
        assert np.hypot(*(x - want)) <= best + 1e-9
    assert checked > 30


def test_closest_velocity_reports_an_empty_set() -> None:
    assert (
        closest_velocity(np.ones(2), np.array([[1.0, 0], [-1, 0]]), np.array([1, 0.0]))
        is None
    )


def test_lookahead_moves_along_the_path_and_stops_at_its_end() -> None:
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
    p, seg = lookahead_point(path, np.array([1.0, 0.2]), 0, 1.0)
    assert seg == 0 and p == pytest.approx([2.0, 0.0])
    p, seg = lookahead_point(path, np.array([3.8, 0.0]), seg, 1.0)
    assert seg == 1 and p[0] == pytest.approx(4.0) and 0.0 < p[1] <= 1.0
    p, _ = lookahead_point(path, np.array([4.0, 3.9]), 1, 1.0)
    assert p == pytest.approx([4.0, 4.0])


@pytest.mark.parametrize("reference", [False, True])
def test_lookahead_moves_along_the_path_in_both_passes(reference: bool) -> None:
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
    p, seg = lookahead_point(path, np.array([1.0, 0.2]), 0, 1.0, reference)
    assert seg == 0 and p == pytest.approx([2.0, 0.0])
    p, seg = lookahead_point(path, np.array([3.8, 0.0]), seg, 1.0, reference)
    assert seg == 1 and p[0] == pytest.approx(4.0) and 0.0 < p[1] <= 1.0


def test_compiled_lookahead_gives_the_python_pass() -> None:
    """The compiled lookahead (numba is a dependency) gives the Python pass's
    segment exactly and its point to the last bit or two (the compiler may fuse a
    multiply and add): random paths, dense and sparse, repeated waypoints, points
    on and far off the path, segments past the end."""
    from sim import drive_kernel

    assert drive_kernel.lookahead() is not None
    rng = np.random.default_rng(8)
    compared = 0
    for _ in range(300):
        n = int(rng.integers(2, 40))
        steps = rng.normal(0, rng.choice([0.05, 0.5, 3.0]), (n, 2))
        steps[rng.random(n) < 0.1] = 0.0  # a waypoint twice
        path = np.cumsum(steps, axis=0)
        for _ in range(5):
            p = path[rng.integers(n)] + rng.normal(0, rng.choice([0.01, 1.0, 20.0]), 2)
            seg = int(rng.integers(0, n + 2))
            look = float(rng.choice([0.3, 1.0, 5.0]))
            got = lookahead_point(path, p, seg, look)
            want = lookahead_point(path, p, seg, look, reference=True)
            assert got[1] == want[1]
            np.testing.assert_allclose(got[0], want[0], rtol=1e-14, atol=1e-12)
            compared += 1
    assert compared == 1500


def test_lookahead_points_give_each_paths_lookahead_point() -> None:
    """The fleet's lookahead in one compiled pass gives, path by path, what
    :func:`lookahead_point` gives: point and segment, one-point paths, paths of
    whole numbers, segments past the end; and so does its fallback."""
    from sim import drive_kernel

    assert drive_kernel.lookahead_many() is not None
    rng = np.random.default_rng(9)
    paths = [np.array([[1.0, 2.0]]), np.array([[0, 0], [3, 0], [3, 3]])]
    for _ in range(60):
        n = int(rng.integers(2, 30))
        paths.append(np.cumsum(rng.normal(0, rng.choice([0.05, 0.5, 3.0]), (n, 2)), 0))
    points = np.array([q[rng.integers(len(q))] + rng.normal(0, 1.0, 2) for q in paths])
    segs = [int(rng.integers(0, len(q) + 2)) for q in paths]
    for look in (0.3, 1.0, 5.0):
        got, reached = lookahead_points(paths, points, segs, look)
        for k, q in enumerate(paths):
            want, seg = lookahead_point(q, points[k], segs[k], look, reference=True)
            assert reached[k] == seg
            np.testing.assert_allclose(got[k], want, rtol=1e-14, atol=1e-12)
    drive_kernel._many, kept = None, drive_kernel._many  # the fallback: one by one
    try:
        again, reached_again = lookahead_points(paths, points, segs, 1.0)
    finally:
        drive_kernel._many = kept
    got, reached = lookahead_points(paths, points, segs, 1.0)
    assert reached_again == reached
    np.testing.assert_allclose(again, got, rtol=1e-14, atol=1e-12)


def test_compiled_path_left_gives_the_python_pass() -> None:
    """The compiled length of path still ahead gives the Python pass's, short
    paths and long (which the Python pass sums with numpy), segments at and past
    the end."""
    from types import SimpleNamespace

    from sim import drive_kernel
    from sim.executor.routing import remaining

    assert drive_kernel.remaining() is not None
    rng = np.random.default_rng(9)
    for _ in range(400):
        n = int(rng.integers(1, 60))
        path = np.cumsum(rng.normal(0, 1.0, (n, 2)), axis=0)
        r = SimpleNamespace(path=path, seg=int(rng.integers(0, n + 1)))
        p = path[rng.integers(n)] + rng.normal(0, 0.5, 2)
        got = remaining(r, p)  # type: ignore[arg-type]
        want = remaining(r, p, reference=True)  # type: ignore[arg-type]
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("theta", [0.0, 1.0, 2.5, -2.0])
def test_command_respects_wheel_limits_and_keeps_off_an_obstacle(theta: float) -> None:
    """Headed straight at a box point 1 m ahead: the command never closes on it
    faster than the avoidance rate, and no wheel exceeds its limit."""
    params = DriveParams()
    pose = np.array([0.0, 0.0, theta])
    p = np.array([0.2 * math.cos(theta), 0.2 * math.sin(theta)])
    obstacle = p + 1.0 * np.array([math.cos(theta), math.sin(theta)])
    u = drive_command(
        pose,
        obstacle * 5,
        False,
        HUSKY,
        params,
        obstacle[None],
        np.zeros((0, 2)),
        np.zeros((0, 2)),
    )
    assert np.abs(wheel_speeds(u[None], HUSKY)).max() <= HUSKY.max_wheel_speed + 1e-9
    c, s = math.cos(theta), math.sin(theta)
    pdot = np.array([u[0] * c - 0.2 * u[1] * s, u[0] * s + 0.2 * u[1] * c])
    n = (p - obstacle) / np.hypot(*(p - obstacle))
    assert n @ pdot >= -params.avoid_gain * (1.0 - params.obstacle_safety) - 1e-9


def test_robots_meeting_head_on_each_swerve_right() -> None:
    """The traffic rule: with a robot straight ahead, the command turns right."""
    params = DriveParams()
    pose = np.array([0.0, 0.0, 0.0])
    u = drive_command(
        pose,
        np.array([5.0, 0.0]),
        False,
        HUSKY,
        params,
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.array([[2.6, 0.0]]),
    )
    assert u[1] < 0  # clockwise: to the right
    calm = drive_command(
        pose,
        np.array([5.0, 0.0]),
        False,
        HUSKY,
        params,
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
    )
    assert calm[1] == pytest.approx(0.0, abs=1e-9)


def test_a_target_behind_is_turned_to_the_way_the_robot_already_turns() -> None:
    """A target just past the back, on the right: alone the robot turns right; if
    it was turning left it keeps turning left (it flipped each tick as the bearing
    crossed the back, and a PIBT robot circling its goal stood for good)."""
    pose = np.array([0.0, 0.0, 0.0])
    behind = np.array([-2.0, -0.05])
    none = np.zeros((0, 2))

    def omega(turning: float) -> float:
        u = drive_command(
            pose, behind, False, HUSKY, DriveParams(), none, none, none, turning
        )
        return float(u[1])

    assert omega(0.0) < 0.0 and omega(-1.0) < 0.0
    assert omega(1.0) > 0.0
    side = np.array([0.0, -2.0])  # well off the back: the shorter way, as before
    u = drive_command(pose, side, False, HUSKY, DriveParams(), none, none, none, 1.0)
    assert u[1] < 0.0


@pytest.mark.parametrize("body_safety", [0.0, 1.05])
def test_two_neighbours_turning_round_keep_their_bodies_apart(
    body_safety: float,
) -> None:
    """Two robots a cell (1.25 m) apart, both facing east, both sent west: each
    swings its body toward the other as it turns round (the control point, a
    wheel offset ahead, keeps its margin; the body behind it does not). With
    ``body_safety`` the bodies keep it; without, they touch (bodies 1 m wide)."""
    from control import integrate

    params = DriveParams(robot_safety=1.05, keep_right=0.0, body_safety=body_safety)
    poses = np.array([[8.125, 55.625, 0.0], [8.125, 54.375, 0.0]])
    targets = np.array([[5.625, 55.625], [5.625, 54.375]])
    turning = np.array([-1.0, 1.0])  # mirrored: they turn toward each other
    closest = math.inf
    for _ in range(120):  # 6 s at 20 Hz
        cmds = []
        for i in range(2):
            cmds.append(
                drive_command(
                    poses[i],
                    targets[i],
                    False,
                    HUSKY,
                    params,
                    np.zeros((0, 2)),
                    np.zeros((0, 2)),
                    poses[1 - i, :2][None, :],
                    float(turning[i]),
                )
            )
        cmd = np.array(cmds)
        turning = cmd[:, 1]
        poses = integrate(poses, cmd, 0.05)
        closest = min(closest, float(np.hypot(*(poses[0, :2] - poses[1, :2]))))
    assert (poses[:, 0] < 7.0).all()  # both went west
    if body_safety:
        assert closest >= 1.0
    else:
        assert closest < 1.0  # the graze this guards against


def test_the_fleets_paths_left_in_one_pass_give_each_robots() -> None:
    """:func:`remaining_all` gives, robot by robot, what :func:`remaining` gives
    (to the bit): float paths in one compiled pass, whole-number and column-major
    paths and robots with no path as before."""
    from types import SimpleNamespace

    from sim.executor.routing import remaining, remaining_all

    rng = np.random.default_rng(3)
    robots = []
    for k in range(80):
        n = int(rng.integers(1, 40))
        path: np.ndarray | None = np.cumsum(rng.normal(0, 1, (n, 2)), 0)
        if k % 7 == 0:
            path = np.round(path).astype(int)
        elif k % 11 == 0:
            path = np.asfortranarray(path)
        elif k % 13 == 0:
            path = None
        robots.append(
            SimpleNamespace(path=path, seg=int(rng.integers(0, n + 2)), index=k)
        )
    pts = rng.normal(0, 3, (80, 2))
    got = remaining_all(robots, pts)  # type: ignore[arg-type]
    want = [
        None if r.path is None else remaining(r, pts[r.index])  # type: ignore[arg-type]
        for r in robots
    ]
    assert got == want
    assert sum(g is not None for g in got) > 60

"""Obstacle geometry, sensing, and the world step: saturation, noise, collisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

import scenarios
from sim import load_scenario
from sim.geometry import Box, Circle, Shapes
from sim.sensing import sense, share
from sim.world import Noise, World


def test_circle_closest_point_and_distance() -> None:
    """Outside: on the rim towards the point; inside: the point itself, distance 0."""
    c = Circle((1.0, 1.0), 0.5)
    pts = np.array([[3.0, 1.0], [1.2, 1.0]])
    assert c.closest(pts) == pytest.approx(np.array([[1.5, 1.0], [1.2, 1.0]]))
    assert c.distance(pts) == pytest.approx([1.5, 0.0])


def test_rotated_box_closest_point() -> None:
    """A box turned 45 degrees: the closest point to a far point on its diagonal is a
    corner, at half the diagonal from the centre."""
    b = Box((0.0, 0.0), (2.0, 2.0), math.pi / 4)
    far = np.array([[5.0, 0.0]])
    assert b.closest(far) == pytest.approx(np.array([[math.sqrt(2.0), 0.0]]))
    assert b.distance(far)[0] == pytest.approx(5.0 - math.sqrt(2.0))
    assert b.distance(np.array([[0.3, 0.3]]))[0] == pytest.approx(0.0, abs=1e-12)


def test_packed_shapes_answer_as_each_shape_does() -> None:
    """Circles and turned boxes packed together give each shape's own closest points
    and distances, inside and out, and the bounding test misses no contact."""
    shapes = [
        Box((1.0, 2.0), (2.0, 0.5), 0.3),
        Circle((-1.0, 0.0), 0.7),
        Box((0.0, -3.0), (1.0, 1.0)),
        Circle((4.0, 4.0), 0.2),
    ]
    pts = np.random.default_rng(3).uniform(-5.0, 5.0, (400, 2))
    pts[:2] = [[1.2, 2.1], [-1.1, 0.2]]  # inside a box and a circle
    packed = Shapes(shapes)
    own = np.stack([s.closest(pts) for s in shapes], axis=1)
    dist = np.column_stack([s.distance(pts) for s in shapes])
    assert packed.closest(pts) == pytest.approx(own, abs=1e-12)
    assert packed.distance(pts) == pytest.approx(dist, abs=1e-12)
    assert dist[0, 0] == 0.0 and dist[1, 1] == 0.0
    assert packed.within(pts, 0.3)[dist < 0.3].all()


def test_compiled_shapes_answer_as_the_numpy_passes() -> None:
    """The compiled closest points, distances and bounding test (numba is a
    dependency) give the numpy reference's answers, inside shapes and out, and
    for no points and no shapes."""
    from sim import geometry

    assert geometry._kernels() is not None
    shapes = [
        Box((1.0, 2.0), (2.0, 0.5), 0.3),
        Circle((-1.0, 0.0), 0.7),
        Box((0.0, -3.0), (1.0, 1.0), -1.1),
        Circle((4.0, 4.0), 0.2),
    ]
    pts = np.random.default_rng(4).uniform(-5.0, 5.0, (300, 2))
    pts[:2] = [[1.2, 2.1], [-1.1, 0.2]]
    for packed, p in (
        (Shapes(shapes), pts),
        (Shapes(shapes), pts[:0]),
        (Shapes([]), pts),
    ):
        closest, dist = packed.nearest(p)
        want, want_dist = packed.nearest(p, reference=True)
        np.testing.assert_allclose(closest, want, atol=1e-12)
        np.testing.assert_allclose(dist, want_dist, atol=1e-12)
        np.testing.assert_allclose(
            packed.distance(p), packed.distance(p, reference=True), atol=1e-12
        )
        for reach in (0.0, 0.3, 2.0):
            np.testing.assert_array_equal(
                packed.within(p, reach), packed.within(p, reach, reference=True)
            )
    assert (Shapes(shapes).nearest(pts)[1][:2].diagonal() == 0.0).all()


def test_sensing_range_and_sharing() -> None:
    """Only obstacles within reach are seen; a team shares what its members see."""
    shapes = [Circle((5.0, 0.0), 0.5), Box((0.0, 10.0), (1.0, 1.0))]
    seen = sense(np.array([[0.0, 0.0], [0.0, 8.0]]), shapes, reach=3.0)
    assert seen[0].shape == (0, 2)
    assert seen[1] == pytest.approx(np.array([[0.0, 9.5]]))
    seen = sense(np.array([[2.0, 0.0], [0.0, 8.0]]), shapes, reach=3.0)
    assert share(seen) == pytest.approx(np.array([[4.5, 0.0], [0.0, 9.5]]))


def test_step_saturates_and_is_deterministic_for_a_seed() -> None:
    """Commands beyond the wheel limit are scaled down; the same seed with noise gives
    the same trajectory, another seed another."""
    sc = load_scenario(scenarios.path("thesis-sim1"))
    w = World(sc)
    applied = w.step(np.full((4, 2), [5.0, 0.0]))
    assert applied[:, 0] == pytest.approx([sc.robot_model.max_speed] * 4)
    runs = []
    for seed in (1, 1, 2):
        w = World(sc, noise=Noise(0.01, 0.05), seed=seed)
        for _ in range(20):
            w.step(np.full((4, 2), [0.5, 0.1]))
        runs.append(w.poses.copy())
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], runs[2])


def test_collisions_are_counted_once_per_contact() -> None:
    """Driving a robot into an obstacle counts one contact, not one per tick."""
    sc = load_scenario(scenarios.path("thesis-sim1"))
    w = World(sc)
    w.poses[0] = [7.0, 7.5, 0.0]  # 0.6 m left of the obstacle at (8, 7.5), r = 0.4
    for _ in range(30):
        w.step(np.array([[0.3, 0.0], [0, 0], [0, 0], [0, 0]]))
    assert w.collisions.robot_obstacle == 1
    assert w.collisions.as_dict()["robot_robot"] == 0


def test_distances_to_many_polylines_at_once_match_one_at_a_time() -> None:
    """``polylines_distance`` (one pass over every path's segments, in chunks) is
    ``polyline_distance`` path by path, single-point paths included."""
    from sim.geometry import polyline_distance, polylines_distance

    rng = np.random.default_rng(5)
    paths = [rng.uniform(0, 20, (k, 2)) for k in (1, 2, 5, 1, 12, 3)]
    points = rng.uniform(-2, 22, (57, 2))
    want = np.column_stack([polyline_distance(points, q) for q in paths])
    for chunk in (1 << 20, 40, 1):
        got = polylines_distance(points, paths, chunk=chunk)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert polylines_distance(points, []).shape == (57, 0)

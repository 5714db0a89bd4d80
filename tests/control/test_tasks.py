"""Every task Jacobian agrees with finite differences of its features."""

from __future__ import annotations

import numpy as np
import pytest

from control import (
    DiffDrive,
    Formation,
    FormationTask,
    NavigationTask,
    ObstacleLimit,
    SeparationLimit,
    TeamObstacleLimit,
    TeamState,
    WheelSpeedLimit,
    integrate,
    offset_points,
    wheel_speeds,
)


def _fd(f, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    base = f(p)
    J = np.zeros((len(base), p.size))
    for k in range(p.size):
        q = p.copy().ravel()
        q[k] += h
        J[:, k] = (f(q.reshape(p.shape)) - base) / h
    return J


@pytest.mark.parametrize(
    ("shape", "graph"),
    [
        ("square", "minimal"),
        ("square", "complete"),
        ("hexagon", "minimal"),
        ("line3", "minimal"),
        ("line4", "complete"),
    ],
)
def test_formation_jacobian(shape: str, graph: str, rng) -> None:
    """J_f of distances (Eq. 2.39-2.40) and of the line features match finite
    differences, and the line features keep full rank 2n - 3 at the line."""
    offsets = {
        "square": Formation.polygon(4, 2.0).offsets,
        "hexagon": Formation.polygon(6, 2.0).offsets,
        "line3": np.array([[0.0, 0.0], [1.5, 0.0], [3.5, 0.0]]),
        "line4": np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [4.0, 4.0]]),
    }[shape]
    task = FormationTask(Formation.from_offsets(offsets, graph))
    p = offsets + rng.normal(0, 0.1, offsets.shape)
    _, J = task.features(p)
    assert pytest.approx(_fd(lambda q: task.features(q)[0], p), abs=1e-4) == J
    n = len(offsets)
    _, J0 = task.features(offsets)
    assert np.linalg.matrix_rank(J0, tol=1e-8) == 2 * n - 3


def test_navigation_jacobian(rng) -> None:
    """J_n (Eq. 2.45) matches finite differences; the heading is the load's."""
    f = Formation.polygon(5, 2.0)
    nav = NavigationTask(f)
    p = f.offsets + rng.normal(0, 0.1, f.offsets.shape)
    _, J = nav.features(p)
    assert pytest.approx(_fd(lambda q: nav.features(q)[0], p), abs=1e-4) == J
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pose = nav.pose(f.offsets @ rot.T + np.array([3.0, -1.0]))
    assert pose == pytest.approx([3.0, -1.0, th])


def test_inequality_rows_are_distance_rates(husky: DiffDrive, rng) -> None:
    """-C u is the rate of change of each distance the limit keeps (Eq. 2.49),
    and the wheel rows are the wheel speeds (Eq. 2.53)."""
    poses = np.column_stack([rng.uniform(-2, 2, (3, 2)), rng.uniform(-3, 3, 3)])
    st = TeamState(poses, husky.offset)
    u = rng.uniform(-0.4, 0.4, 6)
    h = 1e-6
    moved = offset_points(integrate(poses, u.reshape(3, 2), h), husky.offset)
    obstacle = np.array([4.0, 4.0])
    rows = ObstacleLimit(0.5).inequality(
        st, [obstacle[None], np.zeros((0, 2)), obstacle[None]]
    )
    rate = (
        np.hypot(*(moved[[0, 2]] - obstacle).T)
        - np.hypot(*(st.points[[0, 2]] - obstacle).T)
    ) / h
    assert -(rows.C @ u) == pytest.approx(rate, abs=1e-4)
    team = TeamObstacleLimit(1.0).inequality(st, obstacle[None])
    rate = (
        np.hypot(*(moved.mean(0) - obstacle))
        - np.hypot(*(st.points.mean(0) - obstacle))
    ) / h
    assert -(team.C @ u) == pytest.approx([rate], abs=1e-4)
    other, w = np.array([[0.0, 5.0]]), np.array([[0.3, -0.2]])
    sep = SeparationLimit(1.0, gain=2.0).inequality(st, np.array([1]), other, w)
    d0 = np.hypot(*(st.points[1] - other[0]))
    d1 = np.hypot(*(moved[1] - (other[0] + w[0] * h)))
    assert -(sep.C @ u)[0] + (sep.d[0] - 2.0 * (d0 - 1.0)) == pytest.approx(
        (d1 - d0) / h, abs=1e-4
    )
    wl = WheelSpeedLimit(husky).inequality(st)
    ws = wheel_speeds(u.reshape(3, 2), husky)
    assert (wl.C @ u).reshape(3, 4)[:, :2] == pytest.approx(ws)

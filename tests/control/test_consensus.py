"""The consensus baseline shows the thesis' qualitative result (Figs. 2.11-2.12)."""

from __future__ import annotations

import numpy as np

from control import ConsensusController, ConsensusParams, integrate, offset_points
from control.graphs import regular_polygon


def _run(params: ConsensusParams, husky) -> tuple[float, float]:
    """Square team from (-8, -3) to (8, -3); a post in the upper robots' lane."""
    ctl = ConsensusController(husky, params)
    ctl.set_goal(8.0, -3.0)
    poses = np.column_stack(
        [regular_polygon(4, 2.0) + np.array([-8.0, -3.0]), np.zeros(4)]
    )
    post, radius = np.array([0.0, -1.8]), 0.3
    pairs = [(0, 1), (1, 2), (2, 3), (3, 0)]
    worst = 0.0
    for k in range(1600):
        pts = offset_points(poses, husky.offset)
        sensed = []
        for p in pts:
            d = p - post
            dist = np.hypot(*d)
            sensed.append(
                (post + d / dist * radius)[None]
                if dist - radius < 3
                else np.zeros((0, 2))
            )
        poses = integrate(poses, ctl.step(poses, 0.05, sensed), 0.05)
        if k * 0.05 > 15:
            worst = max(
                worst, max(abs(np.hypot(*(pts[i] - pts[j])) - 2.0) for i, j in pairs)
            )
    return worst, float(
        np.hypot(*(offset_points(poses, husky.offset).mean(0) - [8.0, -3.0]))
    )


def test_own_obstacles_break_the_formation_shared_ones_keep_it(husky) -> None:
    """With Eq. 2.28 the robot in the post's lane swerves alone and leaves the
    formation; with Eq. 2.30 the team swerves together and reaches the goal."""
    alone, _ = _run(ConsensusParams.eq_2_28(), husky)
    shared, to_goal = _run(ConsensusParams.eq_2_30(), husky)
    assert alone > 2.0
    assert shared < 0.25 * alone
    assert to_goal < 0.5

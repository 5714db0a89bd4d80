"""The S1/S2 controller on a plain kinematic integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import (
    ControllerParams,
    DiffDrive,
    Formation,
    FormationController,
    Stage,
    integrate,
    offset_points,
    wheel_speeds,
)
from tests.control.conftest import run


@pytest.mark.parametrize("graph", ["minimal", "complete"])
@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_s1_converges_from_perturbed_starts(
    n: int, graph: str, husky: DiffDrive
) -> None:
    """From a perturbed shape and random headings every inter-distance error falls
    below 1 mm in S1."""
    rng = np.random.default_rng(n)
    f = Formation.polygon(n, 2.0, graph)
    poses = np.column_stack(
        [
            f.offsets + rng.normal(0, 0.25, f.offsets.shape),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    ctl = FormationController(f, husky)
    worst = [rep.max_error for *_, rep in run(ctl, poses, 30.0)]
    assert worst[-1] < 1e-3
    assert ctl.stage is Stage.S1  # no goal was set: it forms and waits


def test_line_of_three_converges(husky: DiffDrive) -> None:
    """A collinear team is held by line features and converges too."""
    f = Formation.from_offsets(np.array([[-2.0, 0.0], [0.0, 0.0], [2.0, 0.0]]))
    rng = np.random.default_rng(3)
    poses = np.column_stack(
        [f.offsets + rng.normal(0, 0.3, (3, 2)), rng.uniform(-np.pi, np.pi, 3)]
    )
    ctl = FormationController(f, husky)
    reports = [rep for *_, rep in run(ctl, poses, 30.0)]
    assert reports[-1].max_error < 1e-3


def test_carry_past_obstacles_keeps_everything(husky: DiffDrive) -> None:
    """Carrying to a goal past sensed obstacles: wheel limits are never exceeded, no
    control point comes closer than the safety distance, the shape holds (a few mm)
    and the team reaches the goal pose."""
    f = Formation.polygon(4, 2.0)
    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [
            f.offsets + np.array([2.0, 6.0]) + rng.normal(0, 0.1, (4, 2)),
            rng.uniform(-1, 1, 4),
        ]
    )
    params = ControllerParams()
    ctl = FormationController(f, husky, params)
    ctl.set_goal(22.0, 6.5, np.pi / 2)
    circles = [(8.0, 7.5, 0.4), (13.0, 4.5, 0.5), (17.0, 7.0, 0.5)]
    carry, closest, last = 0.0, np.inf, None
    for poses_t, commands, rep in run(ctl, poses, 90.0, circles):
        assert (
            np.abs(wheel_speeds(commands, husky)).max() <= husky.max_wheel_speed + 1e-6
        )
        pts = offset_points(poses_t, husky.offset)
        for cx, cy, r in circles:
            closest = min(closest, float(np.hypot(*(pts - [cx, cy]).T).min() - r))
        if rep.stage is Stage.S2:
            carry = max(carry, rep.max_error)
        last = rep
    assert closest >= params.obstacle_safety - 1e-3
    assert carry < 0.01
    assert last.goal_distance < 0.05 and abs(last.heading_error) < 0.01


def test_falls_back_to_s1_when_the_error_jumps(husky: DiffDrive) -> None:
    """A robot knocked out of place during S2 sends the team back to S1."""
    f = Formation.polygon(3, 2.0)
    poses = np.column_stack([f.offsets, np.zeros(3)])
    ctl = FormationController(f, husky)
    ctl.set_goal(5.0, 0.0)
    _, rep = ctl.step(poses, 0.05)
    assert rep.stage is Stage.S2
    poses[0, :2] += 0.3
    _, rep = ctl.step(poses, 0.05)
    assert rep.stage is Stage.S1


def test_stall_is_reported(husky: DiffDrive) -> None:
    """A team facing a wall of obstacles gets a solved QP every tick but no progress:
    the controller reports the stall."""
    f = Formation.polygon(3, 2.0)
    poses = np.column_stack([f.offsets, np.zeros(3)])
    ctl = FormationController(f, husky, ControllerParams(stall_window_s=3.0))
    ctl.set_goal(12.0, 0.0, 0.0)
    wall = [(4.0, y, 0.4) for y in np.arange(-6.0, 6.5, 0.5)]
    reports = [rep for *_, rep in run(ctl, poses, 20.0, wall)]
    assert all(lv.status != "failed" for rep in reports for lv in rep.levels)
    assert reports[-1].stalled and not reports[10].stalled


def test_params_are_validated() -> None:
    """Non-positive gains and a jump threshold below convergence are refused."""
    from control import ControlError

    with pytest.raises(ControlError, match="formation_gain"):
        ControllerParams(formation_gain=0.0)
    with pytest.raises(ControlError, match="jump_m"):
        ControllerParams(converge_m=0.05, jump_m=0.01)


def test_navigation_ramps_up_after_s1(husky: DiffDrive) -> None:
    """Right after S2 begins the team eases off: the centroid's commanded speed grows
    over ramp_s instead of jumping, so robots holding their S1 headings turn gently."""
    f = Formation.polygon(4, 2.0)
    poses = np.column_stack([f.offsets, np.zeros(4)])
    ctl = FormationController(f, husky, ControllerParams(ramp_s=2.0))
    ctl.set_goal(20.0, 0.0, 0.0)
    speeds = []
    for _ in range(60):
        commands, rep = ctl.step(poses, 0.05)
        assert rep.stage is Stage.S2
        speeds.append(float(np.abs(commands[:, 0]).mean()))
    assert speeds[0] < 0.1 * speeds[-1]
    assert speeds[20] < speeds[-1]


def _closest_centres(ctl: FormationController, poses: np.ndarray) -> float:
    closest = np.inf
    for p, _, _ in run(ctl, poses, 30.0):
        c = p[:, :2]
        d = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        closest = min(closest, float(d.min()))
    return closest


def test_members_keep_apart_while_the_shape_forms(husky: DiffDrive) -> None:
    """From scattered starts (1.3 m apart at least) S1 alone drives two members
    through each other; with member separation their axle centres stay more than two
    radii (1 m) apart and the shape still forms."""
    rng = np.random.default_rng(17)
    poses = np.column_stack(
        [rng.uniform(-2.5, 2.5, (4, 2)), rng.uniform(-np.pi, np.pi, 4)]
    )
    f = Formation.polygon(4, 2.0)
    params = ControllerParams(separation_safety=1.45)
    bare = FormationController(f, husky, params)
    bare.members.reach = 0.0  # what S1 did before members kept apart
    assert _closest_centres(bare, poses) < 1.0
    ctl = FormationController(f, husky, params)
    assert _closest_centres(ctl, poses) > 1.0
    errors = ctl.formation_task.errors(offset_points(poses, husky.offset))
    final = [rep for *_, rep in run(ctl, poses, 30.0)][-1]
    assert final.max_error < 1e-3 < errors.max()


def test_s2_starts_after_patience_when_near_enough(husky: DiffDrive) -> None:
    """A shape that closes slowly (low gain) is taken to S2 once it has waited
    ``patience_s`` and is within ``settle_m``, long before it reaches ``converge_m``."""
    f = Formation.polygon(3, 2.0)
    rng = np.random.default_rng(3)
    poses = np.column_stack(
        [f.offsets + rng.normal(0, 0.1, f.offsets.shape), np.zeros(3)]
    )
    params = ControllerParams(
        formation_gain=0.5, converge_m=1e-6, settle_m=0.01, patience_s=2.0
    )
    ctl = FormationController(f, husky, params)
    ctl.set_goal(5.0, 0.0)
    switched = None
    for _, _, rep in run(ctl, poses, 20.0):
        if rep.stage is Stage.S2:
            switched = (ctl.time, rep.max_error)
            break
    assert switched is not None
    t, err = switched
    assert t > 2.0 and 1e-6 < err < 0.01


def test_nominal_carry_time_cruises_at_the_cap_then_closes_in() -> None:
    """Far out, each extra metre costs 1 / max_nav_speed; the last v / k metres
    close in exponentially at the position gain, down to the tolerance."""
    from control import nominal_carry_s

    p = ControllerParams()
    v, k = p.max_nav_speed, p.position_gain
    far, farther = nominal_carry_s(10.0, p, 0.01), nominal_carry_s(16.0, p, 0.01)
    assert farther - far == pytest.approx(6.0 / v)
    near = v / k
    assert far == pytest.approx((10.0 - near) / v + math.log(near / 0.01) / k + 1.5)
    assert nominal_carry_s(0.005, p, 0.01) == pytest.approx(0.5 * p.ramp_s)


def test_cooperative_team_keeps_its_shape_when_squeezed(husky: DiffDrive) -> None:
    """Two robots closer than the separation safety on either side of a carrying
    team: it cannot move off both as a rigid body. In the first level (the
    default) the separation bends the shape; ``cooperative`` keeps the shape and
    lets the navigation level's separation give, so no member is pushed nearer."""

    def squeeze(cooperative: bool) -> tuple[float, float]:
        f = Formation.polygon(3, 2.0)
        poses = np.column_stack([f.offsets, np.zeros(3)])
        ctl = FormationController(f, husky, cooperative=cooperative)
        ctl.set_goal(3.0, 0.0, None)
        pts = offset_points(poses, husky.offset)
        i, j = int(np.argmin(pts[:, 0])), int(np.argmax(pts[:, 0]))
        others = np.array([pts[i] - [1.0, 0.0], pts[j] + [1.0, 0.0]])
        worst, closest = 0.0, np.inf
        for _ in range(20):
            u, rep = ctl.step(poses, 0.05, None, (others, np.zeros((2, 2))))
            assert rep.stage is Stage.S2
            poses = integrate(poses, u, 0.05)
            pts = offset_points(poses, husky.offset)
            worst = max(worst, float(ctl.formation_task.errors(pts).max()))
            closest = min(closest, float(np.hypot(*(pts[[i, j]] - others).T).min()))
        return worst, closest

    bent, _ = squeeze(False)
    kept, closest = squeeze(True)
    assert bent > 0.01
    assert kept < 1e-5
    assert closest > 1.0 - 1e-3

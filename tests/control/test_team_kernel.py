"""The compiled closed-form team tick against the Python levels it stands in for."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from control import (
    DiffDrive,
    Formation,
    FormationController,
    Stage,
    integrate,
    offset_points,
    team_kernel,
)
from control.formation import _pool
from control.tasks import TeamState
from tests.control.conftest import sense

ROOT = Path(__file__).resolve().parents[2]


def _twins(
    f: Formation, husky: DiffDrive
) -> tuple[FormationController, FormationController]:
    """The same controller twice: compiled tick on, and Python levels only."""
    fast, ref = FormationController(f, husky), FormationController(f, husky)
    assert fast._state_kernel is not None  # numba is a dependency
    # the closed form computes distance features, not a line's
    assert (fast._kernel is None) == fast.formation_task.line_features
    ref._kernel = ref._state_kernel = None
    return fast, ref


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_compiled_state_derives_what_the_python_state_does(
    n: int, husky: DiffDrive
) -> None:
    """Control points, cos and sin, J_x at the mid-step heading (or at the heading
    with no turn), inter-distance errors and the team pose, as TeamState,
    FormationTask.errors and NavigationTask.pose give them (a line of three
    included)."""
    rng = np.random.default_rng(n)
    f = (
        Formation.from_offsets(np.array([[-2.0, 0.0], [0.0, 0.0], [2.0, 0.0]]))
        if n == 3
        else Formation.polygon(n, 2.0)
    )
    fast, ref = _twins(f, husky)
    for k in range(40):
        poses = np.column_stack(
            [
                f.offsets + rng.normal(0, 0.3, f.offsets.shape),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
        turn = rng.normal(0, 0.3, n) if k % 2 else None
        if k == 3:
            turn = np.array([0.0, 1e-9, *rng.normal(0, 0.1, n - 2)])
        got, errors, pose = fast._derive(poses, turn)
        want, want_errors, want_pose = ref._derive(poses, turn)
        for name in ("points", "cos", "sin", "Jx"):
            np.testing.assert_allclose(
                getattr(got, name), getattr(want, name), atol=1e-12
            )
        assert got.turn is turn and got.offset == want.offset and got.n == n
        np.testing.assert_allclose(errors, want_errors, atol=1e-12)
        np.testing.assert_allclose(pose, want_pose, atol=1e-12)


@pytest.mark.parametrize("graph", ["minimal", "complete"])
def test_compiled_tick_gives_the_python_levels_commands(
    graph: str, husky: DiffDrive
) -> None:
    """On random team states (two to six robots, S1 and S2, turning or not, with
    obstacle points and robots outside the team near or far) the compiled tick
    answers exactly where every Python level is solved in closed form, with the
    same commands, statuses, frozen ranks and residuals; elsewhere it declines."""
    answered = declined = 0
    for seed in range(160):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 7))
        f = Formation.polygon(n, 2.0, graph)
        fast, ref = _twins(f, husky)
        spread = 0.002 if seed % 3 else 0.3
        poses = np.column_stack(
            [
                f.offsets + rng.normal(0, spread, f.offsets.shape),
                rng.uniform(-np.pi, np.pi, n)
                if seed % 3 == 0
                else rng.uniform(-np.pi, np.pi) + rng.normal(0, 0.05, n),
            ]
        )
        turn = rng.normal(0, 0.05, n) if seed % 4 else None
        state = TeamState(poses, husky.offset, turn)
        far = 1.0 if seed % 2 else 3.0
        obstacles = [rng.uniform(-4, 4, (int(rng.integers(0, 6)), 2)) * far]
        k = int(rng.integers(0, 3))
        others = (
            (rng.uniform(-4, 4, (k, 2)) * far, rng.normal(0, 0.3, (k, 2)))
            if k
            else None
        )
        if seed % 5:
            for c in (fast, ref):
                c.set_goal(*rng.uniform(-5, 5, 2), None if seed % 2 else 0.3)
                c.stage, c._s2_since, c.time = Stage.S2, -1.0 * (seed % 7 > 0), 0.5
        err = ref.navigation.error_at(ref.navigation.pose(state.points))
        want, want_u = ref._solve_at(state, err, obstacles, others)
        got = fast._closed_form(state, err, _pool(obstacles), others)
        if not all(lv.closed_form for lv in want.levels):
            assert got is None, seed
            declined += 1
            continue
        assert got is not None, seed
        answered += 1
        res, u = got
        np.testing.assert_allclose(u, want_u, atol=1e-9)
        np.testing.assert_allclose(res.x, want.x, atol=1e-9)
        assert [(lv.name, lv.status, lv.frozen_rank) for lv in res.levels] == [
            (lv.name, lv.status, lv.frozen_rank) for lv in want.levels
        ]
        np.testing.assert_allclose(
            [lv.residual for lv in res.levels],
            [lv.residual for lv in want.levels],
            atol=1e-9,
        )
    assert answered > 50 and declined > 50  # both ways were tried


def test_a_carry_past_obstacles_ticks_as_the_python_controller(
    husky: DiffDrive,
) -> None:
    """Forming and carrying past obstacles, tick by tick from the same poses, the
    controller with the compiled tick commands what the Python one does, through
    S1 and S2, ticks that need OSQP included."""
    f = Formation.polygon(4, 2.0)
    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [
            f.offsets + np.array([2.0, 6.0]) + rng.normal(0, 0.1, (4, 2)),
            rng.uniform(-1, 1, 4),
        ]
    )
    fast, ref = _twins(f, husky)
    for c in (fast, ref):
        c.set_goal(22.0, 6.5, np.pi / 2)
    circles = [(8.0, 7.5, 0.4), (13.0, 4.5, 0.5), (17.0, 7.0, 0.5)]
    compiled = osqp = 0
    stages = set()
    for _ in range(1800):
        obstacles = sense(offset_points(poses, husky.offset), circles)
        u, rep = fast.step(poses, 0.05, obstacles)
        want, want_rep = ref.step(poses, 0.05, obstacles)
        np.testing.assert_allclose(u, want, atol=1e-7)
        assert rep.stage is want_rep.stage
        stages.add(rep.stage)
        if all(lv.closed_form for lv in rep.levels):
            compiled += 1
        else:
            osqp += 1
        poses = integrate(poses, u, 0.05)
    assert stages == {Stage.S1, Stage.S2}
    assert compiled > 300 and osqp > 300
    assert rep.goal_distance < 0.05


def test_where_numba_cannot_compile_the_python_levels_run_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, husky: DiffDrive
) -> None:
    """A machine where numba fails: a warning, and the Python levels, never a
    crash."""
    import numba

    def broken(**_: object) -> object:
        raise RuntimeError("cannot cache function: no locator available")

    monkeypatch.setattr(numba, "njit", broken)
    monkeypatch.setattr(team_kernel, "_loaded", False)
    monkeypatch.setattr(team_kernel, "_kernel", None)
    monkeypatch.setattr(team_kernel, "_state_kernel", None)
    with pytest.warns(RuntimeWarning, match="Python levels run: cannot cache"):
        assert team_kernel.kernel() is None
    assert team_kernel.state() is None
    f = Formation.polygon(3, 2.0)
    ctl = FormationController(f, husky)
    assert ctl._kernel is None and ctl._state_kernel is None
    u, rep = ctl.step(np.column_stack([f.offsets, np.zeros(3)]), 0.05)
    assert u.shape == (3, 2) and rep.stage is Stage.S1


def test_control_runs_where_numba_is_not_installed() -> None:
    """control/ stays a numpy, scipy and osqp library: with numba missing it
    imports, the kernel is None and a team forms on the Python levels."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from control import DiffDrive, Formation, FormationController, team_kernel\n"
        "assert team_kernel.kernel() is None and team_kernel.state() is None\n"
        "f = Formation.polygon(3, 2.0)\n"
        "ctl = FormationController(f, DiffDrive())\n"
        "u, rep = ctl.step(np.column_stack([f.offsets * 1.01, np.zeros(3)]), 0.05)\n"
        "assert ctl._kernel is None\n"
        "assert all(lv.status == 'solved' for lv in rep.levels)\n"
        "print('ok', np.abs(u).max() > 0)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        env={k: v for k, v in os.environ.items() if k != "DISPATCHER_NO_KERNEL"},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok True"

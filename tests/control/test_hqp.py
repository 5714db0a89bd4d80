"""The hierarchical QP: priority, freedom, redundancy, relaxation, workspace reuse."""

from __future__ import annotations

import numpy as np
import pytest

from control import (
    DiffDrive,
    Formation,
    FormationTask,
    HQPSolver,
    Level,
    NavigationTask,
    ObstacleLimit,
    TeamState,
    WheelSpeedLimit,
    wheel_speeds,
)


def _team(rng, n: int, graph: str = "minimal"):
    f = Formation.polygon(n, 2.0, graph)
    poses = np.column_stack(
        [f.offsets + rng.normal(0, 0.2, f.offsets.shape), rng.uniform(-np.pi, np.pi, n)]
    )
    return f, TeamState(poses, 0.2)


@pytest.mark.parametrize("graph", ["minimal", "complete"])
def test_lower_level_never_worsens_a_higher_one(
    graph: str, rng, husky: DiffDrive
) -> None:
    """Level 2's solution reproduces level 1's formation rows to solver tolerance,
    with a complete graph's redundant rows frozen only once."""
    f, st = _team(rng, 5, graph)
    form = FormationTask(f).equation(st)
    nav = NavigationTask(f, max_speed=0.5)
    nav.set_target(10.0, 3.0, 1.0)
    limits = (WheelSpeedLimit(husky).inequality(st),)
    solver = HQPSolver()
    one = solver.solve(10, [Level("formation", form, limits)])
    two = solver.solve(
        10, [Level("formation", form, limits), Level("navigation", nav.equation(st))]
    )
    assert two.ok
    assert form.A @ two.x == pytest.approx(form.A @ one.x, abs=1e-4)
    assert two.levels[1].frozen_rank == 2 * 5 - 3
    assert np.abs(wheel_speeds(two.x.reshape(5, 2), husky)).max() <= 6.0 + 1e-3


def test_level_without_freedom_is_skipped(rng) -> None:
    """After 2n-3 formation rows and 3 navigation rows nothing is left: a third level
    is skipped, not sent to the solver."""
    f, st = _team(rng, 4)
    nav = NavigationTask(f)
    nav.set_target(3.0, 3.0, 0.5)
    levels = [
        Level("formation", FormationTask(f).equation(st)),
        Level("navigation", nav.equation(st)),
        Level("extra", nav.equation(st)),
    ]
    res = HQPSolver().solve(8, levels)
    assert [lv.status for lv in res.levels] == ["solved", "solved", "skipped"]
    assert res.levels[2].frozen_rank == 8


def test_last_level_returns_the_minimum_norm_command(rng) -> None:
    """With the shape already right, S1 asks for nothing: the command is ~zero, not an
    arbitrary rigid motion of the team."""
    f = Formation.polygon(4, 2.0)
    st = TeamState(np.column_stack([f.offsets, np.zeros(4)]), 0.2)
    res = HQPSolver().solve(8, [Level("formation", FormationTask(f).equation(st))])
    assert np.abs(res.x).max() < 1e-4


def test_infeasible_obstacle_is_relaxed_and_named(rng, husky: DiffDrive) -> None:
    """A robot already deep inside the safety distance cannot back off fast enough
    within its wheel limits: the result names the relaxed row instead of raising."""
    f, st = _team(rng, 3)
    obstacle = st.points[1] + np.array([0.05, 0.0])
    limits = (
        WheelSpeedLimit(husky).inequality(st),
        ObstacleLimit(safety=5.0, gain=5.0).inequality(
            st, [np.zeros((0, 2)), obstacle[None], np.zeros((0, 2))]
        ),
    )
    res = HQPSolver().solve(
        6, [Level("formation", FormationTask(f).equation(st), limits)]
    )
    assert res.levels[0].status == "relaxed"
    assert res.relaxed == ("obstacle r1",)
    assert np.abs(wheel_speeds(res.x.reshape(3, 2), husky)).max() <= 6.0 + 1e-3


def test_kept_workspace_gives_the_fresh_answer(rng, husky: DiffDrive) -> None:
    """Warm-started, updated workspaces solve the same problems as fresh ones."""
    kept = HQPSolver(closed_form=False)
    fresh = HQPSolver(reuse=False, closed_form=False)
    for _ in range(5):
        f, st = _team(rng, 4)
        nav = NavigationTask(f, max_speed=0.5)
        nav.set_target(5.0, 5.0, 0.0)
        levels = [
            Level(
                "formation",
                FormationTask(f).equation(st),
                (WheelSpeedLimit(husky).inequality(st),),
            ),
            Level("navigation", nav.equation(st)),
        ]
        assert kept.solve(8, levels).x == pytest.approx(
            fresh.solve(8, levels).x, abs=1e-4
        )
    assert len(kept._cache) == 2


def test_polish_status_is_reported(rng, husky: DiffDrive) -> None:
    """With wheel limits active the answer is polished, and the level says so."""
    f, st = _team(rng, 4)
    form = FormationTask(f, gain=50.0).equation(
        st
    )  # asks for more than the wheels give
    res = HQPSolver().solve(
        8, [Level("formation", form, (WheelSpeedLimit(husky).inequality(st),))]
    )
    assert res.levels[0].status == "solved" and res.levels[0].polished
    assert np.abs(wheel_speeds(res.x.reshape(4, 2), husky)).max() == pytest.approx(
        6.0, abs=1e-6
    )


def test_workspace_cache_is_bounded(rng, husky: DiffDrive) -> None:
    """Ever new constraint shapes (obstacles coming and going) do not grow the cache
    past its bound; the least recently used shape is dropped."""
    solver = HQPSolver(max_workspaces=3, closed_form=False)
    f, st = _team(rng, 3)
    form = FormationTask(f).equation(st)
    for k in range(6):
        obstacles = [np.full((k % 6 + 1, 2), 50.0), np.zeros((0, 2)), np.zeros((0, 2))]
        limits = (ObstacleLimit(1.0).inequality(st, obstacles),)
        assert solver.solve(6, [Level("formation", form, limits)]).ok
    assert len(solver._cache) == 3


def test_a_level_no_inequality_binds_is_solved_in_closed_form(
    rng, husky: DiffDrive
) -> None:
    """With the wheels below their limits both levels are solved without OSQP, to
    OSQP's answer where the levels fix the command, and to the exact minimum-norm
    least-squares command where they leave freedom (OSQP stops within its tolerance
    of that objective, its command anywhere along the flat directions); a binding
    limit still goes to OSQP."""
    closed, solver = HQPSolver(), HQPSolver(closed_form=False)
    for _ in range(5):
        f = Formation.polygon(4, 2.0)
        heading = rng.normal(0.0, 0.1, 4)
        st = TeamState(
            np.column_stack([f.offsets + rng.normal(0, 0.02, (4, 2)), heading]), 0.2
        )
        nav = NavigationTask(f, max_speed=0.3)
        nav.set_target(3.0, 0.5, None)
        form = FormationTask(f).equation(st)
        limits = (WheelSpeedLimit(husky).inequality(st),)
        levels = [
            Level("formation", form, limits),
            Level("navigation", nav.equation(st)),
        ]
        res = closed.solve(8, levels)
        assert [lv.closed_form for lv in res.levels] == [True, True]
        assert res.x == pytest.approx(solver.solve(8, levels).x, abs=1e-4)
        one = closed.solve(8, levels[:1])
        w = closed.min_norm_weight
        exact = np.linalg.solve(form.A.T @ form.A + w * np.eye(8), form.A.T @ form.b)
        assert one.levels[0].closed_form
        assert one.x == pytest.approx(exact, abs=1e-8)
    f, st = _team(rng, 4)
    hard = Level(
        "formation",
        FormationTask(f, gain=50.0).equation(st),
        (WheelSpeedLimit(husky).inequality(st),),
    )
    res = closed.solve(8, [hard])
    assert not res.levels[0].closed_form and res.levels[0].iterations > 0
    assert res.x == pytest.approx(solver.solve(8, [hard]).x, abs=1e-6)


def test_osqp_polish_chatter_is_dropped_but_other_threads_still_print(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """OSQP prints on polish through Python's stdout; the solver drops that, and
    only that: a thread printing while a solve runs is not silenced."""
    import threading

    from control.hqp import _quiet

    ready, done = threading.Event(), threading.Event()

    def other() -> None:
        ready.wait()
        print("from another thread")
        done.set()

    worker = threading.Thread(target=other)
    worker.start()
    with _quiet():
        print("inside a solve")
        ready.set()
        done.wait(5)
    worker.join()
    import osqp
    from scipy import sparse

    eye = sparse.csc_matrix(np.eye(2))
    model = osqp.OSQP()
    model.setup(eye, -np.ones(2), eye, -10 * np.ones(2), 10 * np.ones(2), verbose=False)
    with _quiet():
        model.solve(
            raise_error=False
        )  # no active set: OSQP says "Polishing not needed"
    out = capsys.readouterr().out
    assert "from another thread" in out
    assert "inside a solve" not in out
    assert "Polishing" not in out

"""The executor on its own: jobs in, motion and events out, no dispatcher."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim import World, parse_scenario
from sim.executor import ExecEvent, Executor, ExecutorParams, Job, Phase, RobotState

ROOT = Path(__file__).resolve().parents[2]


def _scenario(
    robots: list[tuple[str, list[float]]],
    racks: list[list[float]] | None = None,
    obstacles: list[dict[str, Any]] | None = None,
    width: float = 30.0,
    height: float = 20.0,
) -> Any:
    return parse_scenario(
        {
            "name": "test",
            "map": {
                "width": width,
                "height": height,
                "resolution": 0.25,
                "racks": racks or [],
            },
            "obstacles": obstacles or [],
            "robots": [{"id": rid, "pose": pose} for rid, pose in robots],
        }
    )


def _run(ex: Executor, max_time: float, until: str | None = None) -> list[ExecEvent]:
    events: list[ExecEvent] = []
    while ex.time < max_time:
        events.extend(ex.step())
        if until and any(e.kind == until for e in events):
            break
    return events


def test_single_robot_picks_and_drops() -> None:
    """to_pickup, then carrying, then completed; it ends at the dropoff."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0])]))
    ex = Executor(world)
    events = ex.assign(Job("t", ("a",), (10.0, 2.0), (10.0, 12.0)))
    assert ex.robot_state("a") is RobotState.BUSY
    events += _run(ex, 120, until="completed")
    phases = [e.detail for e in events if e.kind == "phase"]
    assert phases == ["to_pickup", "carrying"]
    assert events[-1].kind == "completed"
    point = world.points[0]
    assert np.hypot(point[0] - 10.0, point[1] - 12.0) < 0.15
    assert ex.robot_state("a") is RobotState.IDLE
    assert world.collisions.as_dict() == {
        "robot_obstacle": 0,
        "robot_rack": 0,
        "robot_robot": 0,
    }


def test_a_blocked_robot_that_completes_its_task_ends_its_deadlock() -> None:
    """A robot counted as blocked that gets to its dropoff after all: the task
    completes and the deadlock counts as resolved, not left open."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0])]))
    ex = Executor(world)
    ex.assign(Job("t", ("a",), (10.0, 2.0), (10.0, 12.0)))
    robot = ex.fleet.robots[0]
    events: list[ExecEvent] = []
    while np.hypot(*(world.points[0] - (10.0, 12.0))) > 0.6 and ex.time < 120:
        events += ex.step()
    # as the stuck check marks a robot blocked by another, its window just begun
    robot.deadlock_open = True
    robot.progress.clear()
    ex.fleet.counts.deadlocks += 1
    events += _run(ex, 120, until="completed")
    assert events[-1].kind == "completed"
    assert ex.deadlocks == ex.deadlocks_resolved == 1
    assert not robot.deadlock_open


def test_single_robot_goes_around_a_box_it_senses() -> None:
    """A box on the straight line: sensed on the way, drawn in, the path replanned."""
    box = {"type": "box", "center": [12.0, 5.0], "size": [2.0, 2.0], "yaw": 0.3}
    world = World(_scenario([("a", [2.0, 5.0, 0.0])], obstacles=[box]))
    ex = Executor(world)
    ex.assign(Job("t", ("a",), (4.0, 5.0), (22.0, 5.0)))
    events = _run(ex, 150, until="completed")
    assert events[-1].kind == "completed"
    assert ex.sensed_obstacles == {0}
    assert ex.replans >= 1
    assert world.collisions.robot_obstacle == 0


def _team_world(
    obstacles: list[dict[str, Any]] | None = None, racks: Any = None
) -> World:
    robots = [
        ("a", [3.0, 8.0, 0.0]),
        ("b", [3.0, 11.0, 0.5]),
        ("c", [5.5, 9.5, -0.5]),
    ]
    return World(_scenario(robots, racks=racks, obstacles=obstacles))


def test_team_passes_an_obstacle_it_only_senses_on_the_way() -> None:
    """The team's planner does not know the box until a member senses it; it then
    replans and carries around it, keeping its shape, touching nothing."""
    box = {"type": "box", "center": [15.0, 10.0], "size": [1.5, 1.5], "yaw": 0.0}
    world = _team_world(obstacles=[box])
    ex = Executor(world)
    events = ex.assign(Job("carry", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0), 0.0))
    events += _run(ex, 300, until="completed")
    assert events[-1].kind == "completed", [e for e in events if e.kind != "phase"]
    phases = [e.detail for e in events if e.kind == "phase"]
    assert phases == ["gathering", "forming", "carrying"]
    assert any(e.kind == "replanned" for e in events)
    assert sum(world.collisions.as_dict().values()) == 0
    rec = ex.records[0]
    assert rec.completed
    assert rec.carry_max_interdistance_error_m < 0.005
    assert rec.final_heading_error_rad is not None
    assert rec.final_heading_error_rad < 0.01


def test_team_routed_around_a_rack_row_not_into_it() -> None:
    """A rack row stands between pickup and dropoff with a gap at one end: the team
    path goes through the gap, which its footprint fits."""
    racks = [[10.0, 0.0, 11.0, 14.0]]
    world = _team_world(racks=racks)
    ex = Executor(world)
    ex.assign(Job("carry", ("a", "b", "c"), (4.0, 9.5), (20.0, 5.0)))
    ys = []
    events: list[ExecEvent] = []
    while ex.time < 300 and not any(e.kind in ("completed", "failed") for e in events):
        events.extend(ex.step())
        if ex.phase("carry") is Phase.CARRYING:
            centre = world.points.mean(axis=0)
            if 9.0 < centre[0] < 12.0:
                ys.append(centre[1])
    assert events[-1].kind == "completed"
    assert world.collisions.robot_rack == 0
    # it crossed the row's line above the row's end, through the gap
    assert ys and min(ys) > 14.0


def test_parked_robot_moves_aside() -> None:
    """An idle robot standing on another's path drives clear of it."""
    world = World(_scenario([("a", [2.0, 10.0, 0.0]), ("idle", [12.0, 10.0, 1.0])]))
    ex = Executor(world)
    ex.assign(Job("t", ("a",), (4.0, 10.0), (22.0, 10.0)))
    moved = False
    events: list[ExecEvent] = []
    while ex.time < 150 and not any(e.kind == "completed" for e in events):
        events.extend(ex.step())
        moved |= ex.robot_state("idle") is RobotState.ASIDE
    assert moved
    assert events[-1].kind == "completed"
    assert world.collisions.robot_robot == 0


def test_head_on_in_an_aisle_is_a_deadlock_and_is_resolved() -> None:
    """Two robots meet head-on in an aisle too narrow to pass: detected, one yields
    (replans the long way round), both arrive, nothing touches."""
    racks = [[6.0, 0.0, 24.0, 8.0], [6.0, 10.4, 24.0, 13.0]]
    world = World(
        _scenario(
            [("a", [3.0, 9.2, 0.0]), ("b", [27.0, 9.2, np.pi])],
            racks=racks,
            height=20.0,
        )
    )
    ex = Executor(world)
    ex.assign(Job("ab", ("a",), (4.0, 9.2), (26.0, 9.2)))
    ex.assign(Job("ba", ("b",), (26.5, 9.2), (3.0, 9.2)))
    events: list[ExecEvent] = []
    while ex.time < 400 and len([e for e in events if e.kind == "completed"]) < 2:
        events.extend(ex.step())
    done = {e.task for e in events if e.kind == "completed"}
    assert done == {"ab", "ba"}
    assert ex.deadlocks >= 1
    assert ex.deadlocks_resolved >= 1
    assert sum(world.collisions.as_dict().values()) == 0


def test_offline_member_hands_the_team_task_back_with_the_load_where_it_is() -> None:
    """A member going offline mid-carry stops the team; the load is set down at the
    team's centre and the task released with that pickup."""
    world = _team_world()
    ex = Executor(world)
    ex.assign(Job("carry", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0)))
    while ex.phase("carry") is not Phase.CARRYING or ex.time < 20:
        ex.step()
        assert ex.time < 200
    events = ex.set_offline("b")
    released = [e for e in events if e.kind == "released"]
    assert len(released) == 1 and released[0].pickup is not None
    assert released[0].pickup[0] > 6.0  # it had carried the load some way
    assert ex.robot_state("a") is RobotState.IDLE
    assert ex.robot_state("b") is RobotState.OFFLINE
    assert ex.phase("carry") is None
    pose = world.poses.copy()
    for _ in range(20):
        ex.step()
    assert np.allclose(world.poses[1], pose[1])  # the offline robot does not move


def test_offline_while_carrying_alone_fails_with_reason() -> None:
    """A single robot's load is on its back: the task fails, saying where it is."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0])]))
    ex = Executor(world)
    ex.assign(Job("t", ("a",), (4.0, 2.0), (25.0, 2.0)))
    while ex.phase("t") is not Phase.CARRYING:
        ex.step()
        assert ex.time < 60
    events = ex.set_offline("a")
    failed = [e for e in events if e.kind == "failed"]
    assert failed and "offline while carrying" in failed[0].detail
    assert ex.phase("t") is None


def test_assign_refuses_busy_or_offline_robots() -> None:
    """A job for a robot that is not free is an error naming it."""
    world = World(_scenario([("a", [2.0, 2.0, 0.0]), ("b", [2.0, 6.0, 0.0])]))
    ex = Executor(world)
    ex.assign(Job("t", ("a",), (4.0, 2.0), (25.0, 2.0)))
    with pytest.raises(ValueError, match="'a' is not free"):
        ex.assign(Job("u", ("a",), (4.0, 2.0), (25.0, 2.0)))
    ex.set_offline("b")
    with pytest.raises(ValueError, match="'b' is not free"):
        ex.assign(Job("v", ("b",), (4.0, 2.0), (25.0, 2.0)))


@pytest.mark.parametrize(
    "changes",
    [
        {"give_up_s": 0.0},  # a give-up that fires at once
        {"arrive_m": -0.1},  # a negative tolerance
        {"stuck_window_s": float("nan")},  # not a number
        {"slot_rotations": True},  # a boolean is no count
        {"aside_rings_m": ()},  # nowhere to move aside to
        {"localisation_gain": 1.5},  # the filter would overshoot
    ],
)
def test_executor_params_refuse_bad_values(changes: dict[str, object]) -> None:
    """Each tuning number is checked when the parameters are made, naming it."""
    from sim import SimError
    from sim.executor import ExecutorParams

    with pytest.raises(SimError, match=next(iter(changes))):
        ExecutorParams(**changes)  # type: ignore[arg-type]


def test_team_turning_round_to_an_opposite_heading_holds_a_millimetre() -> None:
    """Carried east, set down facing west: the turn on the spot changes the turn
    rate from one tick to the next, and the controller solves again at the new
    turn, so the shape stays within 1 mm."""
    world = _team_world()
    ex = Executor(world)
    ex.assign(Job("t", ("a", "b", "c"), (6.0, 9.5), (20.0, 9.5), math.pi))
    events = _run(ex, 300, until="completed")
    assert events[-1].kind == "completed"
    rec = ex.records[0]
    assert rec.carry_max_interdistance_error_m < 0.001
    assert rec.final_heading_error_rad is not None
    assert rec.final_heading_error_rad < 0.01


def test_pentagon_on_a_minimal_graph_holds_a_millimetre() -> None:
    """Five robots in a pentagon held by the fewest edges that keep it rigid."""
    robots = [
        (n, [3.0 + 1.5 * k, 4.0 + (k % 2) * 2.5, 0.0]) for k, n in enumerate("abcde")
    ]
    world = World(_scenario(robots))
    ex = Executor(world)
    job = Job("p", tuple("abcde"), (8.0, 10.0), (22.0, 12.0), 1.5, graph="minimal")
    ex.assign(job)
    events = _run(ex, 400, until="completed")
    assert events[-1].kind == "completed"
    assert ex.records[0].carry_max_interdistance_error_m < 0.001


def test_a_plan_that_comes_back_past_its_start_is_driven_not_held() -> None:
    """A planned path that leaves and returns (PIBT pushing a robot round its goal
    cell) ends where the robot stands: it still heads along the first segment.
    Taking the path's end for its goal held it still for good (quick-20, PIBT)."""
    from sim.executor.single import target

    world = World(_scenario([("a", [2.0, 2.0, 0.0])]))
    ex = Executor(world)
    r = ex.fleet.by_id["a"]
    p = ex.fleet.points_of([r.index])[0]
    up, right = np.array([0.0, 1.25]), np.array([1.25, 0.0])
    loop = [p, p + up, p + up + right, p + right, p]
    r.path, r.seg, r.plan_limit = np.array(loop), 0, 4
    goal, final, _ = target(ex._ctx, r, p)
    assert not final and goal is not None
    assert goal[1] > p[1] + 0.5  # up the first segment, not the end under its feet
    r.seg = 3  # on the last segment, the end is the goal again
    _, final, _ = target(ex._ctx, r, p + right / 3)
    assert final


def test_a_forming_team_steps_back_to_let_a_robot_out_of_its_shape() -> None:
    """A robot with work of its own stands inside the shape a team is forming: S1
    would circle it while it yields to the members, and the ring is too tight to
    drive out of. The members step back, it drives out, and the team forms from
    the wider ring and carries."""
    robots = [
        ("a", [3.0, 8.0, 0.0]),
        ("b", [3.0, 11.0, 0.5]),
        ("c", [5.5, 9.5, -0.5]),
        ("x", [20.0, 16.0, 0.0]),
    ]
    world = World(_scenario(robots))
    ex = Executor(world)
    events = ex.assign(Job("carry", ("a", "b", "c"), (8.0, 9.5), (26.0, 10.0), 0.0))
    while not any(e.detail == "forming" for e in events) and ex.time < 120:
        events.extend(ex.step())
    assert any(e.detail == "forming" for e in events)
    team = ex.fleet.tasks["carry"].team
    assert team is not None and team.slots is not None
    world.poses[3, :2] = team.slots.mean(axis=0)  # it stands in the middle
    ex.assign(Job("errand", ("x",), (8.0, 2.0), (14.0, 2.0)))
    while ex.time < 400 and len({e.task for e in events if e.kind == "completed"}) < 2:
        events.extend(ex.step())
    done = {e.task for e in events if e.kind == "completed"}
    assert done == {"carry", "errand"}, [e for e in events if e.kind != "phase"]
    assert team.made_way == 1
    phases = [e.detail for e in events if e.kind == "phase" and e.task == "carry"]
    assert phases == ["gathering", "forming", "gathering", "forming", "carrying"]
    assert world.collisions.robot_robot == 0
    rec = ex.records[0]
    assert rec.completed and rec.carry_max_interdistance_error_m < 0.005


def test_a_second_team_load_waits_for_the_first_to_leave_its_spot() -> None:
    """Two loads cannot lie on one spot: a team job whose pickup lies within both
    shapes' reach of a team gathering there is not free to start, one far off or of
    a small shape is, and the spot frees once the first team has carried off."""
    world = _team_world()
    ex = Executor(world)
    ex.assign(Job("first", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0), 0.0))
    again = Job("second", ("d", "e", "f"), (4.5, 9.5), (20.0, 5.0))
    assert not ex.spot_free(again)
    assert ex.spot_free(replace(again, pickup=(15.0, 9.5)))
    assert ex.spot_free(replace(again, robots=("d",)))  # one robot carries no shape
    near_small = replace(again, pickup=(6.5, 9.5), spacing=0.5)
    near_wide = replace(again, pickup=(6.5, 9.5), spacing=3.0)
    assert ex.spot_free(near_small) and not ex.spot_free(near_wide)
    _run(ex, 300, until="completed")
    assert ex.spot_free(again)


def test_teams_bound_for_one_drop_start_one_at_a_time_under_planned_traffic() -> None:
    """Under planned traffic a team job whose drop lies within both shapes' reach
    of the drop another team is gathering or forming for waits, one to a drop
    elsewhere does not: on dense-80 five teams started for one spot circled it in
    each other's way for 1000 s. Once that team carries, the next may start and
    follow it (dense-80 seeds 0-2: 1096, 1009, 1080 s against 1228, 1080, 1064 s
    waiting for its set-down), and a third only once the second carries too. The
    reactive rules do not wait."""
    first = Job("first", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0), 0.0)
    same = Job("second", ("d", "e", "f"), (15.0, 9.5), (26.5, 10.0))
    third = Job("third", ("g", "h", "i"), (22.0, 17.5), (26.5, 10.5))
    reactive = Executor(_team_world())
    reactive.assign(first)
    assert reactive.spot_free(same)
    robots = [
        ("a", [3.0, 8.0, 0.0]),
        ("b", [3.0, 11.0, 0.5]),
        ("c", [5.5, 9.5, -0.5]),
        ("d", [12.0, 15.0, 0.0]),
        ("e", [14.0, 15.0, 0.0]),
        ("f", [16.0, 15.0, 0.0]),
    ]
    world = World(_scenario(robots))
    ex = Executor(world, ExecutorParams(traffic="pibt"))
    ex.assign(first)
    assert not ex.spot_free(same)  # it gathers
    assert ex.spot_free(replace(same, dropoff=(26.0, 3.0)))
    assert ex.spot_free(replace(same, robots=("d",)))  # one robot carries no shape
    while ex.time < 120 and ex.phase("first") is not Phase.CARRYING:
        ex.step()
    assert ex.phase("first") is Phase.CARRYING
    assert ex.spot_free(same)  # it carries: the next one follows
    ex.assign(same)
    assert not ex.spot_free(third)  # the follower gathers
    while ex.time < 600 and ex.phase("second") is not Phase.CARRYING:
        ex.step()
    assert ex.phase("second") is Phase.CARRYING
    assert ex.spot_free(third)
    done = [e.task for e in _run(ex, 900) if e.kind == "completed"]
    assert sorted(done) == ["first", "second"]  # one set down, then the other
    assert sum(world.collisions.as_dict().values()) == 0


def test_teams_that_would_meet_head_on_wait_under_planned_traffic() -> None:
    """Under planned traffic a team job whose way runs against a carrying team,
    within both shapes' room of its way, waits (on dense-80's dock band one team
    carrying west met three carrying east abreast, and the four stood for 800 s);
    before that team lifts, and for one the same way, one far off and one across,
    it is free. A job held back goes ahead of a later one that would meet it head
    on, so a stream one way cannot keep the other waiting for good; once the first
    team has set down, it starts. The reactive rules do not wait."""
    first = Job("first", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0), 0.0)  # east
    against = Job("second", ("d", "e", "f"), (22.0, 10.5), (12.0, 9.0))
    reactive = Executor(_team_world())
    reactive.assign(first)
    while reactive.time < 120 and reactive.phase("first") is not Phase.CARRYING:
        reactive.step()
    assert reactive.spot_free(against)
    ex = Executor(_team_world(), ExecutorParams(traffic="pibt"))
    ex.assign(first)
    assert ex.spot_free(against)  # gathering: it stands where it is
    while ex.time < 120 and ex.phase("first") is not Phase.CARRYING:
        ex.step()
    assert ex.phase("first") is Phase.CARRYING
    assert ex.spot_free(replace(against, pickup=(12.0, 9.0), dropoff=(20.0, 10.5)))
    assert ex.spot_free(replace(against, pickup=(22.0, 17.5), dropoff=(12.0, 17.5)))
    assert ex.spot_free(replace(against, pickup=(14.0, 17.0), dropoff=(15.0, 2.0)))
    assert not ex.spot_free(against)
    behind = Job("third", ("g", "h", "i"), (10.0, 9.0), (20.0, 10.0))  # east too
    assert not ex.spot_free(behind)  # the job held back goes first
    _run(ex, 300, until="completed")
    assert ex.spot_free(against)
    ex.assign(replace(against, robots=("a", "b", "c")))
    while ex.time < 600 and ex.phase("second") is not Phase.CARRYING:
        ex.step()
    assert ex.phase("second") is Phase.CARRYING
    assert not ex.spot_free(behind)  # now it meets that one head on


def test_the_tick_calls_each_compiled_part_as_it_was_compiled() -> None:
    """A team gathering, forming and carrying past a box it senses and a rack
    calls every compiled kernel with the types it was warmed with: none compiles
    again inside a tick (a stall of seconds). In a fresh process, so other tests'
    calls do not count."""
    code = """
import numpy as np
from control import team_kernel
from sim import drive_kernel, geometry, neighbours
from sim.executor import Executor, Job
from tests.sim.test_executor import _run, _team_world
box = {"type": "box", "center": [15.0, 10.0], "size": [1.5, 1.5], "yaw": 0.0}
racks = [[10.0, 0.0, 11.0, 6.0]]
ex = Executor(_team_world(obstacles=[box], racks=racks))
ex.assign(Job("carry", ("a", "b", "c"), (4.0, 9.5), (26.0, 10.0), 0.0))
events = _run(ex, 300, until="completed")
assert events[-1].kind == "completed"
kernels = [drive_kernel.kernel(), drive_kernel.lookahead(), drive_kernel.remaining()]
kernels += [team_kernel.kernel(), team_kernel.state()]
kernels += list(geometry._kernels()) + list(neighbours._kernels())
print([len(k.signatures) for k in kernels])
"""
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[1,", *["1,"] * 8, "1]"]

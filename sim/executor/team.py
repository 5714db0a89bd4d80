"""A team carrying one load: members drive to slots about it, form the shape (S1),
carry it along the team's path to the dropoff pose (S2, back to S1 on a jump in
error), and set it down (thesis Table 2.2, :class:`control.FormationController`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from control import FormationController, Stage, TickReport, offset_points
from sim.drive import lookahead_point
from sim.executor.context import Context
from sim.executor.endings import finish
from sim.executor.recovery import stuck_check
from sim.executor.routing import arrived, plan_team, route
from sim.executor.state import (
    Fleet,
    FormationRecord,
    Job,
    Phase,
    RobotRun,
    TaskRun,
    TeamRun,
)
from sim.executor.surroundings import Surroundings

__all__ = [
    "command",
    "gather_progress",
    "progress",
    "spot_free",
    "start",
]


def spot_free(ctx: Context, job: Job) -> bool:
    """Whether a team job may start: its pickup is clear of every other team's
    load (two loads cannot lie on one spot), and, under planned traffic, no other
    team is gathering or forming for a load to the same drop, nor would it meet a
    carrying team head on (:func:`_head_on`; teams still gathering stand, and
    counting them too held dense-80's chain of loads to one drop back 130 s at a
    time).
    There teams that share a drop start one at a time: five started together for
    one spot of dense-80 circled it, each in the others' way, for 1000 s. Once the
    one before carries, the next may start and follow it: waiting for its set-down
    too made each drop's chain of loads serial (dense-80 seeds 0-2 1228, 1080,
    1064 s, against 1096, 1009, 1080 s following). The reactive rules set a load
    down as near as they get, and lose more than they gain by waiting (dense-80:
    1117 s became 1310 s and one task failed)."""
    if len(job.robots) < 2:
        return True
    fleet = ctx.fleet
    mine = job.reach()
    planned = ctx.traffic is not None
    for t in fleet.tasks.values():
        team = t.team
        if team is None:
            continue
        if team.slots is not None and not t.lifted:
            where = team.slots.mean(axis=0)
        else:
            where = fleet.estimate[t.members, :2].mean(axis=0)
        room = mine + team.reach + ctx.maps.warehouse.inflation
        if np.hypot(where[0] - job.pickup[0], where[1] - job.pickup[1]) < room:
            return False
        if not planned:
            continue
        drop = t.job.dropoff
        same = np.hypot(drop[0] - job.dropoff[0], drop[1] - job.dropoff[1]) < room
        if same and not t.lifted:
            return False
        if t.lifted and _head_on(where, drop, job.pickup, job.dropoff, room):
            return _hold_back(fleet, job)
    return not planned or _first_of_its_way(ctx, job, mine)


def _first_of_its_way(ctx: Context, job: Job, mine: float) -> bool:
    """No team job held back longer would meet this one head on (those go first,
    or a stream of teams one way would keep the other way waiting for good);
    entries not asked about for a second are gone (started, or given up)."""
    fleet = ctx.fleet
    now = fleet.time
    held = fleet.held_back
    for tid in [k for k, v in held.items() if now - v[1] > 1.0]:
        del held[tid]
    mine_since = held[job.task][0] if job.task in held else math.inf
    room = 2.0 * mine + ctx.maps.warehouse.inflation
    for tid, (since, _, pickup, drop) in held.items():
        if (since, tid) < (mine_since, job.task) and _head_on(
            pickup, drop, job.pickup, job.dropoff, room
        ):
            return _hold_back(fleet, job)
    held.pop(job.task, None)
    return True


def _hold_back(fleet: Fleet, job: Job) -> bool:
    """Note that ``job`` waits to keep out of a team's way; False."""
    now = fleet.time
    first = fleet.held_back.get(job.task, (now,))[0]
    fleet.held_back[job.task] = (first, now, job.pickup, job.dropoff)
    return False


def _head_on(
    a_from: Sequence[float],
    a_to: Sequence[float],
    b_from: Sequence[float],
    b_to: Sequence[float],
    room: float,
) -> bool:
    """Whether two carries go opposite ways (more than a right angle apart) along
    straight ways that pass within ``room``: the teams would meet face to face.
    On dense-80's dock band a team carrying west met three carrying east,
    abreast in its way, and the four stood for 800 s."""
    a0, a1 = np.asarray(a_from, dtype=float), np.asarray(a_to, dtype=float)
    b0, b1 = np.asarray(b_from, dtype=float), np.asarray(b_to, dtype=float)
    if float((a1 - a0) @ (b1 - b0)) >= 0.0:
        return False
    return _segments_gap(a0, a1, b0, b1) < room


def _segments_gap(
    a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray
) -> float:
    """The least distance between segments ``a0 a1`` and ``b0 b1`` (0 where they
    cross)."""

    def side(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    if (
        side(a0, a1, b0) * side(a0, a1, b1) < 0.0
        and side(b0, b1, a0) * side(b0, b1, a1) < 0.0
    ):
        return 0.0

    def to_segment(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> float:
        d = s1 - s0
        n = float(d @ d)
        u = 0.0 if n == 0.0 else min(1.0, max(0.0, float((p - s0) @ d) / n))
        return float(np.hypot(*(s0 + u * d - p)))

    return min(
        to_segment(a0, b0, b1),
        to_segment(a1, b0, b1),
        to_segment(b0, a0, a1),
        to_segment(b1, a0, a1),
    )


def start(ctx: Context, job: Job, members: list[int]) -> TaskRun:
    """A team task gathering: slots about the load, each member routed to its own."""
    fleet = ctx.fleet
    record = FormationRecord(job.task, len(members))
    fleet.held_back.pop(job.task, None)
    t = TaskRun(job, members, Phase.GATHERING, fleet.time)
    t.team = TeamRun(job.formation(), record)
    fleet.tasks[job.task] = t
    _assign_slots(ctx, t)
    fleet.records.append(record)
    return t


def _turned(offsets: np.ndarray, centre: np.ndarray, yaw: float) -> np.ndarray:
    """The shape's vertices ``(n, 2)`` about ``centre``, turned by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return centre + offsets @ np.array([[c, s], [-s, c]])


def _matched(positions: np.ndarray, verts: np.ndarray) -> tuple[float, np.ndarray]:
    """Least total distance from members to vertices (linear assignment): the
    total, and for each vertex in turn the member row that takes it."""
    cost = np.hypot(*(positions[:, None, :] - verts[None]).transpose(2, 0, 1))
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].sum()), rows[np.argsort(cols)]


def _assign_slots(ctx: Context, t: TaskRun) -> None:
    """Slots about the load, turned to suit: free of racks and other robots, then
    least total distance to the members."""
    fleet, params, team = ctx.fleet, ctx.params, t.team
    assert team is not None
    centre = np.array(t.job.pickup)
    pos = fleet.points_of(t.members)
    others = np.array(
        [fleet.estimate[j, :2] for j in range(len(fleet.robots)) if j not in t.members]
    ).reshape(-1, 2)
    base = t.job.pickup_heading if t.job.pickup_heading is not None else 0.0
    n = params.slot_rotations
    best: tuple[float, float, np.ndarray, np.ndarray, float] | None = None
    for k in range(n):
        yaw = base + k * (2 * math.pi) / n
        slots = _turned(team.formation.offsets, centre, yaw)
        gaps = (
            np.hypot(*(slots[:, None] - others[None]).transpose(2, 0, 1)).min(axis=1)
            - params.drive.robot_safety
            if len(others)
            else np.inf
        )
        clear = float(np.minimum(ctx.maps.clearance(slots), gaps).min())
        total, order = _matched(pos, slots)
        key = (0.0 if clear >= 0 else -clear, total)
        if best is None or key < (best[0], best[1]):
            best = (key[0], key[1], slots, order, yaw)
    assert best is not None
    _, _, slots, order, yaw = best
    t.members = [t.members[i] for i in order]
    team.slots = slots
    team.load_heading = yaw
    team.at_slot = set()
    team.near_slot = {}
    for m, slot in zip(t.members, slots, strict=True):
        route(ctx, fleet.robots[m], (float(slot[0]), float(slot[1])))


def gather_progress(
    ctx: Context, t: TaskRun, r: RobotRun, p: np.ndarray, near: Surroundings
) -> None:
    """After the world moved, a gathering member: at its slot (or boxed in by its
    team-mates there), it waits; once all wait, the team starts forming."""
    team = t.team
    assert team is not None and team.slots is not None
    slot = team.slots[t.members.index(r.index)]
    if r.index not in team.at_slot:
        if r.goal is not None and arrived(ctx, r, p, ctx.params.slot_m):
            team.at_slot.add(r.index)
            r.clear_motion()
        elif _boxed_in(ctx, t, r, p) and (r.stuck or _kept_off(ctx, t, r)):
            # the others wait at their slots round it: S1 sorts the shape out
            # from here, members kept apart
            team.at_slot.add(r.index)
            r.clear_motion()
        elif r.stuck:
            stuck_check(ctx, t, r, p, (float(slot[0]), float(slot[1])), near)
    if len(team.at_slot) == len(t.members) and t.phase is Phase.GATHERING:
        _start_forming(ctx, t)


def _kept_off(ctx: Context, t: TaskRun, r: RobotRun) -> bool:
    """Planned traffic: the member has stood boxed in short of its slot (a
    team-mate or a stopped robot in its way) for ``traffic_watchdog_s``. Under
    plans made every few seconds it is never seen stuck, and its team would
    gather for good."""
    team = t.team
    assert team is not None
    if ctx.traffic is None:
        return False
    now = ctx.fleet.time
    since = team.near_slot.setdefault(r.index, now)
    return now - since > ctx.params.traffic_watchdog_s


def _boxed_in(ctx: Context, t: TaskRun, r: RobotRun, p: np.ndarray) -> bool:
    """Every other member is at its slot and this one is stuck within the shape's
    reach of its own: close enough for S1 to finish the job."""
    team = t.team
    assert team is not None and team.slots is not None
    if len(team.at_slot) != len(t.members) - 1:
        return False
    slot = team.slots[t.members.index(r.index)]
    limit = ctx.params.boxed_in_reach * team.reach + ctx.params.boxed_in_m
    return float(np.hypot(*(p - slot))) < limit


def _relabel(ctx: Context, t: TaskRun) -> None:
    """Match members to the shape's vertices as they stand now (best rotation, then
    linear assignment): one that joined from the wrong side would otherwise have to
    pass its team-mates, which member separation forbids."""
    team = t.team
    assert team is not None
    pts = ctx.fleet.points_of(t.members)
    centre = pts.mean(axis=0)
    n = ctx.params.relabel_rotations
    best: tuple[float, np.ndarray] | None = None
    for k in range(n):
        verts = _turned(team.formation.offsets, centre, k * (2 * math.pi) / n)
        total, order = _matched(pts, verts)
        if best is None or total < best[0]:
            best = (total, order)
    assert best is not None
    t.members = [t.members[i] for i in best[1]]


def _start_forming(ctx: Context, t: TaskRun) -> None:
    """Everyone waits at the load: relabel, make the controller, plan the carry."""
    fleet, team = ctx.fleet, t.team
    assert team is not None
    t.phase = Phase.FORMING
    team.record.assembled_at = fleet.time
    for m in t.members:
        fleet.robots[m].clear_motion()
    _relabel(ctx, t)
    ctl = FormationController(
        team.formation,
        fleet.model,
        ctx.params.controller,
        cooperative=ctx.traffic is not None,
    )
    team.controller = ctl
    team.planner = ctx.maps.team_planner(team.formation)
    plan_team(ctx, t)
    assert team.path is not None
    first = team.path[min(1, len(team.path) - 1)]
    ctl.set_goal(float(first[0]), float(first[1]), None)
    ctx.log.task("phase", t, Phase.FORMING.value)


def command(
    ctx: Context,
    t: TaskRun,
    commands: np.ndarray,
    seen: list[np.ndarray],
    near: Surroundings,
) -> None:
    """Write a formed team's ``[v, omega]`` rows into ``commands`` ``(N, 2)``: the
    HQP's answer for the goal ahead on its path, with sensed points, racks and
    robots outside the team as obstacles; then update the carry figures."""
    fleet, params, team = ctx.fleet, ctx.params, t.team
    assert team is not None
    ctl = team.controller
    assert ctl is not None and team.path is not None
    poses = fleet.estimate[t.members]
    pts = offset_points(poses, fleet.model.offset)
    centre = pts.sum(axis=0) / len(pts)
    if _intruded(ctx, t, near):
        commands[t.members] = 0.0
        if fleet.time - team.intruded_since >= params.make_way_after_s:
            _make_way(ctx, t)
        return
    team.intruded_since = math.inf
    if team.yield_until > fleet.time and not team.final:
        ctl.navigation.set_target(float(centre[0]), float(centre[1]), None)
    elif (ctl.stage is Stage.S2 or t.lifted) and not team.final:
        target, team.seg = lookahead_point(
            team.path, centre, team.seg, params.team_lookahead_m
        )
        if (
            team.path_full
            and team.seg >= len(team.path) - 2
            and np.hypot(*(centre - team.path[-1])) < params.team_lookahead_m
        ):
            team.final = True
            ctl.set_goal(*t.job.dropoff, t.job.dropoff_heading)
        else:
            ctl.navigation.set_target(float(target[0]), float(target[1]), None)
    reach = params.controller.obstacle_range
    # the team shares what any member senses (Eq. 2.30): one pool, member by member
    parts = []
    for m in t.members:
        parts.append(seen[m])
        parts.append(near.racks_of(m, reach))
    obstacles = [np.concatenate(parts)]
    others = None
    idx = near.robots_near(pts, reach, t.members)
    if len(idx):
        v = fleet.velocity[idx, 0]
        th = fleet.estimate[idx, 2]
        vel = np.column_stack([v * np.cos(th), v * np.sin(th)])
        others = (fleet.estimate[idx, :2], vel)
    u, rep = ctl.step(poses, fleet.world.dt, obstacles, others)
    team.last_report = rep
    commands[t.members] = u
    team.stage = rep.stage.value
    rec = team.record
    if rep.stage is Stage.S2 and not t.lifted:
        if rec.s1_converged_s is None and rec.assembled_at is not None:
            rec.s1_converged_s = fleet.time - rec.assembled_at
        t.phase = Phase.CARRYING
        ctx.log.task("phase", t, Phase.CARRYING.value)
    if t.lifted:
        # the load is on: every tick counts toward the carry figures (true poses)
        true = offset_points(fleet.world.poses[t.members], fleet.model.offset)
        err = ctl.formation_task.errors(true)
        worst = float(err.max()) if len(err) else 0.0
        rec.carry_max_interdistance_error_m = max(
            rec.carry_max_interdistance_error_m, worst
        )
        rec.carry_sq_sum += float(err @ err) / len(err) if len(err) else 0.0
        rec.carry_samples += 1
        assert rep.pose is not None
        team.load_heading = float(rep.pose[2])
        _watch(ctx, t, centre, rep)


def _intruded(ctx: Context, t: TaskRun, near: Surroundings) -> bool:
    """A team forming its shape (load not yet on) has a robot outside the team
    standing inside the shape's footprint (noting since when)."""
    team = t.team
    assert team is not None
    if t.lifted or t.phase is not Phase.FORMING or team.slots is None:
        return False
    if team.made_way >= ctx.params.make_way_tries:
        return False  # it does not leave: the forming watchdog decides
    centre = team.slots.mean(axis=0)[None, :]
    if not len(near.robots_near(centre, team.reach, t.members)):
        return False
    team.intruded_since = min(team.intruded_since, ctx.fleet.time)
    return True


def _make_way(ctx: Context, t: TaskRun) -> None:
    """A robot of no concern to the team stands inside the shape it forms: S1
    would circle it for good while it yields to them, and the ring is too tight to
    drive out of. The members step back, each straight away from the load, and
    gather again there; the shape then forms from the wider ring."""
    fleet, params, team = ctx.fleet, ctx.params, t.team
    assert team is not None and team.slots is not None
    centre = team.slots.mean(axis=0)
    team.made_way += 1
    team.intruded_since = math.inf
    t.phase = Phase.GATHERING
    team.controller = None
    team.at_slot = set()
    team.near_slot = {}
    out = team.reach + params.make_way_m
    pts = fleet.points_of(t.members)
    for m, p in zip(t.members, pts, strict=True):
        d = p - centre
        norm = float(np.hypot(*d))
        way = d / norm if norm > 1e-6 else np.array([1.0, 0.0])
        goal = centre + out * way
        if not bool(ctx.maps.free(goal[None, :])[0]):
            goal = p  # no room behind it: it stays where it is
        route(ctx, fleet.robots[m], (float(goal[0]), float(goal[1])))
    ctx.log.task("phase", t, Phase.GATHERING.value)


def _watch(ctx: Context, t: TaskRun, centre: np.ndarray, rep: TickReport) -> None:
    """Progress of a carrying team along its path (and onto its heading at the
    end): replan when it stops gaining, note since when it has not."""
    fleet, params, team = ctx.fleet, ctx.params, t.team
    assert team is not None and team.path is not None
    rest = team.path[team.seg + 1 :]
    rem = math.hypot(*(centre - rest[0])) if len(rest) else 0.0
    rem += _length_after(team, team.seg + 1)
    if team.final:
        rem = rep.goal_distance + abs(rep.heading_error)
    if team.held:
        team.progress.clear()
    ref = team.progress.push(fleet.time, rem, params.controller.stall_window_s)
    if ref is None:
        team.still = False
        return
    t0, d0 = ref
    team.still = d0 - rem < params.team_stall_m
    if not team.still:
        team.stall_since = None
        return
    if team.stall_since is None:
        team.stall_since = t0
    if (
        ctx.traffic is None
        and not team.final
        and fleet.time - team.last_replan > params.team_replan_s
    ):
        team.last_replan = fleet.time
        fleet.counts.replans += 1
        plan_team(ctx, t)


def _length_after(team: TeamRun, k: int) -> float:
    """Length of the team's path from its point ``k`` on (m), from a table of
    lengths to go made once per path."""
    path = team.path
    assert path is not None
    if team.path_togo is None or team.path_togo[0] is not path:
        seg = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
        table = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
        team.path_togo = (path, table.tolist())
    togo = team.path_togo[1]
    return float(togo[k]) if k < len(togo) else 0.0


def progress(ctx: Context, t: TaskRun) -> None:
    """After the world moved, a formed team: set down at the spot, or fail after
    ``give_up_s`` stalled or unable to form."""
    fleet, params, team = ctx.fleet, ctx.params, t.team
    assert team is not None
    rep = team.last_report
    if rep is None:
        return
    # at the spot the load can go down even if a jump put the team back in S1
    if team.final and (rep.stage is Stage.S2 or (t.lifted and team.still)):
        heading_ok = (
            t.job.dropoff_heading is None
            or abs(rep.heading_error) < params.drop_heading_rad
        )
        close = rep.goal_distance < params.drop_m
        # held short by something on the spot: set down as near as it gets
        settled = team.still and rep.goal_distance < params.settle_m
        if (close and heading_ok) or settled:
            team.record.final_heading_error_rad = _true_heading_error(ctx, t)
            team.record.final_position_error_m = float(
                np.hypot(*(fleet.world.points[t.members].mean(axis=0) - t.job.dropoff))
            )
            team.record.completed = True
            finish(ctx, t, "completed", "")
            return
    if (
        team.stall_since is not None
        and fleet.time - team.stall_since > params.give_up_s
    ):
        c = fleet.points_of(t.members).mean(axis=0)
        finish(
            ctx,
            t,
            "failed",
            f"team stalled at ({c[0]:.1f}, {c[1]:.1f}), "
            f"{rep.goal_distance:.2f} m from the dropoff, for "
            f"{params.give_up_s:g} s",
            retry=True,
        )
    elif (
        t.phase is Phase.FORMING
        and team.record.assembled_at is not None
        and fleet.time - team.record.assembled_at > params.give_up_s
    ):
        c = fleet.points_of(t.members).mean(axis=0)
        finish(
            ctx,
            t,
            "failed",
            f"team could not form its shape at ({c[0]:.1f}, {c[1]:.1f}) in "
            f"{params.give_up_s:g} s",
            retry=True,
        )


def _true_heading_error(ctx: Context, t: TaskRun) -> float | None:
    """|load heading - dropoff heading| from the true poses (None: no heading)."""
    team = t.team
    if t.job.dropoff_heading is None or team is None or team.controller is None:
        return None
    pose = team.controller.navigation.pose(ctx.fleet.world.points[t.members])
    e = pose[2] - t.job.dropoff_heading
    return abs(math.atan2(math.sin(e), math.cos(e)))

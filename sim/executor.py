"""The executor: turns assigned jobs into robot motion, tick by tick.

A single robot drives to the pickup, then to the dropoff, along a planned path
(:mod:`sim.drive`). A team's members drive to slots around the load (assigned by least
total distance), wait for each other, form the shape (S1), carry it along the team's
path to the dropoff and its heading (S2, falling back to S1 on a jump in error), set it
down and are released (thesis Table 2.2, :class:`control.FormationController`).

Around that: what robots sense is drawn into the planners' grids and paths that now
cross it are replanned; idle robots in someone's way move aside; robots that stop making
progress against each other are a deadlock, resolved by the one that yields replanning
around the other or backing off. Robots going offline hand their work back.

The executor knows nothing of allocation: it is given jobs and reports events.
"""

from __future__ import annotations

import math
import time as _time
from collections import deque
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
from scipy.optimize import linear_sum_assignment

from control import (
    ControllerParams,
    Formation,
    FormationController,
    Stage,
    TickReport,
    integrate,
    offset_points,
)
from control.graphs import GraphKind
from sim.drive import DriveParams, drive_command, lookahead_point
from sim.geometry import closest_on_rects
from sim.planning import Planner, team_warehouse
from sim.sensing import sense
from sim.warehouse import Warehouse
from sim.world import World

__all__ = [
    "ExecEvent",
    "Executor",
    "ExecutorParams",
    "FormationRecord",
    "Job",
    "Phase",
    "RobotState",
]

Point = tuple[float, float]


class Phase(StrEnum):
    """Where a started task stands."""

    TO_PICKUP = "to_pickup"
    GATHERING = "gathering"
    FORMING = "forming"
    CARRYING = "carrying"


class RobotState(StrEnum):
    """What a robot is doing, as the fleet view shows it."""

    IDLE = "idle"
    ASIDE = "moving_aside"
    BUSY = "busy"
    OFFLINE = "offline"


@dataclass(frozen=True)
class Job:
    """A started task as the executor needs it: who, from where to where, what shape.

    ``offsets`` are the team's mounting points in the load frame (None: a regular
    polygon of side ``spacing``); ``pickup_heading`` the load's heading where it
    lies (a load a team set down), else the slots may turn to suit the robots.
    """

    task: str
    robots: tuple[str, ...]
    pickup: Point
    dropoff: Point
    dropoff_heading: float | None = None
    spacing: float = 2.0
    offsets: tuple[Point, ...] | None = None
    graph: GraphKind = "minimal"
    pickup_heading: float | None = None

    def formation(self) -> Formation:
        """The team's shape (thesis Eq. 2.10 graphs)."""
        if self.offsets is not None:
            return Formation.from_offsets(np.array(self.offsets), self.graph)
        return Formation.polygon(len(self.robots), self.spacing, self.graph)


@dataclass(frozen=True)
class ExecEvent:
    """Something the dispatcher and the record need to hear.

    ``kind``: ``phase`` (``detail`` names it), ``completed``, ``failed`` (``detail``
    says why), ``released`` (the task goes back; ``pickup`` and ``pickup_heading``
    say where its load now lies), ``deadlock``, ``replanned``, ``offline``, ``online``.
    """

    time: float
    kind: str
    task: str | None
    robots: tuple[str, ...]
    detail: str = ""
    pickup: Point | None = None
    pickup_heading: float | None = None
    retry: bool = False


@dataclass
class FormationRecord:
    """How one team carry went (scenario-format.md ``formation``)."""

    task: str
    robots: int
    assembled_at: float | None = None
    s1_converged_s: float | None = None
    carry_max_interdistance_error_m: float = 0.0
    carry_sq_sum: float = 0.0
    carry_samples: int = 0
    final_heading_error_rad: float | None = None
    final_position_error_m: float | None = None
    completed: bool = False

    def as_dict(self) -> dict[str, object]:
        """The keys of scenario-format.md, rounded for printing."""
        rms = (
            math.sqrt(self.carry_sq_sum / self.carry_samples)
            if self.carry_samples
            else None
        )
        return {
            "task": self.task,
            "robots": self.robots,
            "s1_converged_s": _round(self.s1_converged_s, 2),
            "carry_max_interdistance_error_m": _round(
                self.carry_max_interdistance_error_m if self.carry_samples else None, 5
            ),
            "carry_rms_interdistance_error_m": _round(rms, 5),
            "final_heading_error_rad": _round(self.final_heading_error_rad, 5),
            "final_position_error_m": _round(self.final_position_error_m, 4),
            "completed": self.completed,
        }


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None else round(float(x), digits)


@dataclass(frozen=True)
class ExecutorParams:
    """Tolerances (m, s) and the behaviours' own parameters."""

    drive: DriveParams = field(default_factory=DriveParams)
    controller: ControllerParams = field(
        default_factory=lambda: ControllerParams(separation_safety=1.45)
    )
    plan_margin_m: float = 0.3
    sensing_range_m: float = 3.0
    arrive_m: float = 0.1
    slot_m: float = 0.1
    near_goal_m: float = 1.6
    stuck_window_s: float = 4.0
    stuck_progress_m: float = 0.15
    give_up_s: float = 120.0
    task_timeout_s: float = 1800.0
    team_lookahead_m: float = 1.5
    drop_m: float = 0.01
    drop_heading_rad: float = 0.004
    settle_m: float = 0.3
    backoff_s: float = 2.0
    aside_check_s: float = 1.0
    localisation_gain: float = 0.25


@dataclass
class _Robot:
    index: int
    id: str
    online: bool = True
    task: str | None = None
    aside: bool = False
    path: np.ndarray | None = None
    path_version: int = -1
    seg: int = 0
    goal: np.ndarray | None = None
    progress: deque[tuple[float, float]] = field(default_factory=deque)
    stuck: bool = False
    backoff_until: float = -1.0
    backoff_dir: np.ndarray | None = None
    deadlock_open: bool = False
    blocked_since: float | None = None


@dataclass
class _Task:
    job: Job
    members: list[int]
    phase: Phase
    started: float
    formation: Formation | None = None
    slots: np.ndarray | None = None
    at_slot: set[int] = field(default_factory=set)
    controller: FormationController | None = None
    planner: Planner | None = None
    path: np.ndarray | None = None
    path_version: int = -1
    seg: int = 0
    final: bool = False
    lifted: bool = False
    record: FormationRecord | None = None
    stage: str = ""
    stall_since: float | None = None
    still: bool = False
    yield_until: float = -math.inf
    last_replan: float = -math.inf
    progress: deque[tuple[float, float]] = field(default_factory=deque)
    last_report: TickReport | None = None
    load_heading: float = 0.0


class Executor:
    """Drives a :class:`World`'s robots through the jobs it is given."""

    def __init__(
        self,
        world: World,
        params: ExecutorParams | None = None,
        localisation_sigma_m: float = 0.0,
    ) -> None:
        self.world = world
        params = params or ExecutorParams()
        if localisation_sigma_m > 0:
            params = _noise_aware(params, localisation_sigma_m)
        self.params = params
        self.model = world.model
        spec = world.scenario.map
        radius = world.radius
        self.warehouse = Warehouse.from_spec(spec, radius + self.params.plan_margin_m)
        self.planner = Planner(self.warehouse)
        self._team_planners: dict[float, Planner] = {}
        self.robots = [_Robot(k, rid) for k, rid in enumerate(world.ids)]
        self._by_id = {r.id: r for r in self.robots}
        self.tasks: dict[str, _Task] = {}
        self.records: list[FormationRecord] = []
        self.sensed_obstacles: set[int] = set()
        self._point_cells: set[tuple[float, int]] = set()
        self._seen_points: list[np.ndarray] = []
        self.estimate = world.measured_poses()
        self._filtered = localisation_sigma_m > 0
        self._last_command = np.zeros((len(self.robots), 2))
        self._last_aside = -math.inf
        self._zone_key: tuple[str, ...] = ()
        self.deadlocks = 0
        self.deadlocks_resolved = 0
        self.replans = 0
        # tick times for the metrics: the newest 200,000 (10,000 s at 20 Hz)
        self.tick_s: deque[float] = deque(maxlen=200_000)
        self.timers = {"control": 0.0, "planning": 0.0, "world": 0.0}
        self._events: list[ExecEvent] = []

    # -- what the runtime asks ---------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated seconds since start."""
        return self.world.time

    def robot_state(self, robot_id: str) -> RobotState:
        """What a robot is doing now."""
        r = self._robot(robot_id)
        if not r.online:
            return RobotState.OFFLINE
        if r.task is not None:
            return RobotState.BUSY
        return RobotState.ASIDE if r.aside else RobotState.IDLE

    def is_free(self, robot_id: str) -> bool:
        """Online and holding no task: it may be given a job."""
        r = self._robot(robot_id)
        return r.online and r.task is None

    def position(self, robot_id: str) -> Point:
        """Where the robot's axle centre is (as localisation has it)."""
        p = self.estimate[self._robot(robot_id).index]
        return (float(p[0]), float(p[1]))

    def phase(self, task_id: str) -> Phase | None:
        """The phase of a running task, None if it is not running."""
        t = self.tasks.get(task_id)
        return None if t is None else t.phase

    def _robot(self, robot_id: str) -> _Robot:
        try:
            return self._by_id[robot_id]
        except KeyError:
            raise KeyError(f"robot: unknown id {robot_id!r}") from None

    def spot_free(self, job: Job) -> bool:
        """Whether a team job's pickup is clear of every other team's load: two
        loads cannot lie on one spot, so a second team waits for the first."""
        if len(job.robots) < 2:
            return True
        mine = _reach(job.formation())
        for t in self.tasks.values():
            if t.formation is None:
                continue
            reach = _reach(t.formation)
            if t.slots is not None and not t.lifted:
                where = t.slots.mean(axis=0)
            else:
                where = self.estimate[t.members, :2].mean(axis=0)
            gap = float(np.hypot(where[0] - job.pickup[0], where[1] - job.pickup[1]))
            if gap < mine + reach + self.warehouse.inflation:
                return False
        return True

    def assign(self, job: Job) -> list[ExecEvent]:
        """Start ``job`` now (its robots must be online and free); its first event."""
        if job.task in self.tasks:
            raise ValueError(f"task {job.task!r}: already running")
        robots = [self._robot(rid) for rid in job.robots]
        for r in robots:
            if not r.online or r.task is not None:
                raise ValueError(f"task {job.task!r}: robot {r.id!r} is not free")
        for r in robots:
            r.task = job.task
            r.aside = False
            self._clear_motion(r)
        members = [r.index for r in robots]
        if len(robots) == 1:
            t = _Task(job, members, Phase.TO_PICKUP, self.time)
            self.tasks[job.task] = t
            self._route(robots[0], job.pickup)
        else:
            t = _Task(job, members, Phase.GATHERING, self.time)
            t.formation = job.formation()
            self.tasks[job.task] = t
            self._assign_slots(t)
            t.record = FormationRecord(job.task, len(members))
            self.records.append(t.record)
        return [self._take(self._emit("phase", t, t.phase.value))]

    def abort(self, task_id: str, reason: str = "canceled") -> ExecEvent | None:
        """Stop a running task where it stands; a carrying team sets its load down.

        Returns the ``released`` event saying where the load lies, None if the task
        was not running.
        """
        t = self.tasks.get(task_id)
        if t is None:
            return None
        return self._take(self._release(t, reason))

    def set_offline(self, robot_id: str) -> list[ExecEvent]:
        """The robot stops where it is; what it was doing is handed back or fails."""
        r = self._robot(robot_id)
        out: list[ExecEvent] = []
        if not r.online:
            return out
        r.online = False
        r.aside = False
        self._clear_motion(r)
        out.append(self._emit("offline", None, "", robots=(r.id,)))
        t = self.tasks.get(r.task) if r.task else None
        if t is not None:
            single = len(t.members) == 1
            if single and t.phase is Phase.CARRYING:
                x, y = self.position(r.id)
                out.append(
                    self._finish(
                        t,
                        "failed",
                        f"robot {r.id} went offline while carrying the load, which "
                        f"stays on it at ({x:.2f}, {y:.2f})",
                    )
                )
            else:
                out.append(self._release(t, f"robot {r.id} went offline"))
        for ev in out:
            self._take(ev)
        return out

    def set_online(self, robot_id: str) -> ExecEvent:
        """The robot is back, idle where it stands."""
        r = self._robot(robot_id)
        r.online = True
        self._clear_motion(r)
        return self._take(self._emit("online", None, "", robots=(r.id,)))

    def forget(self, task_id: str) -> None:
        """Drop the formation record of an ended task (a long run keeps no history)."""
        if task_id not in self.tasks:
            self.records = [r for r in self.records if r.task != task_id]

    def _take(self, ev: ExecEvent) -> ExecEvent:
        """An event returned to the caller at once, so not again by the next step."""
        self._events = [e for e in self._events if e is not ev]
        return ev

    # -- one tick ----------------------------------------------------------------

    def step(self) -> list[ExecEvent]:
        """Sense, decide every robot's command, move the world one step."""
        t0 = _time.perf_counter()
        self._events = []
        self._localise()
        seen = self._sense()
        tp = _time.perf_counter()
        self._replan_blocked()
        self._right_of_way()
        if self.time - self._last_aside >= self.params.aside_check_s:
            self._last_aside = self.time
            self._move_aside()
        tc = _time.perf_counter()
        self.timers["planning"] += tc - tp
        commands = np.zeros((len(self.robots), 2))
        nearby = self._neighbours()
        points = offset_points(self.estimate, self.model.offset)
        rack_pts = closest_on_rects(points, self.world.rack_rects)
        for team in list(self.tasks.values()):
            if len(team.members) > 1 and team.phase in (Phase.FORMING, Phase.CARRYING):
                self._team_tick(team, commands, seen, rack_pts)
        for r in self.robots:
            if not r.online:
                continue
            t = self.tasks.get(r.task) if r.task else None
            if t is not None and len(t.members) > 1 and t.phase is not Phase.GATHERING:
                continue
            commands[r.index] = self._drive(r, seen, rack_pts, nearby, points)
        tw = _time.perf_counter()
        self.timers["control"] += tw - tc
        applied = self.world.step(commands)
        self._last_command = commands
        self._velocity = applied
        self.timers["world"] += _time.perf_counter() - tw
        self._after_step()
        self.tick_s.append(_time.perf_counter() - t0)
        return self._events

    # -- sensing and planning ----------------------------------------------------

    def _localise(self) -> None:
        measured = self.world.measured_poses()
        if not self._filtered:
            self.estimate = measured
            return
        g = self.params.localisation_gain
        pred = integrate(self.estimate, self._last_command, self.world.dt)
        pred[:, :2] += g * (measured[:, :2] - pred[:, :2])
        pred[:, 2] = measured[:, 2]
        self.estimate = pred

    def _sense(self) -> list[np.ndarray]:
        """Closest obstacle points per robot, in the robot's own (estimated) frame."""
        true_pts = self.world.points
        est_pts = offset_points(self.estimate, self.model.offset)
        shapes = self.world.obstacles
        if not shapes:
            return [np.zeros((0, 2)) for _ in self.robots]
        seen = sense(true_pts, shapes, self.params.sensing_range_m)
        shift = est_pts - true_pts
        out = []
        for k, pts in enumerate(seen):
            if len(pts):
                pts = pts + shift[k]
                self._draw(pts)
            out.append(pts)
        if any(len(s) for s in seen):
            d = np.column_stack([s.distance(true_pts) for s in shapes])
            for j in np.flatnonzero((d < self.params.sensing_range_m).any(axis=0)):
                self.sensed_obstacles.add(int(j))
        return out

    def _draw(self, pts: np.ndarray) -> None:
        planners = [self.planner, *self._team_planners.values()]
        for pl in planners:
            res = pl.warehouse.resolution / 2
            new = []
            for p in pts:
                key = (
                    pl.warehouse.inflation,
                    int(p[0] / res) * 100000 + int(p[1] / res),
                )
                if key not in self._point_cells:
                    self._point_cells.add(key)
                    new.append(p)
            if new:
                pl.add_points(np.array(new))
                if pl is self.planner:
                    self._seen_points.append(np.array(new))

    def _team_planner(self, formation: Formation) -> Planner:
        reach = _reach(formation)
        key = round(reach, 3)
        pl = self._team_planners.get(key)
        if pl is None:
            wh = team_warehouse(
                self.warehouse, formation.offsets, self.warehouse.inflation
            )
            pl = Planner(wh)
            if self._seen_points:
                pl.add_points(np.vstack(self._seen_points))
            self._team_planners[key] = pl
        return pl

    def _route(self, r: _Robot, goal: Point, avoid: np.ndarray | None = None) -> bool:
        """Plan ``r``'s path to ``goal`` (around the robots at ``avoid``); False (and
        a straight line) if there is none."""
        pose = self.estimate[r.index]
        start = offset_points(pose[None, :], self.model.offset)[0]
        zones = [(c, rad) for c, rad, who in self._zones() if r.index not in who]
        path = self.planner.plan(
            start, goal, avoid, self.params.drive.robot_safety + 0.1, zones
        )
        r.goal = np.array(goal, dtype=float)
        r.progress.clear()
        r.seg = 0
        r.path_version = self.planner.version
        if path is None:
            r.path = np.array([start, goal], dtype=float)
            return False
        r.path = np.array(path, dtype=float)
        return True

    def _zones(self) -> list[tuple[np.ndarray, float, set[int]]]:
        """Floor reserved by teams gathering or forming: the load's footprint and a
        robot's clearance round it. Others plan around it, so traffic does not
        keep pushing a shape that is trying to settle to half a millimetre."""
        out = []
        for t in self.tasks.values():
            if (
                t.formation is not None
                and t.slots is not None
                and t.phase in (Phase.GATHERING, Phase.FORMING)
            ):
                reach = _reach(t.formation)
                radius = reach + self.warehouse.inflation + 0.5
                out.append((t.slots.mean(axis=0), radius, set(t.members)))
            elif t.formation is not None and t.lifted and t.yield_until > self.time:
                reach = _reach(t.formation)
                radius = reach + self.warehouse.inflation + 0.5
                centre = self.estimate[t.members, :2].mean(axis=0)
                out.append((centre, radius, set(t.members)))
        return out

    def _right_of_way(self) -> None:
        """Two carrying teams closing on each other: the one that started later
        holds still for a while, reserving its floor, and the other plans round it.
        Rigid shapes cannot squeeze past each other the way single robots do."""
        teams = [t for t in self.tasks.values() if t.lifted and t.formation is not None]
        for i, a in enumerate(teams):
            for b in teams[i + 1 :]:
                assert a.formation is not None and b.formation is not None
                ra = _reach(a.formation)
                rb = _reach(b.formation)
                ca = self.estimate[a.members, :2].mean(axis=0)
                cb = self.estimate[b.members, :2].mean(axis=0)
                if float(np.hypot(*(ca - cb))) > ra + rb + 2.0:
                    continue
                later, first = (
                    (a, b)
                    if (a.started, a.job.task) > (b.started, b.job.task)
                    else (b, a)
                )
                if later.yield_until > self.time or first.yield_until > self.time:
                    continue
                if self.time - later.yield_until < 30.0:
                    # it gave way a moment ago and they still meet: the other's turn
                    later, first = first, later
                later.yield_until = self.time + 15.0
                self.replans += 1
                self._plan_team(first)

    def _replan_into_zones(self) -> None:
        """When a team reserves floor, robots whose path crosses it go round."""
        zones = self._zones()
        key = tuple(sorted(self.robots[min(w)].id for _, _, w in zones))
        if key == self._zone_key:
            return
        self._zone_key = key
        if not zones:
            return
        pts = offset_points(self.estimate, self.model.offset)
        for r in self.robots:
            if not (r.online and r.path is not None and r.goal is not None):
                continue
            path = np.vstack([pts[r.index], r.path[r.seg + 1 :]])
            for centre, radius, who in zones:
                if r.index in who:
                    continue
                goal_inside = np.hypot(*(r.goal - centre)) < radius
                if (
                    not goal_inside
                    and _polyline_distance(centre[None, :], path)[0] < radius
                ):
                    self.replans += 1
                    self._route(r, (float(r.goal[0]), float(r.goal[1])))
                    break
        for t in self.tasks.values():
            if t.phase is not Phase.CARRYING or t.path is None or t.formation is None:
                continue
            reach = _reach(t.formation)
            here = pts[t.members].mean(axis=0)
            route = np.vstack([here, t.path[t.seg + 1 :]])
            for centre, radius, who in zones:
                near = _polyline_distance(centre[None, :], route)[0] < radius + reach
                if near and not t.final and not who & set(t.members):
                    self.replans += 1
                    self._plan_team(t)
                    break

    def _replan_blocked(self) -> None:
        self._replan_into_zones()
        for r in self.robots:
            if (
                r.online
                and r.path is not None
                and r.goal is not None
                and r.path_version != self.planner.version
            ):
                r.path_version = self.planner.version
                here = offset_points(
                    self.estimate[r.index : r.index + 1], self.model.offset
                )[0]
                if self.planner.blocked(r.path, r.seg, (here[0], here[1])):
                    self.replans += 1
                    self._route(r, (float(r.goal[0]), float(r.goal[1])))
                    self._emit_robot("replanned", r, "sensed obstacle on the path")
        for t in self.tasks.values():
            if (
                t.phase is Phase.CARRYING
                and t.planner is not None
                and t.path is not None
            ):
                if t.planner.version == t.path_version:
                    continue
                t.path_version = t.planner.version
                c = offset_points(self.estimate[t.members], self.model.offset).mean(0)
                if t.planner.blocked(t.path, t.seg, (c[0], c[1])):
                    self.replans += 1
                    self._plan_team(t)
                    self._emit("replanned", t, "sensed obstacle on the team's path")

    # -- single robots -----------------------------------------------------------

    def _clear_motion(self, r: _Robot) -> None:
        r.path = None
        r.goal = None
        r.seg = 0
        r.progress.clear()
        r.stuck = False
        r.backoff_until = -1.0
        r.deadlock_open = False
        r.blocked_since = None

    def _neighbours(self) -> np.ndarray:
        c = self.estimate[:, :2]
        diff = c[:, None, :] - c[None, :, :]
        return np.hypot(diff[..., 0], diff[..., 1])

    def _drive(
        self,
        r: _Robot,
        seen: list[np.ndarray],
        rack_pts: np.ndarray,
        nearby: np.ndarray,
        points: np.ndarray,
    ) -> np.ndarray:
        k = r.index
        p = points[k]
        reach = self.params.sensing_range_m
        racks = rack_pts[k]
        if len(racks):
            racks = racks[np.hypot(racks[:, 0] - p[0], racks[:, 1] - p[1]) < reach]
        close = np.flatnonzero(nearby[k] < reach)
        robots = self.estimate[close[close != k], :2]
        target: np.ndarray | None = None
        final = False
        if r.backoff_until > self.time and r.backoff_dir is not None:
            target = p + r.backoff_dir
        elif r.path is not None:
            look = self.params.drive.lookahead_m
            target, r.seg = lookahead_point(r.path, p, r.seg, look)
            end = r.path[-1]
            final = math.hypot(p[0] - end[0], p[1] - end[1]) < look + 1e-9
            if final:
                target = end
        elif not (len(seen[k]) or len(racks) or len(robots)):
            return np.zeros(2)
        return drive_command(
            self.estimate[k],
            target,
            final,
            self.model,
            self.params.drive,
            seen[k],
            racks,
            robots,
        )

    def _remaining(self, r: _Robot, p: np.ndarray) -> float:
        assert r.path is not None
        rest = r.path[r.seg + 1 :]
        if not len(rest):
            return float(np.hypot(*(p - r.path[-1])))
        legs = np.hypot(*np.diff(rest, axis=0).T).sum() if len(rest) > 1 else 0.0
        return float(np.hypot(*(p - rest[0])) + legs)

    def _arrived(self, r: _Robot, p: np.ndarray, tolerance: float) -> bool:
        """At the goal, or stuck close to it (something stands on it)."""
        assert r.goal is not None
        d = float(np.hypot(*(p - r.goal)))
        return d < tolerance or (r.stuck and d < self.params.near_goal_m)

    def _watch_progress(self, r: _Robot, p: np.ndarray) -> None:
        """Flag a robot that has not closed on its goal over the window."""
        if r.path is None or r.backoff_until > self.time:
            r.progress.clear()
            r.stuck = False
            return
        rem = self._remaining(r, p)
        r.progress.append((self.time, rem))
        cutoff = self.time - self.params.stuck_window_s
        while len(r.progress) > 1 and r.progress[1][0] <= cutoff:
            r.progress.popleft()
        t0, d0 = r.progress[0]
        if t0 > cutoff:
            r.stuck = False
            return
        moving = d0 - rem >= self.params.stuck_progress_m
        if moving:
            r.blocked_since = None
            if r.deadlock_open:
                r.deadlock_open = False
                self.deadlocks_resolved += 1
        elif r.blocked_since is None:
            r.blocked_since = t0
        r.stuck = not moving

    def _unstick(self, r: _Robot, p: np.ndarray, nearby: np.ndarray) -> None:
        """A stuck robot: yield to a robot in the way (replan around it or back off),
        or replan around what it has sensed."""
        k = r.index
        blockers = [
            j
            for j in np.flatnonzero(nearby[k] < self.params.drive.robot_safety + 0.6)
            if j != k
        ]
        r.progress.clear()
        r.stuck = False
        if r.goal is None:
            return
        goal = (float(r.goal[0]), float(r.goal[1]))
        if blockers:
            if not r.deadlock_open:
                self.deadlocks += 1
                r.deadlock_open = True
                self._emit_robot(
                    "deadlock",
                    r,
                    "blocked by " + ", ".join(self.robots[j].id for j in blockers),
                )
            for j in blockers:
                other = self.robots[j]
                if other.online and other.task is None and not other.aside:
                    self._send_aside(other, force=True)
            if self._route(r, goal, self.estimate[blockers, :2]):
                self.replans += 1
                return
            away = p - self.estimate[blockers, :2].mean(axis=0)
            norm = float(np.hypot(*away)) or 1.0
            r.backoff_dir = away / norm * 1.5
            r.backoff_until = self.time + self.params.backoff_s
            return
        self.replans += 1
        if not self._route(r, goal):
            r.backoff_dir = (
                -(r.path[min(r.seg + 1, len(r.path) - 1)] - p)
                if r.path is not None
                else None
            )
            r.backoff_until = self.time + self.params.backoff_s

    # -- parked robots -----------------------------------------------------------

    def _active_paths(self) -> list[tuple[np.ndarray, float, set[int]]]:
        """Remaining paths in use, each with the clearance it needs and its robots."""
        out = []
        d = self.params.drive.robot_safety + 0.3
        for r in self.robots:
            if r.online and r.task is not None and r.path is not None:
                p = offset_points(
                    self.estimate[r.index : r.index + 1], self.model.offset
                )
                out.append((np.vstack([p, r.path[r.seg + 1 :]]), d, {r.index}))
        for t in self.tasks.values():
            if t.formation is None:
                continue
            reach = _reach(t.formation)
            if t.phase is Phase.CARRYING and t.path is not None:
                centre = self.estimate[t.members, :2].mean(axis=0)
                out.append(
                    (
                        np.vstack([centre, t.path[t.seg + 1 :]]),
                        reach + d,
                        set(t.members),
                    )
                )
            elif t.slots is not None:
                # gathering or forming: the load's footprint must stay clear
                out.append((t.slots.mean(axis=0)[None, :], reach + d, set(t.members)))
        return out

    def _move_aside(self) -> None:
        paths = self._active_paths()
        if not paths:
            return
        for r in self.robots:
            if r.online and r.task is None and not r.aside:
                c = self.estimate[r.index, :2]
                if any(
                    r.index not in who
                    and _polyline_distance(c[None, :], path)[0] < need
                    for path, need, who in paths
                ):
                    self._send_aside(r, paths=paths)

    def _send_aside(
        self,
        r: _Robot,
        force: bool = False,
        paths: list[tuple[np.ndarray, float, set[int]]] | None = None,
    ) -> None:
        """Drive an idle robot to the nearest spot clear of every path in use."""
        paths = self._active_paths() if paths is None else paths
        c = self.estimate[r.index, :2]
        ring = []
        for radius in (2.0, 3.0, 4.0, 5.5, 7.0, 9.0):
            ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            ring.append(c + radius * np.column_stack([np.cos(ang), np.sin(ang)]))
        cand = np.vstack(ring)
        wh = self.warehouse
        ok = wh.clear(cand[:, 0], cand[:, 1])
        ix = np.clip((cand[:, 0] / wh.resolution).astype(int), 0, wh.nx - 1)
        iy = np.clip((cand[:, 1] / wh.resolution).astype(int), 0, wh.ny - 1)
        ok &= self.planner.free[iy, ix]
        margin = np.full(len(cand), np.inf)  # least clearance to a path, less its need
        for path, need, who in paths:
            if r.index in who:
                continue
            margin = np.minimum(margin, _polyline_distance(cand, path) - need)
        others = np.delete(self.estimate[:, :2], r.index, axis=0)
        if len(others):
            ok &= (
                np.hypot(*(cand[:, None, :] - others[None]).transpose(2, 0, 1)).min(
                    axis=1
                )
                > 1.8
            )
        for o in self.robots:
            if o.aside and o.goal is not None and o is not r:
                ok &= np.hypot(*(cand - o.goal).T) > 1.8
        if not ok.any():
            return
        clear = ok & (margin >= 0)
        if clear.any():
            goal = cand[np.flatnonzero(clear)[0]]  # the nearest spot clear of all
        else:
            # nowhere is clear of every path: the spot that crowds them least
            goal = cand[np.flatnonzero(ok)[int(np.argmax(margin[ok]))]]
        if self._route(r, (float(goal[0]), float(goal[1]))):
            r.aside = True
        else:
            self._clear_motion(r)

    # -- teams -------------------------------------------------------------------

    def _assign_slots(self, t: _Task) -> None:
        """Slots about the load, turned to suit: free of racks and other robots, then
        least total distance to the members (linear assignment)."""
        assert t.formation is not None
        off = t.formation.offsets
        centre = np.array(t.job.pickup)
        pos = offset_points(self.estimate[t.members], self.model.offset)
        others = np.array(
            [
                self.estimate[j, :2]
                for j in range(len(self.robots))
                if j not in t.members
            ]
        ).reshape(-1, 2)
        base = t.job.pickup_heading if t.job.pickup_heading is not None else 0.0
        best: tuple[float, float, np.ndarray, np.ndarray, float] | None = None
        for k in range(24):
            yaw = base + k * math.pi / 12
            c, s = math.cos(yaw), math.sin(yaw)
            slots = centre + off @ np.array([[c, s], [-s, c]])
            clear = float(
                np.minimum(
                    _clearance(self, slots),
                    np.hypot(*(slots[:, None] - others[None]).transpose(2, 0, 1)).min(
                        axis=1
                    )
                    - self.params.drive.robot_safety
                    if len(others)
                    else np.inf,
                ).min()
            )
            cost = np.hypot(*(pos[:, None, :] - slots[None]).transpose(2, 0, 1))
            rows, cols = linear_sum_assignment(cost)
            total = float(cost[rows, cols].sum())
            key = (0.0 if clear >= 0 else -clear, total)
            if best is None or key < (best[0], best[1]):
                order = rows[np.argsort(cols)]
                best = (key[0], key[1], slots, order, yaw)
        assert best is not None
        _, _, slots, order, yaw = best
        t.members = [t.members[i] for i in order]
        t.slots = slots
        t.load_heading = yaw
        t.at_slot = set()
        for m, slot in zip(t.members, slots, strict=True):
            self._route(self.robots[m], (float(slot[0]), float(slot[1])))

    def _plan_team(self, t: _Task) -> None:
        assert t.planner is not None
        centre = offset_points(self.estimate[t.members], self.model.offset).mean(axis=0)
        own = set(t.members)
        assert t.formation is not None
        mine = _reach(t.formation)
        zones = [(c, rad + mine) for c, rad, who in self._zones() if not who & own]
        path = t.planner.plan(centre, t.job.dropoff, zones=zones)
        t.path_version = t.planner.version
        t.seg = 0
        t.final = False
        if path is None:
            path = [(float(centre[0]), float(centre[1])), t.job.dropoff]
        t.path = np.array(path, dtype=float)

    def _team_tick(
        self,
        t: _Task,
        commands: np.ndarray,
        seen: list[np.ndarray],
        rack_pts: np.ndarray,
    ) -> None:
        ctl = t.controller
        assert ctl is not None and t.path is not None
        poses = self.estimate[t.members]
        pts = offset_points(poses, self.model.offset)
        centre = pts.mean(axis=0)
        if t.yield_until > self.time and not t.final:
            ctl.navigation.set_target(float(centre[0]), float(centre[1]), None)
        elif (ctl.stage is Stage.S2 or t.lifted) and not t.final:
            target, t.seg = lookahead_point(
                t.path, centre, t.seg, self.params.team_lookahead_m
            )
            if (
                t.seg >= len(t.path) - 2
                and np.hypot(*(centre - t.path[-1])) < self.params.team_lookahead_m
            ):
                t.final = True
                ctl.set_goal(*t.job.dropoff, t.job.dropoff_heading)
            else:
                ctl.navigation.set_target(float(target[0]), float(target[1]), None)
        obstacles = []
        reach = self.params.controller.obstacle_range
        for i, m in enumerate(t.members):
            parts = [seen[m]]
            if rack_pts.shape[1]:
                rp = rack_pts[m]
                parts.append(rp[np.hypot(*(rp - pts[i]).T) < reach])
            obstacles.append(np.vstack(parts))
        outside = [j for j in range(len(self.robots)) if j not in t.members]
        others = None
        if outside:
            c = self.estimate[outside, :2]
            near = (
                np.hypot(*(c[:, None] - pts[None]).transpose(2, 0, 1)).min(axis=1)
                < reach
            )
            if near.any():
                idx = np.array(outside)[near]
                v = getattr(self, "_velocity", np.zeros((len(self.robots), 2)))[idx, 0]
                th = self.estimate[idx, 2]
                vel = np.column_stack([v * np.cos(th), v * np.sin(th)])
                others = (self.estimate[idx, :2], vel)
        u, rep = ctl.step(poses, self.world.dt, obstacles, others)
        t.last_report = rep
        commands[t.members] = u
        t.stage = rep.stage.value
        rec = t.record
        assert rec is not None
        if rep.stage is Stage.S2 and not t.lifted:
            t.lifted = True
            if rec.s1_converged_s is None and rec.assembled_at is not None:
                rec.s1_converged_s = self.time - rec.assembled_at
            t.phase = Phase.CARRYING
            self._emit("phase", t, Phase.CARRYING.value)
        if t.lifted:
            # the load is on: every tick counts toward the carry figures (true poses)
            err = ctl.formation_task.errors(self.world.points[t.members])
            worst = float(err.max()) if len(err) else 0.0
            rec.carry_max_interdistance_error_m = max(
                rec.carry_max_interdistance_error_m, worst
            )
            rec.carry_sq_sum += float((err**2).mean()) if len(err) else 0.0
            rec.carry_samples += 1
            t.load_heading = float(ctl.navigation.pose(pts)[2])
        if t.lifted:
            self._team_watch(t, centre, rep)

    def _team_watch(self, t: _Task, centre: np.ndarray, rep: TickReport) -> None:
        """Progress of a carrying team along its path (and onto its heading at the
        end): replan when it stops gaining, note since when it has not."""
        assert t.path is not None
        rest = t.path[t.seg + 1 :]
        rem = float(np.hypot(*(centre - rest[0]))) if len(rest) else 0.0
        if len(rest) > 1:
            rem += float(np.hypot(*np.diff(rest, axis=0).T).sum())
        if t.final:
            rem = rep.goal_distance + abs(rep.heading_error)
        t.progress.append((self.time, rem))
        cutoff = self.time - self.params.controller.stall_window_s
        while len(t.progress) > 1 and t.progress[1][0] <= cutoff:
            t.progress.popleft()
        t0, d0 = t.progress[0]
        if t0 > cutoff:
            t.still = False
            return
        t.still = d0 - rem < 0.02
        if not t.still:
            t.stall_since = None
            return
        if t.stall_since is None:
            t.stall_since = t0
        if not t.final and self.time - t.last_replan > 10.0:
            t.last_replan = self.time
            self.replans += 1
            self._plan_team(t)

    # -- after the world moved ---------------------------------------------------

    def _after_step(self) -> None:
        pts = offset_points(self.estimate, self.model.offset)
        nearby = self._neighbours()
        for r in self.robots:
            if not r.online:
                continue
            p = pts[r.index]
            if r.path is not None:
                self._watch_progress(r, p)
            t = self.tasks.get(r.task) if r.task else None
            if t is None:
                if r.aside and (
                    r.stuck or (r.goal is not None and self._arrived(r, p, 0.3))
                ):
                    r.aside = False
                    self._clear_motion(r)
                continue
            if len(t.members) == 1:
                self._single_progress(t, r, p, nearby)
            elif t.phase is Phase.GATHERING:
                self._gather_progress(t, r, p, nearby)
        for t in list(self.tasks.values()):
            if len(t.members) > 1 and t.phase in (Phase.FORMING, Phase.CARRYING):
                self._team_progress(t)
            elif self.time - t.started > self.params.task_timeout_s:
                self._finish(
                    t,
                    "failed",
                    f"not done {self.params.task_timeout_s:g} s after it started",
                    retry=True,
                )

    def _single_progress(
        self, t: _Task, r: _Robot, p: np.ndarray, nearby: np.ndarray
    ) -> None:
        goal = t.job.pickup if t.phase is Phase.TO_PICKUP else t.job.dropoff
        if r.goal is not None and self._arrived(r, p, self.params.arrive_m):
            if t.phase is Phase.TO_PICKUP:
                t.phase = Phase.CARRYING
                self._emit("phase", t, Phase.CARRYING.value)
                self._route(r, t.job.dropoff)
            else:
                self._finish(t, "completed", "")
            return
        if r.stuck:
            self._stuck_check(t, r, p, goal, nearby)

    def _stuck_check(
        self, t: _Task, r: _Robot, p: np.ndarray, goal: Point, nearby: np.ndarray
    ) -> None:
        if (
            r.blocked_since is not None
            and self.time - r.blocked_since > self.params.give_up_s
        ):
            self._finish(
                t,
                "failed",
                f"robot {r.id} blocked at ({p[0]:.1f}, {p[1]:.1f}) for "
                f"{self.params.give_up_s:g} s on its way to ({goal[0]:g}, {goal[1]:g})",
                retry=True,
            )
            return
        self._unstick(r, p, nearby)

    def _gather_progress(
        self, t: _Task, r: _Robot, p: np.ndarray, nearby: np.ndarray
    ) -> None:
        assert t.slots is not None
        i = t.members.index(r.index)
        slot = t.slots[i]
        if r.index not in t.at_slot:
            if r.goal is not None and self._arrived(r, p, self.params.slot_m):
                t.at_slot.add(r.index)
                self._clear_motion(r)
            elif r.stuck and self._boxed_in(t, r, p):
                # the others wait at their slots round it: S1 sorts the shape out
                # from here, members kept apart
                t.at_slot.add(r.index)
                self._clear_motion(r)
            elif r.stuck:
                self._stuck_check(t, r, p, (float(slot[0]), float(slot[1])), nearby)
        if len(t.at_slot) == len(t.members) and t.phase is Phase.GATHERING:
            self._start_forming(t)

    def _relabel(self, t: _Task) -> None:
        """Match members to the shape's vertices as they stand now (best rotation,
        then linear assignment): one that joined from the wrong side would
        otherwise have to pass its team-mates, which member separation forbids."""
        assert t.formation is not None
        pts = offset_points(self.estimate[t.members], self.model.offset)
        centre = pts.mean(axis=0)
        best: tuple[float, np.ndarray] | None = None
        for k in range(36):
            yaw = k * math.pi / 18
            c, s = math.cos(yaw), math.sin(yaw)
            verts = centre + t.formation.offsets @ np.array([[c, s], [-s, c]])
            cost = np.hypot(*(pts[:, None, :] - verts[None]).transpose(2, 0, 1))
            rows, cols = linear_sum_assignment(cost)
            total = float(cost[rows, cols].sum())
            if best is None or total < best[0]:
                best = (total, rows[np.argsort(cols)])
        assert best is not None
        t.members = [t.members[i] for i in best[1]]

    def _boxed_in(self, t: _Task, r: _Robot, p: np.ndarray) -> bool:
        """Every other member is at its slot and this one is stuck within the
        shape's reach of its own: close enough for S1 to finish the job."""
        assert t.formation is not None and t.slots is not None
        if len(t.at_slot) != len(t.members) - 1:
            return False
        reach = _reach(t.formation)
        slot = t.slots[t.members.index(r.index)]
        return float(np.hypot(*(p - slot))) < 2.0 * reach + 0.5

    def _start_forming(self, t: _Task) -> None:
        assert t.formation is not None and t.record is not None
        t.phase = Phase.FORMING
        t.record.assembled_at = self.time
        for m in t.members:
            self._clear_motion(self.robots[m])
        self._relabel(t)
        ctl = FormationController(t.formation, self.model, self.params.controller)
        t.controller = ctl
        t.planner = self._team_planner(t.formation)
        self._plan_team(t)
        assert t.path is not None
        first = t.path[min(1, len(t.path) - 1)]
        ctl.set_goal(float(first[0]), float(first[1]), None)
        self._emit("phase", t, Phase.FORMING.value)

    def _team_progress(self, t: _Task) -> None:
        rep = t.last_report
        if rep is None:
            return
        # at the spot the load can go down even if a jump put the team back in S1
        if t.final and (rep.stage is Stage.S2 or (t.lifted and t.still)):
            heading_ok = (
                t.job.dropoff_heading is None
                or abs(rep.heading_error) < self.params.drop_heading_rad
            )
            close = rep.goal_distance < self.params.drop_m
            # held short by something on the spot: set down as near as it gets
            settled = t.still and rep.goal_distance < self.params.settle_m
            if (close and heading_ok) or settled:
                assert t.record is not None
                t.record.final_heading_error_rad = self._true_heading_error(t)
                t.record.final_position_error_m = float(
                    np.hypot(
                        *(self.world.points[t.members].mean(axis=0) - t.job.dropoff)
                    )
                )
                t.record.completed = True
                self._finish(t, "completed", "")
                return
        c = offset_points(self.estimate[t.members], self.model.offset).mean(axis=0)
        if (
            t.stall_since is not None
            and self.time - t.stall_since > self.params.give_up_s
        ):
            self._finish(
                t,
                "failed",
                f"team stalled at ({c[0]:.1f}, {c[1]:.1f}), "
                f"{rep.goal_distance:.2f} m from the dropoff, for "
                f"{self.params.give_up_s:g} s",
                retry=True,
            )
        elif (
            t.phase is Phase.FORMING
            and t.record is not None
            and t.record.assembled_at is not None
            and self.time - t.record.assembled_at > self.params.give_up_s
        ):
            self._finish(
                t,
                "failed",
                f"team could not form its shape at ({c[0]:.1f}, {c[1]:.1f}) in "
                f"{self.params.give_up_s:g} s",
                retry=True,
            )

    def _true_heading_error(self, t: _Task) -> float | None:
        """|load heading - dropoff heading| from the true poses (None: no heading)."""
        if t.job.dropoff_heading is None or t.controller is None:
            return None
        pose = t.controller.navigation.pose(self.world.points[t.members])
        e = pose[2] - t.job.dropoff_heading
        return abs(math.atan2(math.sin(e), math.cos(e)))

    # -- endings -----------------------------------------------------------------

    def _finish(
        self, t: _Task, kind: str, detail: str, retry: bool = False
    ) -> ExecEvent:
        where = self._load_at(t)
        del self.tasks[t.job.task]
        for m in t.members:
            r = self.robots[m]
            r.task = None
            self._clear_motion(r)
        ev = self._emit(kind, t, detail)
        if retry:
            # a retry starts from where the load is now
            ev = replace(ev, retry=True, pickup=where[0], pickup_heading=where[1])
            self._events[-1] = ev
        return ev

    def _load_at(self, t: _Task) -> tuple[Point, float | None]:
        """Where a task's load lies: at its pickup until lifted, then with its
        robots (a team's centre, a single robot's own position)."""
        if len(t.members) == 1 and t.phase is Phase.CARRYING:
            return self.position(self.robots[t.members[0]].id), None
        if t.lifted:
            c = offset_points(self.estimate[t.members], self.model.offset).mean(axis=0)
            return (float(c[0]), float(c[1])), t.load_heading
        return t.job.pickup, t.job.pickup_heading

    def _release(self, t: _Task, reason: str) -> ExecEvent:
        """Hand a task back; a lifted load is set down where the team stands."""
        pickup, heading = self._load_at(t)
        if len(t.members) == 1:
            pickup, heading = t.job.pickup, t.job.pickup_heading
        del self.tasks[t.job.task]
        for m in t.members:
            r = self.robots[m]
            r.task = None
            self._clear_motion(r)
        ev = ExecEvent(
            self.time,
            "released",
            t.job.task,
            tuple(self.robots[m].id for m in t.members),
            reason,
            pickup,
            heading,
        )
        self._events.append(ev)
        return ev

    def _emit(
        self, kind: str, t: _Task | None, detail: str, robots: tuple[str, ...] = ()
    ) -> ExecEvent:
        ev = ExecEvent(
            self.time,
            kind,
            None if t is None else t.job.task,
            robots
            or (() if t is None else tuple(self.robots[m].id for m in t.members)),
            detail,
        )
        self._events.append(ev)
        return ev

    def _emit_robot(self, kind: str, r: _Robot, detail: str) -> None:
        self._events.append(ExecEvent(self.time, kind, r.task, (r.id,), detail))

    # -- views -------------------------------------------------------------------

    def stage_of(self, robot_id: str) -> str:
        """What the trace calls the robot's behaviour now."""
        r = self._robot(robot_id)
        if not r.online:
            return "offline"
        t = self.tasks.get(r.task) if r.task else None
        if t is None:
            return "aside" if r.aside else "idle"
        if len(t.members) > 1 and t.phase in (Phase.FORMING, Phase.CARRYING):
            return t.stage or "S1"
        return t.phase.value

    def task_of(self, robot_id: str) -> str | None:
        """The task the robot is running, if any."""
        return self._robot(robot_id).task

    def path_of(self, robot_id: str) -> np.ndarray | None:
        """The path the robot (or its team) follows, waypoints ``(k, 2)``."""
        r = self._robot(robot_id)
        t = self.tasks.get(r.task) if r.task else None
        if t is not None and t.phase in (Phase.FORMING, Phase.CARRYING):
            return t.path
        return r.path

    def teams(self) -> list[tuple[str, tuple[str, ...], Formation, str]]:
        """Running team tasks: task, members in slot order, shape, stage."""
        return [
            (tid, tuple(self.robots[m].id for m in t.members), t.formation, t.stage)
            for tid, t in self.tasks.items()
            if t.formation is not None
        ]


def _reach(formation: Formation) -> float:
    """How far the shape's farthest mounting point lies from the load's centre (m)."""
    return float(np.hypot(*formation.offsets.T).max())


def _noise_aware(params: ExecutorParams, sigma: float) -> ExecutorParams:
    """Thresholds above what localisation noise alone makes the errors read: S1 would
    never see 0.5 mm with centimetre noise, and S2 would keep falling back to S1."""
    c = params.controller
    controller = replace(
        c,
        converge_m=max(c.converge_m, 1.5 * sigma),
        jump_m=max(c.jump_m, 5.0 * sigma),
        goal_tolerance_m=max(c.goal_tolerance_m, 2.0 * sigma),
    )
    return replace(
        params,
        controller=controller,
        drop_m=max(params.drop_m, sigma),
        drop_heading_rad=max(params.drop_heading_rad, sigma),
    )


def _clearance(ex: Executor, points: np.ndarray) -> np.ndarray:
    """How far each point is inside free space of the fleet grid (negative: blocked)."""
    wh = ex.warehouse
    ix = np.clip((points[:, 0] / wh.resolution).astype(int), 0, wh.nx - 1)
    iy = np.clip((points[:, 1] / wh.resolution).astype(int), 0, wh.ny - 1)
    ok = ex.planner.free[iy, ix] & wh.clear(points[:, 0], points[:, 1])
    return np.where(ok, 0.0, -1.0)


def _polyline_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` ``(m, 2)`` to the polyline ``path``."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    q = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(q) == 1:
        return np.hypot(*(p - q[0]).T)
    a, b = q[:-1], q[1:]
    d = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("mkj,kj->mk", p[:, None, :] - a[None], d) / length2, 0.0, 1.0)
    closest = a[None] + t[..., None] * d[None]
    return np.hypot(*(p[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)

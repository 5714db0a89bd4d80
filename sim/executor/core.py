"""The executor: the public face of the package, and the tick order."""

from __future__ import annotations

import time as _time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from control import Formation, TickReport, integrate, offset_points, team_kernel
from sim import drive_kernel, geometry, neighbours
from sim.energy import Batteries
from sim.executor import aside, single, team, traffic
from sim.executor.context import Context
from sim.executor.endings import finish, release
from sim.executor.events import EventLog, ExecEvent
from sim.executor.params import ExecutorParams, noise_aware
from sim.executor.parking import Parking
from sim.executor.recovery import watch_progress
from sim.executor.routing import arrived, remaining_all, route
from sim.executor.sensed import SensedMap
from sim.executor.state import (
    Fleet,
    FormationRecord,
    Job,
    Phase,
    Point,
    RobotRun,
    RobotState,
    TaskRun,
)
from sim.executor.surroundings import Surroundings
from sim.neighbours import RackIndex
from sim.traffic import FloorGraph, guidance, pibt_kernel
from sim.warehouse import Warehouse
from sim.world import World

__all__ = ["Executor", "RobotStatus", "TeamStatus", "warm_kernels"]


def warm_kernels() -> None:
    """Compile (or load from numba's cache) every compiled part of the tick: the
    fleet drive (with the lookahead point and the path length left), the team tick,
    the obstacle geometry, the rack and robot lookups, PIBT's guidance search and
    its rollout (once per process)."""
    drive_kernel.warm()
    team_kernel.warm()
    geometry.warm()
    neighbours.warm()
    guidance.warm()
    pibt_kernel.warm()


class TeamStatus(NamedTuple):
    """A running team task as views show it: members in slot order, shape, stage,
    and the controller's last report (None before it formed)."""

    task: str
    members: tuple[str, ...]
    formation: Formation
    stage: str
    report: TickReport | None


class RobotStatus(NamedTuple):
    """One robot as views show it (:meth:`Executor.robot_statuses`): what it is
    doing, its task, its stage, the path it (or its team) follows, and its charge
    (None without a battery model)."""

    id: str
    state: RobotState
    task: str | None
    stage: str
    path: np.ndarray | None
    soc: float | None
    charging: bool


def _state(r: RobotRun) -> RobotState:
    if not r.online:
        return RobotState.OFFLINE
    if r.task is not None:
        return RobotState.BUSY
    return RobotState.ASIDE if r.aside else RobotState.IDLE


def _path(r: RobotRun, t: TaskRun | None) -> np.ndarray | None:
    if t is not None and t.phase in (Phase.FORMING, Phase.CARRYING):
        return t.team.path if t.team is not None else None
    return r.path


class Executor:
    """Drives a :class:`World`'s robots through the jobs it is given.

    ``localisation_sigma_m`` > 0 filters the noisy measured poses and raises the
    thresholds above what that noise alone makes the errors read.
    """

    def __init__(
        self,
        world: World,
        params: ExecutorParams | None = None,
        localisation_sigma_m: float = 0.0,
    ) -> None:
        warm_kernels()  # compiled before the first tick, not in it
        self.world = world
        params = params or ExecutorParams()
        if localisation_sigma_m > 0:
            params = noise_aware(params, localisation_sigma_m)
        self.params = params
        self.model = world.model
        inflation = world.radius + params.plan_margin_m
        self.warehouse = Warehouse.from_spec(world.scenario.map, inflation)
        self.fleet = Fleet(world)
        self.maps = SensedMap(self.warehouse)
        self.log = EventLog(self.fleet)
        self._ctx = Context(self.fleet, params, self.maps, self.log)
        self.parking = Parking.of(world.scenario)
        self.traffic = traffic.build(self._ctx, self.parking)
        self._ctx = Context(
            self.fleet,
            params,
            self.maps,
            self.log,
            self.traffic.state,
            self.parking,
        )
        self.batteries = Batteries.of(world.scenario)
        self._racks = RackIndex(
            world.rack_rects,
            max(params.sensing_range_m, params.controller.obstacle_range),
        )
        self._near: Surroundings | None = None
        self._filtered = localisation_sigma_m > 0
        # tick times for the metrics: the newest 200,000 (10,000 s at 20 Hz)
        self.tick_s: deque[float] = deque(maxlen=200_000)
        self.timers = {"control": 0.0, "planning": 0.0, "world": 0.0}
        # robot-seconds on a task standing still on the way (_count_waiting)
        self.waiting_s = 0.0
        # robot-seconds on a task driving, and team members waiting for each other
        self.driving_s = 0.0
        self.team_wait_s = 0.0

    # -- what the runtime reads --------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated seconds since start."""
        return self.world.time

    @property
    def estimate(self) -> np.ndarray:
        """Estimated poses ``(N, 3)``."""
        return self.fleet.estimate

    @property
    def last_command(self) -> np.ndarray:
        """The commands ``(N, 2)`` ``[v, omega]`` asked for on the last tick."""
        return self.fleet.last_command

    @property
    def records(self) -> list[FormationRecord]:
        """How each team carry went, oldest first (ended tasks' until forgotten)."""
        return self.fleet.records

    @property
    def floor(self) -> FloorGraph | None:
        """The traffic layer's cell graph (None under the reactive rules alone)."""
        tr = self._ctx.traffic
        return None if tr is None else tr.graph

    @property
    def sensed_obstacles(self) -> set[int]:
        """Indices of the scenario's unmapped obstacles some robot has sensed."""
        return self.maps.obstacles

    @property
    def deadlocks(self) -> int:
        """Deadlock episodes detected."""
        return self.fleet.counts.deadlocks

    @property
    def deadlocks_resolved(self) -> int:
        """Deadlock episodes that ended with the robot moving again."""
        return self.fleet.counts.deadlocks_resolved

    @property
    def pibt_step_ms(self) -> float | None:
        """Mean wall time of one PIBT step of the whole fleet (None: no PIBT)."""
        tr = self._ctx.traffic
        if tr is None or not tr.steps:
            return None
        return 1e3 * tr.step_s / tr.steps

    @property
    def replans(self) -> int:
        """Paths planned again, for whatever reason (fleet plans included)."""
        tr = self._ctx.traffic
        return self.fleet.counts.replans + (tr.replans if tr is not None else 0)

    def robot_state(self, robot_id: str) -> RobotState:
        """What a robot is doing now."""
        return _state(self.fleet.robot(robot_id))

    def is_free(self, robot_id: str) -> bool:
        """Online and holding no task: it may be given a job."""
        r = self.fleet.robot(robot_id)
        return r.online and r.task is None

    def position(self, robot_id: str) -> Point:
        """Where the robot's axle centre is (as localisation has it)."""
        p = self.fleet.estimate[self.fleet.robot(robot_id).index]
        return (float(p[0]), float(p[1]))

    def job(self, task_id: str) -> Job | None:
        """What a running task was started with, None if it is not running."""
        t = self.fleet.tasks.get(task_id)
        return None if t is None else t.job

    def phase(self, task_id: str) -> Phase | None:
        """The phase of a running task, None if it is not running."""
        t = self.fleet.tasks.get(task_id)
        return None if t is None else t.phase

    def stage_of(self, robot_id: str) -> str:
        """What the trace calls the robot's behaviour now."""
        r = self.fleet.robot(robot_id)
        return self._stage(r, self.fleet.task_of(r))

    def _stage(self, r: RobotRun, t: TaskRun | None) -> str:
        if not r.online:
            return "offline"
        if t is None:
            if self._charging(r):
                return "charging"
            return "aside" if r.aside else "idle"
        if t.team is not None and t.phase in (Phase.FORMING, Phase.CARRYING):
            return t.team.stage or "S1"
        return t.phase.value

    def charge(self, robot_id: str) -> float | None:
        """The robot's state of charge in [0, 1]; None without a battery model."""
        if self.batteries is None:
            return None
        return float(self.batteries.soc[self.fleet.robot(robot_id).index])

    def charging(self, robot_id: str) -> bool:
        """Whether the robot stands on a charger, charging."""
        return self._charging(self.fleet.robot(robot_id))

    def _charging(self, r: RobotRun) -> bool:
        b = self.batteries
        return b is not None and b.charging(r.index)

    def task_of(self, robot_id: str) -> str | None:
        """The task the robot is running, if any."""
        return self.fleet.robot(robot_id).task

    def path_of(self, robot_id: str) -> np.ndarray | None:
        """The path the robot (or its team) follows, waypoints ``(k, 2)``."""
        r = self.fleet.robot(robot_id)
        return _path(r, self.fleet.task_of(r))

    def robot_statuses(self) -> list[RobotStatus]:
        """Every robot as views show it, in fleet order: one pass, where a view
        of the whole fleet asking robot by robot looked each up five times."""
        fleet = self.fleet
        soc = self.batteries.soc.tolist() if self.batteries is not None else None
        out = []
        for r in fleet.robots:
            t = fleet.task_of(r)
            out.append(
                RobotStatus(
                    r.id,
                    _state(r),
                    r.task,
                    self._stage(r, t),
                    _path(r, t),
                    None if soc is None else soc[r.index],
                    self._charging(r),
                )
            )
        return out

    def teams(self) -> list[TeamStatus]:
        """Running team tasks, in the order they started."""
        fleet = self.fleet
        return [
            TeamStatus(
                tid,
                fleet.ids(t.members),
                t.team.formation,
                t.team.stage,
                t.team.last_report,
            )
            for tid, t in fleet.tasks.items()
            if t.team is not None
        ]

    def spot_free(self, job: Job) -> bool:
        """Whether a team job may start: its pickup clear of other teams' loads,
        under planned traffic no other team at work on a load for its drop
        (:func:`team.spot_free`)."""
        return team.spot_free(self._ctx, job)

    # -- what the runtime asks ---------------------------------------------------

    def assign(self, job: Job) -> list[ExecEvent]:
        """Start ``job`` now (its robots must be online and free); its first event."""
        fleet = self.fleet
        if job.task in fleet.tasks:
            raise ValueError(f"task {job.task!r}: already running")
        robots = [fleet.robot(rid) for rid in job.robots]
        for r in robots:
            if not r.online or r.task is not None:
                raise ValueError(f"task {job.task!r}: robot {r.id!r} is not free")
            if r.external and len(robots) > 1:
                raise ValueError(f"task {job.task!r}: {r.id!r} cannot join a team")
        for r in robots:
            r.task = job.task
            r.aside = False
            r.errand = None
            r.clear_motion()
            self.parking.release(r.index)
        members = [r.index for r in robots]
        if len(robots) == 1:
            t = TaskRun(job, members, Phase.TO_PICKUP, fleet.time)
            fleet.tasks[job.task] = t
            if robots[0].external:
                robots[0].reports.clear()  # its driver sends the order
            else:
                route(self._ctx, robots[0], job.pickup)

        else:
            t = team.start(self._ctx, job, members)
        return [self.log.take(self.log.task("phase", t, t.phase.value))]

    def abort(self, task_id: str, reason: str = "canceled") -> ExecEvent | None:
        """Stop a running task where it stands; a carrying team sets its load down.

        Returns the ``released`` event saying where the load lies, None if the task
        was not running.
        """
        t = self.fleet.tasks.get(task_id)
        if t is None:
            return None
        return self.log.take(release(self._ctx, t, reason))

    def set_offline(self, robot_id: str, reason: str | None = None) -> list[ExecEvent]:
        """The robot stops where it is; what it was doing is handed back or fails,
        ``reason`` saying why (default: it went offline)."""
        r = self.fleet.robot(robot_id)
        out: list[ExecEvent] = []
        if not r.online:
            return out
        why = reason or f"robot {r.id} went offline"
        r.online = False
        r.aside = False
        r.errand = None
        r.clear_motion()
        out.append(self.log.task("offline", None, "", robots=(r.id,)))
        t = self.fleet.task_of(r)
        if t is not None:
            if t.team is None and t.phase is Phase.CARRYING:
                x, y = self.position(r.id)
                out.append(
                    finish(
                        self._ctx,
                        t,
                        "failed",
                        f"{why} while carrying the load, which stays on it at "
                        f"({x:.2f}, {y:.2f})",
                    )
                )
            else:
                out.append(release(self._ctx, t, why))
        for ev in out:
            self.log.take(ev)
        return out

    def send(self, robot_id: str, point: Point) -> None:
        """Send an idle robot to ``point`` to stay there (a charger) until it is
        given a job or :meth:`recall` ed; it is not moved aside or parked."""
        r = self.fleet.robot(robot_id)
        if not r.online or r.task is not None:
            raise ValueError(f"robot {robot_id!r}: not idle")
        if r.external:
            raise ValueError(f"robot {robot_id!r}: driven from outside")
        r.errand = np.array(point, dtype=float)
        r.clear_motion()
        r.aside = True
        route(self._ctx, r, point)

    def recall(self, robot_id: str) -> None:
        """The robot is no longer kept at its errand's point; an idle one there
        moves aside, so the place (a charger) is free for the next robot."""
        r = self.fleet.robot(robot_id)
        if r.errand is None:
            return
        r.errand = None
        if r.online and r.task is None:
            r.clear_motion()
            r.aside = False
            aside.send_aside(self._ctx, r)

    def errand(self, robot_id: str) -> Point | None:
        """Where the robot was sent to stay, if anywhere."""
        e = self.fleet.robot(robot_id).errand
        return None if e is None else (float(e[0]), float(e[1]))

    def set_charger(self, name: str, on: bool) -> None:
        """Take a charger out of service or put it back (KeyError: no such one)."""
        if self.batteries is None:
            raise KeyError("no battery model: nothing charges")
        self.batteries.set_in_service(name, on)

    def set_online(self, robot_id: str) -> ExecEvent:
        """The robot is back, idle where it stands."""
        r = self.fleet.robot(robot_id)
        r.online = True
        r.clear_motion()
        return self.log.take(self.log.task("online", None, "", robots=(r.id,)))

    def set_external(self, robot_id: str) -> None:
        """The robot is driven from outside (a VDA 5050 vehicle): it gets no
        commands; its pose and progress come through :meth:`drive_external`."""
        r = self.fleet.robot(robot_id)
        r.external = True
        r.clear_motion()

    def external(self, robot_id: str) -> bool:
        """Whether the robot is driven from outside."""
        return self.fleet.robot(robot_id).external

    def drive_external(
        self,
        robot_id: str,
        pose: tuple[float, float, float] | None = None,
        charge: float | None = None,
        reports: list[tuple[str, str]] | None = None,
    ) -> None:
        """What a robot driven from outside says: where it stands, its charge
        (0 to 1), and progress on its task (``picked``, ``dropped``, ``failed``
        with its words), taken on the next :meth:`step`."""
        r = self.fleet.robot(robot_id)
        if not r.external:
            raise ValueError(f"robot {robot_id!r}: not driven from outside")
        k = r.index
        if pose is not None:
            self.world.poses[k] = pose
            self.fleet.estimate[k] = pose
        if charge is not None and self.batteries is not None:
            self.batteries.soc[k] = charge
        if reports:
            r.reports.extend(reports)

    def warm_paths(self, goals: Sequence[Point] = ()) -> None:
        """Have the planner ready before the first :meth:`plan_path`, and its
        searches into ``goals`` done (the named places)."""
        self.maps.planner.warm(goals)

    def plan_path(self, start: Point, goal: Point) -> np.ndarray | None:
        """Waypoints ``(k, 2)`` from ``start`` to ``goal`` round the racks and what
        was sensed, None if the way is shut (one search per goal while the map
        is unchanged: paths for vehicles to named places)."""
        path = self.maps.planner.plan_to(start, goal)
        return None if path is None else np.array(path, dtype=float)

    def forget(self, task_id: str) -> None:
        """Drop the formation record of an ended task (a long run keeps no history)."""
        fleet = self.fleet
        if task_id not in fleet.tasks:
            fleet.records = [r for r in fleet.records if r.task != task_id]

    # -- one tick ----------------------------------------------------------------

    def step(self) -> list[ExecEvent]:
        """Sense, decide every robot's command, move the world one step, then see
        what the move achieved. The tick, in order:

        1. localise, sense (drawing what is new into the planners);
        2. traffic: the policy ``params.traffic`` names (:mod:`sim.executor.traffic`)
           decides who may drive where;
        3. commands: formed teams through their HQP, every other robot on its own;
        4. the world step;
        5. progress: arrivals, stuck robots and their recovery, teams set down,
           give-ups and timeouts.
        """
        ctx, p = self._ctx, self.params
        t0 = _time.perf_counter()
        self.log.start_tick()
        self._localise()
        seen = self.maps.sense(self.fleet, p.sensing_range_m)
        tp = _time.perf_counter()
        self.traffic.update(ctx)
        tc = _time.perf_counter()
        self.timers["planning"] += tc - tp
        commands = self._commands(seen)
        tw = _time.perf_counter()
        self.timers["control"] += tw - tc
        applied = self.world.step(commands)
        self.fleet.last_command = commands
        self.fleet.velocity = applied
        self.timers["world"] += _time.perf_counter() - tw
        moving = (np.abs(applied[:, 0]) > 0.02) | (np.abs(applied[:, 1]) > 0.05)
        self._count_waiting(~moving)
        if self.batteries is not None:
            self._drain(moving)
        self._progress()
        self.tick_s.append(_time.perf_counter() - t0)
        return self.log.events

    def _count_waiting(self, still: np.ndarray) -> None:
        """Robot-seconds standing ``still`` on the way (to a pickup, a slot, or with
        the load on), not at the load while the shape forms: time lost to traffic;
        and those driving on a task, and of members waiting for their team-mates
        (at their slots, or while the shape forms)."""
        fleet = self.fleet
        n = driving = team = 0
        stands = still.tolist()  # a task's few rows: plain lookups beat numpy's
        for t in fleet.tasks.values():
            if t.phase is Phase.FORMING:
                team += len(t.members)
                continue
            if t.team is not None and t.phase is Phase.GATHERING:
                rows = [m for m in t.members if m not in t.team.at_slot]
                team += len(t.members) - len(rows)
            else:
                rows = t.members
            k = sum(stands[m] for m in rows)
            n += k
            driving += len(rows) - k
        dt = self.world.dt
        self.waiting_s += n * dt
        self.driving_s += driving * dt
        self.team_wait_s += team * dt

    def idle_count(self) -> int:
        """Robots online with no task, not charging: those that could take work."""
        b = self.batteries
        return sum(
            1
            for r in self.fleet.robots
            if r.online
            and r.task is None
            and not (b is not None and b.charging(r.index))
        )

    def _drain(self, moving: np.ndarray) -> None:
        """Batteries after the step (``moving``: who drove in it); a robot that ran
        flat stops where it is, its work handed back as a fault's is, and a
        ``flat`` event says so."""
        assert self.batteries is not None
        fleet = self.fleet
        load = np.zeros(len(fleet.robots))
        for t in fleet.tasks.values():
            if t.phase is Phase.CARRYING:
                load[t.members] = 1.0 / len(t.members)
        for k in self.batteries.step(
            self.world.dt, self.world.poses[:, :2], moving, load
        ):
            r = fleet.robots[int(k)]
            x, y = self.position(r.id)
            why = f"robot {r.id} ran flat at ({x:.1f}, {y:.1f})"
            self.log.robot("flat", r, why)  # first: the robot is gone, then its work
            for ev in self.set_offline(r.id, why):
                self.log.add(ev)  # what set_offline returns it takes from the log

    def _localise(self) -> None:
        fleet = self.fleet
        measured = self.world.measured_poses()
        if not self._filtered:
            fleet.estimate = measured
            return
        g = self.params.localisation_gain
        pred = integrate(fleet.estimate, fleet.last_command, self.world.dt)
        pred[:, :2] += g * (measured[:, :2] - pred[:, :2])
        pred[:, 2] = measured[:, 2]
        fleet.estimate = pred

    def _commands(self, seen: list[np.ndarray]) -> np.ndarray:
        """Every robot's ``[v, omega]`` ``(N, 2)``: formed teams through their HQP,
        then every robot not in one, all in one vectorised pass."""
        fleet = self.fleet
        commands = np.zeros((len(fleet.robots), 2))
        near = self._near = Surroundings(
            fleet.estimate[:, :2],
            offset_points(fleet.estimate, fleet.model.offset),
            self._racks,
            self.params.sensing_range_m,
        )
        for t in list(fleet.tasks.values()):
            if t.team is not None and t.phase in (Phase.FORMING, Phase.CARRYING):
                team.command(self._ctx, t, commands, seen, near)
        rows = []
        for r in fleet.robots:
            if not r.online or r.external:
                continue
            run = fleet.task_of(r)
            if (
                run is not None
                and run.team is not None
                and run.phase is not Phase.GATHERING
            ):
                continue
            rows.append(r.index)
        commands[rows] = single.commands(self._ctx, rows, seen, near)
        return commands

    def _progress(self) -> None:
        ctx, fleet = self._ctx, self.fleet
        pts = fleet.points()
        near = self._near  # the estimate has not moved since the commands
        assert near is not None
        # every path's length left in one pass, as the paths stand now: a robot
        # whose path an earlier one's progress replaced is measured again
        ahead = remaining_all(fleet.robots, pts)
        was = [(r.path, r.seg) for r in fleet.robots]
        for r in fleet.robots:
            if r.external:
                self._external_progress(r)
                continue
            if not r.online:
                continue
            p = pts[r.index]
            if r.path is not None:
                path, seg = was[r.index]
                fresh = r.path is path and r.seg == seg
                watch_progress(ctx, r, p, ahead[r.index] if fresh else None)
            t = fleet.task_of(r)
            if t is None:
                self._aside_progress(r, p)
            elif t.team is None:
                single.progress(ctx, t, r, p, near)
            elif t.phase is Phase.GATHERING:
                team.gather_progress(ctx, t, r, p, near)
        timeout = self.params.task_timeout_s
        for t in list(fleet.tasks.values()):
            if t.team is not None and t.phase in (Phase.FORMING, Phase.CARRYING):
                team.progress(ctx, t)
            elif self.time - t.started > timeout:
                finish(
                    ctx,
                    t,
                    "failed",
                    f"not done {timeout:g} s after it started",
                    retry=True,
                )

    def _external_progress(self, r: RobotRun) -> None:
        """A robot driven from outside: what its driver reported since the last
        tick moves its task on, as arriving does for one of ours."""
        reports, r.reports = r.reports, []
        t = self.fleet.task_of(r)
        if t is None or not r.online:
            return
        for kind, detail in reports:
            if kind == "picked" and t.phase is Phase.TO_PICKUP:
                t.phase = Phase.CARRYING
                self.log.task("phase", t, Phase.CARRYING.value)
            elif kind == "dropped" and t.phase is Phase.CARRYING:
                finish(self._ctx, t, "completed", "")
                return
            elif kind == "failed":
                finish(self._ctx, t, "failed", detail, retry=True)
                return

    def _aside_progress(self, r: RobotRun, p: np.ndarray) -> None:
        """An idle robot sent aside is there (or as close as it gets). One on an
        errand (a charger) that is not there yet sets off for it again, stuck or
        not: whatever blocked it (a robot leaving the charger) moves on."""
        if r.aside and (
            r.stuck
            or (
                r.goal is not None
                and arrived(self._ctx, r, p, self.params.aside_arrive_m)
            )
        ):
            r.aside = False
            r.clear_motion()
            e = r.errand
            if e is not None and float(np.hypot(*(p - e))) > 0.5:
                r.aside = True
                route(self._ctx, r, (float(e[0]), float(e[1])))

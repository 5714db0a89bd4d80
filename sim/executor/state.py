"""What the executor is given and what it keeps while it runs: jobs, the per-robot and
per-task run state, and the fleet that holds them.

A task's phase is :class:`Phase`; a team's progress through its carry lives in its
:class:`TeamRun`, a robot's route and recovery in its :class:`RobotRun`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from functools import lru_cache

import numpy as np

from control import (
    Formation,
    FormationController,
    ProgressWindow,
    TickReport,
    offset_points,
)
from control.graphs import GraphKind
from sim.planning import Planner
from sim.world import World

__all__ = [
    "Counters",
    "Fleet",
    "FormationRecord",
    "Job",
    "Phase",
    "Point",
    "RobotRun",
    "RobotState",
    "TaskRun",
    "TeamRun",
    "reach",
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
        return _formation(len(self.robots), self.spacing, self.offsets, self.graph)

    def reach(self) -> float:
        """The reach of its shape (:func:`reach`), kept per shape: a team task
        waiting for its spot asks at every tick."""
        return _shape_reach(len(self.robots), self.spacing, self.offsets, self.graph)


def _formation(
    n: int, spacing: float, offsets: tuple[Point, ...] | None, graph: GraphKind
) -> Formation:
    """A job's shape: its mounting points, else a regular polygon of ``n`` sides."""
    if offsets is not None:
        return Formation.from_offsets(np.array(offsets), graph)
    return Formation.polygon(n, spacing, graph)


@lru_cache(maxsize=256)
def _shape_reach(
    n: int, spacing: float, offsets: tuple[Point, ...] | None, graph: GraphKind
) -> float:
    return reach(_formation(n, spacing, offsets, graph))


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


def reach(formation: Formation) -> float:
    """How far the shape's farthest mounting point lies from the load's centre (m)."""
    return float(np.hypot(*formation.offsets.T).max())


@dataclass(eq=False)
class RobotRun:
    """One robot's run state: its task, the route it follows, and its recovery.

    ``path`` is ``(k, 2)`` waypoints of the control point, ``seg`` the segment
    reached, ``path_version`` the planner version the path was last checked
    against. ``progress`` feeds the stuck check; ``blocked_since`` is when it
    last stopped closing on its goal; ``deadlock_open`` a counted deadlock not
    yet resolved; ``backoff_until`` the end of a back-off along ``backoff_dir``.
    """

    index: int
    id: str
    online: bool = True
    task: str | None = None
    aside: bool = False
    path: np.ndarray | None = None
    path_version: int = -1
    seg: int = 0
    goal: np.ndarray | None = None
    progress: ProgressWindow = field(default_factory=ProgressWindow)
    stuck: bool = False
    backoff_until: float = -1.0
    backoff_dir: np.ndarray | None = None
    deadlock_open: bool = False
    blocked_since: float | None = None
    plan_limit: int | None = None  # planned traffic: waypoints it may drive to now
    held: bool = False  # planned traffic: waiting for robots planned before it
    # planned traffic: the path it may drive ends on a cell's centre, where its
    # body (not its control point, a wheel offset ahead) is to stand
    stand: bool = False
    errand: np.ndarray | None = None  # idle, sent to stay at this point (a charger)
    # driven from outside (a VDA 5050 vehicle): no commands of ours, its own reports
    external: bool = False
    reports: list[tuple[str, str]] = field(default_factory=list)

    def clear_motion(self) -> None:
        """Stop following anything: no route, no recovery under way."""
        self.plan_limit = None
        self.held = False
        self.stand = False
        self.path = None
        self.goal = None
        self.seg = 0
        self.progress.clear()
        self.stuck = False
        self.backoff_until = -1.0
        self.deadlock_open = False
        self.blocked_since = None


@dataclass(eq=False)
class TeamRun:
    """A team task's run state from gathering to set-down.

    ``slots`` ``(n, 2)`` are where members gather about the load (rows in member
    order), ``at_slot`` who is there, ``near_slot`` when each first stood
    boxed in short of its slot. From forming on, the ``controller`` tracks
    ``path`` on the team's own ``planner`` grid; ``final`` is the last approach
    onto the dropoff pose. ``yield_until``: holding still to give way. ``still``
    and ``stall_since``: the carry has stopped gaining (since then).
    """

    formation: Formation
    record: FormationRecord
    slots: np.ndarray | None = None
    at_slot: set[int] = field(default_factory=set)
    near_slot: dict[int, float] = field(default_factory=dict)  # first boxed in
    controller: FormationController | None = None
    planner: Planner | None = None
    path: np.ndarray | None = None
    path_version: int = -1
    seg: int = 0
    final: bool = False
    stage: str = ""
    stall_since: float | None = None
    still: bool = False
    yield_until: float = -math.inf
    last_replan: float = -math.inf
    progress: ProgressWindow = field(default_factory=ProgressWindow)
    last_report: TickReport | None = None
    load_heading: float = 0.0
    path_full: bool = True  # the path ends at the dropoff (not where the plan stops)
    held: bool = False  # planned traffic: waiting for robots planned before it
    errand: np.ndarray | None = None  # idle, sent to stay at this point (a charger)
    intruded_since: float = math.inf  # forming with another robot inside the shape
    made_way: int = 0  # times the members stepped back to let one out
    # lengths to go from each point of ``path`` (m), made once for that path; its
    # first point may move in place (planned traffic), and only those past it are read
    path_togo: tuple[np.ndarray, list[float]] | None = None

    @property
    def reach(self) -> float:
        """The shape's reach (m), :func:`reach`."""
        return reach(self.formation)


@dataclass(eq=False)
class TaskRun:
    """A running task: its job, its members (robot rows; a team's in slot order),
    its phase, when it started, and a team's own state (None for one robot)."""

    job: Job
    members: list[int]
    phase: Phase
    started: float
    team: TeamRun | None = None

    @property
    def lifted(self) -> bool:
        """A team has the load on (it reached S2 once): its phase is carrying."""
        return self.team is not None and self.phase is Phase.CARRYING


@dataclass
class Counters:
    """Totals for the metrics."""

    deadlocks: int = 0
    deadlocks_resolved: int = 0
    replans: int = 0
    rescues: int = 0  # the traffic watchdog sent a stalled robot on its own


class Fleet:
    """The robots and running tasks of one world, with where localisation puts them.

    ``estimate`` ``(N, 3)`` are the estimated poses, ``last_command`` and
    ``velocity`` ``(N, 2)`` the commands asked for and applied on the last tick.
    """

    def __init__(self, world: World) -> None:
        self.world = world
        self.model = world.model
        self.robots = [RobotRun(k, rid) for k, rid in enumerate(world.ids)]
        self.by_id = {r.id: r for r in self.robots}
        self.tasks: dict[str, TaskRun] = {}
        self.records: list[FormationRecord] = []
        self.estimate = world.measured_poses()
        self.last_command = np.zeros((len(self.robots), 2))
        self.velocity = np.zeros((len(self.robots), 2))
        self.counts = Counters()
        # team jobs held back from meeting a team head on: task -> (first and
        # last time refused, its pickup, its dropoff), the oldest go first
        self.held_back: dict[str, tuple[float, float, Point, Point]] = {}

    @property
    def time(self) -> float:
        """Simulated seconds since start."""
        return self.world.time

    def robot(self, robot_id: str) -> RobotRun:
        """The run state of ``robot_id``; KeyError naming it if there is none."""
        try:
            return self.by_id[robot_id]
        except KeyError:
            raise KeyError(f"robot: unknown id {robot_id!r}") from None

    def task_of(self, r: RobotRun) -> TaskRun | None:
        """The task ``r`` runs, if any."""
        return self.tasks.get(r.task) if r.task else None

    def ids(self, members: list[int]) -> tuple[str, ...]:
        """Robot ids of the rows ``members``."""
        return tuple(self.robots[m].id for m in members)

    def points(self) -> np.ndarray:
        """Every robot's estimated control point ``(N, 2)``."""
        return offset_points(self.estimate, self.model.offset)

    def points_of(self, rows: list[int] | slice) -> np.ndarray:
        """The estimated control points of ``rows``."""
        return offset_points(self.estimate[rows], self.model.offset)

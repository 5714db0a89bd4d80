"""What planned traffic keeps between ticks: the floor graphs, the plan in force (each
agent's reserved cells and the dependency graph of their passages), and its totals.
The behaviour that fills it is :mod:`sim.executor.planned`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.traffic import DependencyGraph, FloorGraph, Guidance

__all__ = ["AgentPlan", "MoveWatch", "TrafficState"]


@dataclass(eq=False)
class MoveWatch:
    """The plan in force's agents as arrays, for the test every tick of who has
    reached the cell its next move goes to: ``ids[k]``'s robot row ``rows[k]`` (a
    team's first member; ``teams`` lists each team's index and rows), the centre
    ``dst[k]`` of its next move's cell (NaN once its plan is done) and ``last[k]``
    the centre of its plan's last cell."""

    adg: DependencyGraph
    ids: list[str]
    rows: np.ndarray
    teams: list[tuple[int, list[int]]]
    dst: np.ndarray
    last: np.ndarray
    # per team (in ``teams`` order): its index, its size, where its rows start in
    # ``members`` (every team's rows one after another); and which agents are teams
    team_index: np.ndarray = field(init=False)
    sizes: np.ndarray = field(init=False)
    starts: np.ndarray = field(init=False)
    members: np.ndarray = field(init=False)
    is_team: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        sizes = [len(rows) for _, rows in self.teams]
        self.team_index = np.array([k for k, _ in self.teams], dtype=np.int64)
        self.sizes = np.array(sizes, dtype=float)
        self.starts = np.cumsum([0, *sizes], dtype=np.int64)[:-1]
        self.members = np.array(
            [r for _, rows in self.teams for r in rows], dtype=np.int64
        )
        self.is_team = np.zeros(len(self.ids), dtype=bool)
        self.is_team[self.team_index] = True


@dataclass(eq=False)
class AgentPlan:
    """One agent's part of the plan in force: its robot rows (one, or a team's), its
    reserved cells, the point it ends at if the plan reaches its goal, and the
    group it shares floor with (a team and its members)."""

    id: str
    rows: list[int]
    cells: list[int]
    goal_point: np.ndarray | None
    group: str
    goal_cell: int | None = None
    way: np.ndarray | None = None  # the centres its moves go to, made on first use
    # execution, kept between ticks while no move completes: the next move's index,
    # the moves ahead it may chain, how many of those wait on nobody, whether they
    # end at the goal; and the drive path last written with what it was made of
    ahead: tuple[int, int, int, bool] | None = None
    written: tuple[object, ...] | None = None
    written_path: np.ndarray | None = None


@dataclass(eq=False)
class TrafficState:
    """The fleet's planned traffic: ``graph`` the robots' floor (cells of ``cell_m``),
    ``team_graphs`` the cells each team shape fits on, by reach; the plan in
    force and when it was made; what asks for a new one."""

    graph: FloorGraph
    cell_m: float
    team_graphs: dict[float, FloorGraph] = field(default_factory=dict)
    plans: dict[str, AgentPlan] = field(default_factory=dict)
    adg: DependencyGraph | None = None
    # the agents of ``adg`` in one order, their robot rows and next moves' centres
    watch: MoveWatch | None = None
    planned_at: float = -math.inf
    dirty: bool = True
    map_version: int = 0
    promoted: list[str] = field(default_factory=list)
    firm: list[str] = field(default_factory=list)
    replans: int = 0
    fallback: set[int] = field(default_factory=set)
    key: tuple[object, ...] = ()
    home: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    snapped: dict[tuple[float, float], np.ndarray] = field(default_factory=dict)
    home_cells: np.ndarray | None = None  # ``home`` snapped, until the graph changes
    # goal point and reach: its cell and the cells within reach (planned.py)
    goals: dict[tuple[float, float, float], tuple[int | None, frozenset[int]]] = field(
        default_factory=dict
    )
    step_s: float = 0.0  # wall time in PIBT steps (the fleet's, all plans)
    steps: int = 0
    guidance: Guidance | None = None  # PIBT's move costs on ``graph``
    since: dict[str, tuple[object, float]] = field(default_factory=dict)  # goal set
    clear_of: dict[str, frozenset[int]] = field(default_factory=dict)  # a team's way
    # the watchdog: where each robot last made progress, and when (NaN: no work);
    # robots it drives on their own, until when
    progress_at: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rescue: dict[int, float] = field(default_factory=dict)
    # a policy that plans from the windowed planner's survey (PIBT), and its test
    # for a plan running out; None: windowed space-time A* on the clock
    planner: Callable[..., dict[str, list[int]]] | None = None
    running_low: Callable[..., bool] | None = None

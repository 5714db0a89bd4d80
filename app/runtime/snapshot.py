"""What handlers read: an immutable view of the fleet after a tick, built through the
simulation's and the executor's public methods."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.simulation import FINAL, Simulation
from sim.executor import RobotStatus
from sim.scenario import BatterySpec

__all__ = ["BatteryView", "RobotView", "Snapshot", "SnapshotBuilder", "TeamView"]

OpenTask = tuple[str, str, tuple[float, float], tuple[float, float]]
"""An open task: id, status, pickup, dropoff."""


@dataclass(frozen=True)
class BatteryView:
    """A robot's charge: state of charge in [0, 1], whether it is charging, and the
    minutes it could drive on what is left."""

    soc: float
    charging: bool
    range_min: float


@dataclass(frozen=True)
class RobotView:
    """A robot as a snapshot shows it (``battery`` None without a battery model)."""

    id: str
    x: float
    y: float
    theta: float
    state: str
    online: bool
    task: str | None
    queue: tuple[str, ...]
    stage: str
    battery: BatteryView | None = None
    driver: dict[str, str] | None = None  # who drives a real vehicle
    connection: str | None = None  # a driven vehicle's connection state


@dataclass(frozen=True)
class TeamView:
    """A running team: its task, members in slot order, shape edges, stage, and the
    controller's last inter-distance errors (m) and heading error (rad)."""

    task: str
    robots: tuple[str, ...]
    edges: tuple[tuple[int, int], ...]
    stage: str
    errors: tuple[float, ...] = ()
    heading_error: float | None = None


@dataclass(frozen=True)
class Snapshot:
    """What the runtime looked like after a tick (immutable; replaced each tick)."""

    time: float
    tick: int
    robots: tuple[RobotView, ...]
    teams: tuple[TeamView, ...]
    tasks_by_status: dict[str, int]
    pool: int
    paths: dict[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    open_tasks: tuple[OpenTask, ...] = ()
    sensed_obstacles: frozenset[int] = frozenset()
    allocation: dict[str, Any] = field(default_factory=dict)

    def robot(self, robot_id: str) -> RobotView | None:
        """One robot, or None."""
        return next((r for r in self.robots if r.id == robot_id), None)


class SnapshotBuilder:
    """Builds snapshots of one simulation. The task tallies walk every live record,
    so they are refreshed every ``tally_every`` ticks, not each one."""

    def __init__(self, sim: Simulation, tally_every: int = 10) -> None:
        self.sim = sim
        self.tally_every = tally_every
        self._tally: tuple[int, dict[str, int], tuple[OpenTask, ...]] | None = None
        # each robot's path as last shown: (the array, its length, its tail)
        self._paths: dict[str, tuple[np.ndarray, int, tuple[Any, ...]]] = {}
        self.drivers: dict[str, dict[str, str]] = {
            r.id: r.driver.model_dump() for r in sim.scenario.robots if r.driver
        }
        # a driven robot's connection state (set by whoever drives them)
        self.connection: Callable[[str], str | None] = lambda _: None

    def build(self, tick: int) -> Snapshot:
        """The snapshot after tick number ``tick``."""
        sim = self.sim
        ex = sim.executor
        poses = sim.world.poses.tolist()
        queue = sim.dispatcher.queue
        battery = sim.scenario.robot_model.battery
        drivers = self.drivers
        robots = []
        paths: dict[str, tuple[tuple[float, float], ...]] = {}
        for s, pose in zip(ex.robot_statuses(), poses, strict=True):  # world order
            rid = s.id
            x, y, theta = pose[:3]
            state = s.state.value
            robots.append(
                RobotView(
                    rid,
                    x,
                    y,
                    theta,
                    state,
                    state != "offline",
                    s.task,
                    queue(rid),
                    s.stage,
                    None if battery is None else self._battery(s, battery),
                    drivers.get(rid),
                    self.connection(rid) if rid in drivers else None,
                )
            )
            if s.path is not None:
                paths[rid] = self._path_view(rid, s.path)
        teams = tuple(
            TeamView(
                t.task,
                t.members,
                tuple(t.formation.edges),
                t.stage,
                tuple(float(e) for e in t.report.errors) if t.report else (),
                float(t.report.heading_error) if t.report else None,
            )
            for t in ex.teams()
        )
        if self._tally is None or tick - self._tally[0] >= self.tally_every:
            self._tally = (tick, *self._tasks())
        _, counts, open_view = self._tally
        return Snapshot(
            sim.time,
            tick,
            tuple(robots),
            teams,
            counts,
            len(sim.dispatcher.pool),
            paths,
            open_view,
            frozenset(ex.sensed_obstacles),
            self._allocation(),
        )

    def _path_view(
        self, robot_id: str, path: np.ndarray
    ) -> tuple[tuple[float, float], ...]:
        """A path as plain tuples. Paths are replaced when planned again, and only
        their first point is moved in place (planned traffic), so the rest is
        converted once per path, not every tick."""
        got = self._paths.get(robot_id)
        if got is None or got[0] is not path or got[1] != len(path):
            rest = tuple((float(p[0]), float(p[1])) for p in path[1:])
            got = self._paths[robot_id] = (path, len(path), rest)
        return ((float(path[0, 0]), float(path[0, 1])), *got[2])

    @staticmethod
    def _battery(s: RobotStatus, spec: BatterySpec) -> BatteryView | None:
        if s.soc is None:
            return None
        minutes = (
            s.soc * spec.capacity_wh / spec.moving_w * 60.0 if spec.moving_w else 0.0
        )
        return BatteryView(s.soc, s.charging, minutes)

    def _tasks(self) -> tuple[dict[str, int], tuple[OpenTask, ...]]:
        counts: dict[str, int] = {}
        open_tasks = []
        for rec in self.sim.records.values():
            counts[rec.status] = counts.get(rec.status, 0) + 1
            if rec.status not in FINAL:
                task = self.sim.task(rec.id)
                if task is not None:
                    open_tasks.append(
                        (rec.id, str(rec.status), task.pickup, task.dropoff)
                    )
        return counts, tuple(open_tasks)

    def _allocation(self) -> dict[str, Any]:
        sim = self.sim
        last = sim.decisions[-1] if sim.decisions else None
        if last is None:
            return {}
        return {
            "method": last.method,
            "level": last.level,
            "compute_s": last.compute_s,
            "objective": last.objective.value,
            "objective_s": last.objectives.of(last.objective),
            "reason": last.reason,
        }

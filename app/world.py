"""From a scenario to the values the allocation library takes, checked against the map.

Every point is checked before anything is allocated, so a bad scenario fails with the
task or robot and the reason, never half way through a run.
"""

from __future__ import annotations

from dataclasses import dataclass

from allocation import InfeasibleTask, Problem, Robot, Task
from sim import MapError, Scenario, TaskSpec, TravelTimes, Warehouse

__all__ = ["NOMINAL_SPEED_FACTOR", "World", "build_world", "task_of"]

NOMINAL_SPEED_FACTOR = 0.8
"""Planned cruising speed as a share of the robot's top speed (headroom for turns)."""


@dataclass(frozen=True, eq=False)
class World:
    """A scenario's map, its travel-time oracle, and its fleet and tasks as values."""

    scenario: Scenario
    warehouse: Warehouse
    oracle: TravelTimes
    robots: tuple[Robot, ...]
    tasks: tuple[Task, ...]
    components: frozenset[int] = frozenset()
    """Free regions of the map some robot stands in (what a pickup must lie in)."""

    def problem(self) -> Problem:
        """The static allocation problem of every task in the scenario."""
        return Problem.build(self.robots, self.tasks, self.oracle)


def build_world(scenario: Scenario) -> World:
    """Grid, oracle and values of ``scenario``; :class:`MapError` or
    :class:`InfeasibleTask` name the first robot or task that cannot be served."""
    model = scenario.robot_model
    warehouse = Warehouse.from_spec(scenario.map, model.radius)
    oracle = TravelTimes(warehouse, model.max_speed * NOMINAL_SPEED_FACTOR)
    cells = [
        warehouse.cell_of((r.pose[0], r.pose[1]), f"robot {r.id} pose")
        for r in scenario.robots
    ]
    components = frozenset(int(warehouse.component[c]) for c in cells)
    for loc in scenario.locations:
        what = f"location {loc.name!r} ({loc.kind})"
        cell = warehouse.cell_of(loc.point, what)
        if int(warehouse.component[cell]) not in components:
            raise MapError(loc.point, "cannot be reached by any robot", what)
    robots = tuple(
        Robot(r.id, (r.pose[0], r.pose[1]), teams=r.driver is None)
        for r in scenario.robots
    )
    world = World(scenario, warehouse, oracle, robots, (), components)
    tasks = tuple(task_of(world, spec) for spec in scenario.tasks)
    return World(scenario, warehouse, oracle, robots, tasks, components)


def task_of(world: World, spec: TaskSpec, what: str | None = None) -> Task:
    """``spec`` as the allocator takes it, once its points are free and reachable
    and the fleet is big enough; :class:`MapError` or :class:`InfeasibleTask`
    otherwise. Reads the map only, so any thread may call it."""
    warehouse = world.warehouse
    name = what or f"task {spec.id}"
    components = world.components
    pick = warehouse.cell_of(spec.pickup, f"{name} pickup")
    drop = warehouse.cell_of(spec.dropoff, f"{name} dropoff")
    if int(warehouse.component[pick]) not in components:
        raise MapError(spec.pickup, "cannot be reached by any robot", f"{name} pickup")
    if not warehouse.reachable(pick, drop):
        raise MapError(
            spec.dropoff,
            "cannot be reached from the task's pickup",
            f"{name} dropoff",
        )
    if spec.robots_required > len(world.robots):
        raise InfeasibleTask(
            spec.id,
            f"needs {spec.robots_required} robots but the fleet has "
            f"{len(world.robots)}",
        )
    if spec.robots_required > 1:
        joiners = sum(1 for r in world.robots if r.teams)
        if spec.robots_required > joiners:
            raise InfeasibleTask(
                spec.id,
                f"needs {spec.robots_required} robots in a team but only "
                f"{joiners} can join one (VDA 5050 vehicles work alone)",
            )
    return Task(
        spec.id,
        spec.pickup,
        spec.dropoff,
        spec.robots_required,
        spec.priority,
        spec.release_time,
        spec.deadline,
    )

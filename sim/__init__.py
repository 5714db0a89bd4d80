"""The simulated warehouse: scenario files, map grid, shortest paths, travel times."""

from sim.errors import MapError, ScenarioError, SimError
from sim.generate import generate_scenario
from sim.planning import TravelTimes, grid_graph
from sim.scenario import (
    BoxObstacle,
    CircleObstacle,
    Event,
    Formation,
    MapSpec,
    RobotModel,
    RobotSpec,
    Scenario,
    TaskSpec,
    load_scenario,
    parse_scenario,
)
from sim.warehouse import Warehouse

__all__ = [
    "BoxObstacle",
    "CircleObstacle",
    "Event",
    "Formation",
    "MapError",
    "MapSpec",
    "RobotModel",
    "RobotSpec",
    "Scenario",
    "ScenarioError",
    "SimError",
    "TaskSpec",
    "TravelTimes",
    "Warehouse",
    "generate_scenario",
    "grid_graph",
    "load_scenario",
    "parse_scenario",
]

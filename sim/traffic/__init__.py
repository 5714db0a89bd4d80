"""Traffic that plans ahead: the floor as a graph, a shared reservation table in space
and time, windowed prioritized space-time A* (teams as agents with a footprint), and
the dependency graph that keeps the planned order of passage at every shared cell.

Pure of the executor: it is given cells, goals and footprints, and returns reserved
paths and permissions to move.
"""

from sim.traffic.dependency import DependencyGraph, Move
from sim.traffic.graph import FloorGraph, Footprint
from sim.traffic.guidance import Guidance
from sim.traffic.layout import LayoutReport, check_layout
from sim.traffic.pibt import PibtAgent, pibt_step, rollout
from sim.traffic.planner import Agent, PlanParams, plan_fleet, plan_path
from sim.traffic.reservations import (
    NO_HOLD,
    Conflict,
    Hold,
    ReservationConflict,
    ReservationTable,
    find_conflicts,
    footprints,
)

__all__ = [
    "NO_HOLD",
    "Agent",
    "Conflict",
    "DependencyGraph",
    "FloorGraph",
    "Footprint",
    "Guidance",
    "Hold",
    "LayoutReport",
    "Move",
    "PibtAgent",
    "PlanParams",
    "ReservationConflict",
    "ReservationTable",
    "check_layout",
    "find_conflicts",
    "footprints",
    "pibt_step",
    "plan_fleet",
    "plan_path",
    "rollout",
]

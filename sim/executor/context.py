"""What every behaviour is handed: the run state, the parameters, the sensed map with
its planners, and the event log. Behaviours never see the executor itself."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

from sim.drive import DriveParams
from sim.executor.events import EventLog
from sim.executor.params import ExecutorParams
from sim.executor.parking_state import Parking
from sim.executor.sensed import SensedMap
from sim.executor.state import Fleet
from sim.executor.traffic_state import TrafficState

__all__ = ["Context"]


@dataclass(frozen=True, eq=False)
class Context:
    """The executor's parts, as its behaviour modules take them."""

    fleet: Fleet
    params: ExecutorParams
    maps: SensedMap
    log: EventLog
    traffic: TrafficState | None = None
    parking: Parking | None = None

    @cached_property
    def planned_drive(self) -> DriveParams:
        """How a robot drives a planned path: the plan keeps robots a cell apart, so
        it needs less room round others and no keep-right swerve; its body keeps
        ``traffic_body_gap_m`` from theirs while it backs or turns in its cell."""
        p = self.params
        return replace(
            p.drive,
            robot_safety=p.traffic_robot_safety,
            keep_right=0.0,
            body_safety=2 * self.fleet.world.radius + p.traffic_body_gap_m,
        )

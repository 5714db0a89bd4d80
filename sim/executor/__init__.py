"""The executor: turns assigned jobs into robot motion, tick by tick.

A single robot drives to the pickup, then to the dropoff, along a planned path
(:mod:`sim.executor.single`). A team's members drive to slots around the load
(assigned by least total distance), wait for each other, form the shape (S1), carry
it along the team's path to the dropoff and its heading (S2, falling back to S1 on a
jump in error), set it down and are released (:mod:`sim.executor.team`, thesis Table
2.2, :class:`control.FormationController`).

Around that: what robots sense is drawn into the planners' grids and paths that now
cross it are replanned, carrying teams give way in turn (:mod:`~.traffic`); idle
robots in someone's way move aside (:mod:`~.aside`); robots that stop making
progress against each other are a deadlock, resolved by the one that yields
replanning around the other or backing off (:mod:`~.recovery`). Robots going offline
hand their work back.

The executor knows nothing of allocation: it is given jobs and reports events.
Each behaviour module is handed a :class:`~.context.Context` (run state, params,
sensed map, event log) and none imports :mod:`~.core` back.
"""

from sim.executor.core import Executor, RobotStatus, TeamStatus, warm_kernels
from sim.executor.events import ExecEvent
from sim.executor.params import ExecutorParams
from sim.executor.state import FormationRecord, Job, Phase, RobotState

__all__ = [
    "ExecEvent",
    "Executor",
    "ExecutorParams",
    "FormationRecord",
    "Job",
    "Phase",
    "RobotState",
    "RobotStatus",
    "TeamStatus",
    "warm_kernels",
]

"""Formation control of robot teams (thesis §2.2-2.3): kinematics, graphs, tasks,
the hierarchical QP on OSQP, the S1/S2 controller, and the consensus baseline.

A pure library on numpy, scipy.sparse and osqp.
"""

from control.consensus import ConsensusController, ConsensusParams
from control.errors import ControlError, InvalidShape, SolverFailure
from control.formation import (
    ControllerParams,
    FormationController,
    Stage,
    TickReport,
    nominal_carry_s,
)
from control.graphs import (
    Formation,
    complete_graph,
    minimally_rigid_graph,
    regular_polygon,
    rigidity_matrix,
    rigidity_rank,
)
from control.hqp import HQPResult, HQPSolver, Level, LevelResult
from control.kinematics import (
    DiffDrive,
    b_matrix,
    commands_for_point_velocities,
    integrate,
    jx,
    offset_points,
    saturate,
    wheel_speeds,
)
from control.limits import (
    Inequality,
    MemberSeparation,
    ObstacleLimit,
    SeparationLimit,
    TeamObstacleLimit,
    WheelSpeedLimit,
)
from control.progress import ProgressWindow
from control.tasks import Equality, FormationTask, NavigationTask, TeamState, wrap_angle

__all__ = [
    "ConsensusController",
    "ConsensusParams",
    "ControlError",
    "ControllerParams",
    "DiffDrive",
    "Equality",
    "Formation",
    "FormationController",
    "FormationTask",
    "HQPResult",
    "HQPSolver",
    "Inequality",
    "InvalidShape",
    "Level",
    "LevelResult",
    "MemberSeparation",
    "NavigationTask",
    "ObstacleLimit",
    "ProgressWindow",
    "SeparationLimit",
    "SolverFailure",
    "Stage",
    "TeamObstacleLimit",
    "TeamState",
    "TickReport",
    "WheelSpeedLimit",
    "b_matrix",
    "commands_for_point_velocities",
    "complete_graph",
    "integrate",
    "jx",
    "minimally_rigid_graph",
    "nominal_carry_s",
    "offset_points",
    "regular_polygon",
    "rigidity_matrix",
    "rigidity_rank",
    "saturate",
    "wheel_speeds",
    "wrap_angle",
]

"""Task allocation for a robot fleet (thesis ch. 3): CNP, Tabu search, two levels.

A pure library: it is handed a travel-time oracle and never sees a map or a clock.
"""

from allocation.bound import assignment_bound, earliest_starts, lower_bound
from allocation.contract_net import Award, CNPResult, announcement_order, contract_net
from allocation.cost import CostMatrix, Problem
from allocation.dispatcher import (
    AllocationResult,
    Decision,
    Dispatcher,
    DispatcherParams,
    Method,
    Quote,
    allocate,
)
from allocation.errors import AllocationError, InfeasibleTask, InvalidInput, InvalidPlan
from allocation.oracle import EuclideanOracle, TravelTimeOracle
from allocation.problem import Objective, Objectives, Plan, Robot, Task, priority_weight
from allocation.schedule import Schedule, evaluate, queues_of
from allocation.stop import (
    FirstOf,
    MaxIterations,
    MaxRuntime,
    NetGain,
    NoImprovement,
    OutOfReach,
    SearchState,
    SmallGain,
    StoppingCriterion,
)
from allocation.tabu_search import (
    SearchResult,
    TabuParams,
    default_stop,
    local_search,
    tabu_search,
)

__all__ = [
    "AllocationError",
    "AllocationResult",
    "Award",
    "CNPResult",
    "CostMatrix",
    "Decision",
    "Dispatcher",
    "DispatcherParams",
    "EuclideanOracle",
    "FirstOf",
    "InfeasibleTask",
    "InvalidInput",
    "InvalidPlan",
    "MaxIterations",
    "MaxRuntime",
    "Method",
    "NetGain",
    "NoImprovement",
    "Objective",
    "Objectives",
    "OutOfReach",
    "Plan",
    "Problem",
    "Quote",
    "Robot",
    "Schedule",
    "SearchResult",
    "SearchState",
    "SmallGain",
    "StoppingCriterion",
    "TabuParams",
    "Task",
    "TravelTimeOracle",
    "allocate",
    "announcement_order",
    "assignment_bound",
    "contract_net",
    "default_stop",
    "earliest_starts",
    "evaluate",
    "local_search",
    "lower_bound",
    "priority_weight",
    "queues_of",
    "tabu_search",
]

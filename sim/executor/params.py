"""Every tuning number of the executor, named, with its unit, validated once."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from control import ControllerParams
from sim.drive import DriveParams
from sim.errors import SimError

__all__ = ["TRAFFIC_MODES", "ExecutorParams", "noise_aware"]

TRAFFIC_MODES = ("reactive", "planned", "pibt")
"""The traffic policies: the reactive rules alone, windowed space-time A*, and
guided lifelong PIBT."""


@dataclass(frozen=True)
class ExecutorParams:
    """Tolerances (m, s, rad) and the behaviours' own parameters.

    Distances are metres, times simulated seconds. Grouped by the behaviour that
    reads them: routing, single robots, teams, right of way, idle robots moved aside,
    and recovery (stuck robots, deadlocks, give-ups).
    """

    drive: DriveParams = field(default_factory=DriveParams)
    controller: ControllerParams = field(
        default_factory=lambda: ControllerParams(separation_safety=1.45)
    )
    # planning and sensing
    plan_margin_m: float = 0.3
    sensing_range_m: float = 3.0
    route_clearance_m: float = 0.1  # beyond robot_safety, round robots to avoid
    zone_margin_m: float = 0.5  # beyond a team's footprint, floor it reserves
    # single robots
    arrive_m: float = 0.1
    near_goal_m: float = 1.6
    task_timeout_s: float = 1800.0
    # teams
    slot_m: float = 0.1
    slot_rotations: int = 24  # headings tried for the slots about a load
    relabel_rotations: int = 36  # headings tried matching members to vertices
    boxed_in_reach: float = 2.0  # a stuck member within this many reaches joins S1
    boxed_in_m: float = 0.5
    team_lookahead_m: float = 1.5
    team_stall_m: float = 0.02  # a carry that gains less over the window is still
    team_replan_s: float = 10.0  # least time between replans of a still team
    drop_m: float = 0.01
    drop_heading_rad: float = 0.004
    settle_m: float = 0.3
    make_way_after_s: float = 2.0  # another robot inside a forming shape this long
    make_way_m: float = 1.5  # beyond its reach, where the members step back to
    make_way_tries: int = 3
    # right of way between carrying teams
    meet_gap_m: float = 2.0  # beyond both reaches: the teams are meeting
    give_way_s: float = 15.0  # how long the one giving way holds
    turn_again_s: float = 30.0  # meeting again this soon after: the other gives way
    # idle robots moved aside
    aside_check_s: float = 1.0
    aside_rings_m: tuple[float, ...] = (2.0, 3.0, 4.0, 5.5, 7.0, 9.0)
    aside_ring_points: int = 16
    aside_spacing_m: float = 1.8  # from other robots and others' aside goals
    aside_arrive_m: float = 0.3
    park_after_s: float = 10.0  # idle this long, a robot goes to a parking place
    path_clearance_m: float = 0.3  # beyond robot_safety, what a path in use needs
    # recovery
    stuck_window_s: float = 4.0
    stuck_progress_m: float = 0.15
    blocker_m: float = 0.6  # beyond robot_safety, a robot this close is in the way
    backoff_s: float = 2.0
    backoff_m: float = 1.5
    give_up_s: float = 120.0
    localisation_gain: float = 0.25
    # planned traffic ("reactive": the rules above alone, as round one had it)
    traffic: str = "reactive"
    traffic_cell_m: float = 0.0  # 0: two robot radii and a quarter metre
    traffic_horizon: int = 8  # steps (cells) of each window
    traffic_replan_s: float = 3.0  # the window rolls this often
    traffic_min_replan_s: float = 1.0  # least time between plans when a goal changes
    traffic_hold_m: float = 1.2  # cells this close to a body are its own
    traffic_team_hold_m: float = 1.2  # the same about a carrying team's members
    traffic_reach: float = 0.4  # of a cell: this close to the next, the move is made
    traffic_gate_m: float = 1.0  # someone this close to a cell's centre: do not enter
    traffic_robot_safety: float = 1.05  # robot_safety when driving a planned path
    traffic_body_gap_m: float = 0.05  # kept between two bodies on a planned path
    traffic_max_expansions: int = 1500  # per agent and window
    # guided PIBT ("pibt")
    # a move against its soft one-way lane (1: no lanes). 1 by default: lanes at 3
    # made every bench case slower (quick-20 555 s against 457 s, dense-80 left
    # tasks undone) and a robot alone 19% late on its estimate
    traffic_lane_cost: float = 1.0
    traffic_turn_cost: float = 0.25  # a quarter turn, in steps (under 0.45)
    traffic_low_moves: int = 2  # an agent with fewer moves left asks for a plan
    traffic_team_horizon: int = 12  # steps of a carrying team's window under PIBT
    # a carrying team this few steps from its drop plans before the others: it is
    # about to set down and leave, and one in its way would wait on it for good
    traffic_team_near_steps: int = 3
    # watchdog (planned and pibt): a robot with work that may move but has not
    # moved traffic_progress_m in traffic_watchdog_s (held by the plan: four times
    # that) drives on its own, the plan steering round it, for traffic_rescue_s
    traffic_watchdog_s: float = 30.0
    traffic_progress_m: float = 0.5
    traffic_rescue_s: float = 15.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("drive", "controller"):
                continue
            if f.name == "traffic":
                if value not in TRAFFIC_MODES:
                    raise SimError(
                        f"executor params: traffic must be one of "
                        f"{', '.join(TRAFFIC_MODES)}, got {value!r}"
                    )
                continue
            if f.name == "traffic_cell_m" and value == 0:
                continue
            if f.name == "aside_rings_m":
                if not value or not all(math.isfinite(v) and v > 0 for v in value):
                    raise SimError(
                        f"executor params: aside_rings_m must be positive radii, "
                        f"got {value!r}"
                    )
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise SimError(f"executor params: {f.name} must be a number")
            if not (math.isfinite(value) and value > 0):
                raise SimError(
                    f"executor params: {f.name} must be finite and > 0, got {value!r}"
                )
        if self.localisation_gain > 1:
            raise SimError("executor params: localisation_gain must lie in (0, 1]")


def noise_aware(params: ExecutorParams, sigma: float) -> ExecutorParams:
    """Thresholds above what localisation noise alone makes the errors read: S1 would
    never see 0.5 mm with centimetre noise, and S2 would keep falling back to S1."""
    c = params.controller
    controller = replace(
        c,
        converge_m=max(c.converge_m, 1.5 * sigma),
        jump_m=max(c.jump_m, 5.0 * sigma),
        goal_tolerance_m=max(c.goal_tolerance_m, 2.0 * sigma),
    )
    return replace(
        params,
        controller=controller,
        drop_m=max(params.drop_m, sigma),
        drop_heading_rad=max(params.drop_heading_rad, sigma),
    )

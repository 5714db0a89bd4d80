"""A run's metrics from its records, decisions and executor: the keys of
scenario-format.md that take more than a line to work out."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from allocation import Decision
from app.records import TaskRecord, TaskStatus
from sim.executor import Executor

__all__ = ["allocation", "controller", "deadlines", "estimates", "traffic"]


def allocation(decisions: Sequence[Decision]) -> dict[str, Any]:
    """The method used most by batches (else by any decision), the compute spent."""
    methods = Counter(d.method for d in decisions)
    level2 = [d.method for d in decisions if d.level == 2]
    return {
        "method": (Counter(level2) or methods).most_common(1)[0][0]
        if decisions
        else None,
        "compute_s": round(sum(d.compute_s for d in decisions), 4),
        "decisions": len(decisions),
        "methods": dict(methods),
    }


def controller(tick_s: Sequence[float]) -> dict[str, Any]:
    """How many control ticks ran, their median and 99th percentile (ms)."""
    ticks = np.array(tick_s) * 1e3
    return {
        "ticks": len(ticks),
        "tick_median_ms": round(float(np.median(ticks)), 3) if len(ticks) else None,
        "tick_p99_ms": round(float(np.percentile(ticks, 99)), 3)
        if len(ticks)
        else None,
    }


def deadlines(records: Sequence[TaskRecord]) -> dict[str, Any]:
    """scenario-format.md's ``deadlines`` key, when some task has one; ``warned``
    counts the late tasks that raised ``at_risk`` first, ``warning_lead_s`` how
    long before their deadline it came (the smallest, the median)."""
    due = [r for r in records if r.deadline is not None]
    if not due:
        return {}
    ended = [r for r in due if r.status is TaskStatus.COMPLETED]
    late = [r for r in ended if (r.lateness_s or 0.0) > 0]
    leads = [
        r.deadline - r.at_risk_first
        for r in late
        if r.at_risk_first is not None and r.deadline is not None
    ]
    return {
        "deadlines": {
            "tasks": len(due),
            "on_time": len(ended) - len(late),
            "late": len(late),
            "max_lateness_s": round(max((r.lateness_s or 0.0) for r in late), 1)
            if late
            else 0.0,
            "warned": len(leads),
            "warning_lead_s": {
                "min": round(min(leads), 1),
                "median": round(float(np.median(leads)), 1),
            }
            if leads
            else None,
        }
    }


def traffic(
    ex: Executor, completed: Sequence[TaskRecord], idle_with_work_s: float
) -> dict[str, Any]:
    """The traffic mode's waits and replans, and the robot-seconds lost beside the
    free-flow plan, by cause."""
    # the oracle's own seconds: estimates carry the learned pace, which already
    # holds the slowness this figure is to show
    planned = sum(
        (r.free_flow_s or 0.0) * len(r.robots) for r in completed if r.actual_s
    )
    return {
        "mode": ex.params.traffic,
        "waiting_s": round(ex.waiting_s, 1),
        "planned_travel_s": round(planned, 1),
        "replans": ex.replans,
        "rescues": ex.fleet.counts.rescues,  # stalled robots the watchdog sent alone
        "pibt_step_ms": None if ex.pibt_step_ms is None else round(ex.pibt_step_ms, 3),
        # where robot-seconds went that the free-flow plan does not spend
        "lost_robot_s": {
            "travel_slower_than_planned": round(max(0.0, ex.driving_s - planned), 1),
            "waiting_in_traffic": round(ex.waiting_s, 1),
            "team_members_waiting": round(ex.team_wait_s, 1),
            "idle_while_work_waits": round(idle_with_work_s, 1),
        },
    }


def estimates(completed: Sequence[TaskRecord]) -> dict[str, Any]:
    """How far completed tasks' durations were from their estimates (relative)."""
    errors = [
        (r.actual_s - r.estimated_s) / r.estimated_s
        for r in completed
        if r.actual_s is not None and r.estimated_s
    ]
    if not errors:
        return {
            "tasks": 0,
            "mean_relative_error": None,
            "mean_abs_relative_error": None,
            "worst_relative_error": None,
        }
    return {
        "tasks": len(errors),
        "mean_relative_error": round(float(np.mean(errors)), 4),
        "mean_abs_relative_error": round(float(np.mean(np.abs(errors))), 4),
        "worst_relative_error": round(float(max(errors, key=abs)), 4),
    }

"""``/v1/fleet``: the fleet at a glance."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import func, select

from app.api.deps import Reader, RuntimeDep, SessionsDep
from app.db import TaskRow
from app.runtime import Runtime
from app.schemas import FleetOut

__all__ = ["count_states", "router"]

router = APIRouter(tags=["robots"])


def count_states(runtime: Runtime) -> dict[str, int]:
    """Robots by state, from the latest snapshot."""
    counts: dict[str, int] = {}
    for r in runtime.snapshot.robots:
        counts[r.state] = counts.get(r.state, 0) + 1
    return counts


@router.get("/v1/fleet", response_model=FleetOut)
def fleet(
    request: Request, _: Reader, runtime: RuntimeDep, sessions: SessionsDep
) -> FleetOut:
    """Robots by state, tasks by status, queue depth, the last allocation, and
    how old this view is (a standby serves the leader's stored snapshot)."""
    snap = runtime.snapshot
    with sessions() as s:
        counts = dict(
            s.execute(
                select(TaskRow.status, func.count()).group_by(TaskRow.status)
            ).all()
        )
    return FleetOut(
        sim_time_s=snap.time,
        robots_by_state=count_states(runtime),
        tasks_by_status={k: int(v) for k, v in counts.items()},
        queue_depth=snap.pool,
        teams=len(snap.teams),
        allocation=snap.allocation,
        snapshot_age_s=round(request.app.state.node.snapshot_age_s(), 3),
    )

"""How running tasks end: done or failed (maybe to be retried from where the load now
lies), or handed back with the load set down."""

from __future__ import annotations

from sim.executor.context import Context
from sim.executor.events import ExecEvent
from sim.executor.state import Phase, Point, TaskRun

__all__ = ["finish", "load_at", "release"]


def finish(
    ctx: Context, t: TaskRun, kind: str, detail: str, retry: bool = False
) -> ExecEvent:
    """End ``t`` as ``kind`` (``completed`` or ``failed``) and free its robots; a
    retry starts from where the load is now."""
    where = load_at(ctx, t)
    if kind == "completed":
        # a robot blocked on its way that got there after all is not blocked now
        for m in t.members:
            r = ctx.fleet.robots[m]
            if r.deadlock_open:
                r.deadlock_open = False
                ctx.fleet.counts.deadlocks_resolved += 1
    _free_members(ctx, t)
    ev = ctx.log.task(kind, t, detail)
    if retry:
        ev = ctx.log.amend_last(retry=True, pickup=where[0], pickup_heading=where[1])
    return ev


def release(ctx: Context, t: TaskRun, reason: str) -> ExecEvent:
    """Hand a task back; a lifted load is set down where the team stands."""
    pickup, heading = load_at(ctx, t)
    if len(t.members) == 1:
        pickup, heading = t.job.pickup, t.job.pickup_heading
    _free_members(ctx, t)
    fleet = ctx.fleet
    return ctx.log.add(
        ExecEvent(
            fleet.time,
            "released",
            t.job.task,
            fleet.ids(t.members),
            reason,
            pickup,
            heading,
        )
    )


def load_at(ctx: Context, t: TaskRun) -> tuple[Point, float | None]:
    """Where a task's load lies: at its pickup until lifted, then with its robots
    (a team's centre, a single robot's own position)."""
    fleet = ctx.fleet
    if t.team is None and t.phase is Phase.CARRYING:
        p = fleet.estimate[t.members[0]]
        return (float(p[0]), float(p[1])), None
    if t.lifted:
        assert t.team is not None
        c = fleet.points_of(t.members).mean(axis=0)
        return (float(c[0]), float(c[1])), t.team.load_heading
    return t.job.pickup, t.job.pickup_heading


def _free_members(ctx: Context, t: TaskRun) -> None:
    del ctx.fleet.tasks[t.job.task]
    for m in t.members:
        r = ctx.fleet.robots[m]
        r.task = None
        r.clear_motion()

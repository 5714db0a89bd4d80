"""The runtime's persistence: what a tick changed, as typed records, written after it
in short transactions (Core statements, one ``executemany`` per shape of row).

Records are added in groups, one group a change (a task's new status, its event, the
webhook deliveries it causes): a group is never split across transactions, so a
crash loses either all of a change or none of it.
"""

from __future__ import annotations

from collections.abc import Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.engine import Connection, Engine

from allocation import Decision
from app.db import DecisionRow, EventRow, RobotRow, TaskRow, now_utc, table
from app.lease import Fence, fenced_begin
from app.metrics import ServiceMetrics
from app.simulation import FINAL, TaskRecord, TaskStatus
from app.webhooks import Subscriptions, WebhookEvent, write_deliveries

__all__ = ["EventRecord", "Outbox", "RobotPoses", "TaskChange", "TaskForgotten"]

_SLICE = 64  # records per write transaction: a batch's hundreds of rows would
# otherwise hold SQLite's single write lock while requests queue behind it


@dataclass(frozen=True)
class EventRecord:
    """One row of the event log."""

    kind: str
    task_id: str | None
    robot_id: str | None
    data: dict[str, Any]
    sim_time: float
    webhook: WebhookEvent | None = None


@dataclass(frozen=True)
class TaskChange:
    """A task row's new status, the change that caused it (``kind``: a status, or
    None), and the other columns it changed."""

    id: str
    status: TaskStatus
    kind: str | None = None
    columns: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of_record(cls, rec: TaskRecord, kind: str) -> TaskChange:
        """What a simulation record's change writes (its load too, where known)."""
        columns: dict[str, Any] = {
            "phase": rec.phase,
            "robots": list(rec.robots),
            "reason": rec.reason,
            "attempts": rec.attempts,
            "estimated_s": rec.estimated_s,
            "at_risk": rec.at_risk_since is not None and rec.status not in FINAL,
        }
        if rec.lateness_s is not None:
            columns["lateness_s"] = rec.lateness_s
        if rec.status in FINAL and rec.actual_s is not None:
            columns["actual_s"] = rec.actual_s
        return cls(rec.id, rec.status, kind, columns)

    def with_load(self, load: tuple[float, float]) -> TaskChange:
        """The same change, and where the task's load now lies."""
        return TaskChange(
            self.id,
            self.status,
            self.kind,
            {**self.columns, "load_x": load[0], "load_y": load[1]},
        )

    def values(self, at: datetime) -> dict[str, Any]:
        """The row's new column values, the status's timestamps set to ``at``."""
        values: dict[str, Any] = {"status": self.status, **self.columns}
        if self.status is TaskStatus.ASSIGNED:
            values["assigned_at"] = at
        if (
            self.status is TaskStatus.IN_PROGRESS
            and self.kind == TaskStatus.IN_PROGRESS
        ):
            values["started_at"] = at
        if self.status in FINAL:
            values["finished_at"] = at
            values["phase"] = None
        return values


@dataclass(frozen=True)
class RobotPoses:
    """Every robot's pose and state (the newest of these is enough)."""

    rows: tuple[dict[str, Any], ...]


@dataclass(frozen=True)
class TaskForgotten:
    """A task ended: once written, the simulation may drop its record."""

    task_id: str


Record = EventRecord | TaskChange | RobotPoses | TaskForgotten


class Outbox:
    """Records waiting to be written, and the writing of them."""

    def __init__(
        self,
        engine: Engine,
        lock: AbstractContextManager[Any],
        metrics: ServiceMetrics | None = None,
        subscriptions: Subscriptions | None = None,
        fence: Fence | None = None,
    ) -> None:
        self.engine = engine
        self.lock = lock
        self.metrics = metrics
        self.subscriptions = subscriptions
        self.fence = fence if fence is not None else Fence()
        self._groups: list[tuple[Record, ...]] = []

    def begin(self) -> AbstractContextManager[Connection]:
        """A write transaction of the runtime's: the writers' lock, then the fence
        (:class:`~app.lease.Fenced` once another instance leads)."""
        return fenced_begin(self.engine, self.lock, self.fence)

    def discard(self) -> None:
        """Drop what is queued (this instance no longer writes for the floor)."""
        self._groups = []

    def add(self, *records: Record) -> None:
        """Queue ``records``, one change, for the next :meth:`flush`."""
        self._groups.append(records)

    def flush(self, decisions: Iterable[Decision]) -> list[str]:
        """Write what is queued and the allocation ``decisions``; the ids of tasks
        whose end is now stored."""
        decision_list = list(decisions)
        if not self._groups and not decision_list:
            return []
        groups, self._groups = self._groups, []
        at = now_utc()
        decision_rows: list[dict[str, Any]] = []
        for d in decision_list:
            if self.metrics is not None:
                self.metrics.allocation_latency.labels(level=str(d.level)).observe(
                    d.compute_s
                )
            decision_rows.extend(_decision_rows(d, at))
        for k in range(0, len(decision_rows), _SLICE):
            with self.begin() as conn:
                conn.execute(insert(table(DecisionRow)), decision_rows[k : k + _SLICE])
        forgotten: list[str] = []
        robots: tuple[dict[str, Any], ...] | None = None
        chunk: list[Record] = []
        for group in groups:
            if len(chunk) + len(group) > _SLICE and chunk:
                self._write(chunk, at)
                chunk = []
            chunk.extend(group)
        if chunk:
            self._write(chunk, at)
        for group in groups:
            for rec in group:
                if isinstance(rec, RobotPoses):
                    robots = rec.rows  # the newest poses are enough
                elif isinstance(rec, TaskForgotten):
                    forgotten.append(rec.task_id)
        if robots is not None:
            with self.begin() as conn:
                _upsert_robots(conn, list(robots), at)
        return forgotten

    def _write(self, records: list[Record], at: datetime) -> None:
        """One transaction: the events, task updates and webhook deliveries of
        whole changes."""
        events: list[dict[str, Any]] = []
        hooks: list[WebhookEvent] = []
        by_columns: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        for rec in records:
            if isinstance(rec, EventRecord):
                events.append(
                    {
                        "at": at,
                        "kind": rec.kind,
                        "task_id": rec.task_id,
                        "robot_id": rec.robot_id,
                        "data": rec.data,
                        "sim_time": rec.sim_time,
                    }
                )
                if rec.webhook is not None:
                    hooks.append(rec.webhook)
            elif isinstance(rec, TaskChange):
                u = {"_id": rec.id, **rec.values(at)}
                by_columns.setdefault(tuple(sorted(u)), []).append(u)
        if not (events or by_columns):
            return
        tasks = table(TaskRow)
        with self.begin() as conn:
            if events:
                conn.execute(insert(table(EventRow)), events)
            for cols, rows in by_columns.items():
                conn.execute(
                    update(tasks)
                    .where(tasks.c.id == bindparam("_id"))
                    .values({c: bindparam(c) for c in cols if c != "_id"}),
                    rows,
                )
            write_deliveries(conn, self.subscriptions, hooks, at)


def _upsert_robots(conn: Connection, rows: list[dict[str, Any]], at: Any) -> None:
    robots = table(RobotRow)
    known = set(conn.execute(select(robots.c.id)).scalars().all())
    fresh = [{**r, "updated_at": at} for r in rows if r["id"] not in known]
    old = [
        {
            **{k: v for k, v in r.items() if k != "id"},
            "_id": r["id"],
            "updated_at": at,
        }
        for r in rows
        if r["id"] in known
    ]
    if fresh:
        conn.execute(insert(robots), fresh)
    if old:
        cols = [c for c in old[0] if c != "_id"]
        conn.execute(
            update(robots)
            .where(robots.c.id == bindparam("_id"))
            .values({c: bindparam(c) for c in cols}),
            old,
        )


def _decision_rows(d: Decision, at: Any) -> list[dict[str, Any]]:
    awards = {a.task_id: a for a in d.awards}
    out = []
    for tid, robots in d.assignments.items():
        a = awards.get(tid)
        data: dict[str, Any] = {
            "time_s": d.time,
            "compute_s": d.compute_s,
            "objective": d.objective.value,
            "objectives": d.objectives.as_dict(),
            "cnp_objectives": d.cnp_objectives.as_dict(),
            "batch_size": len(d.assignments),
        }
        if a is not None:
            data["bid"] = {
                "robots": list(a.robots),
                "cost_s": a.cost,
                "start_s": a.start_s,
                "finish_s": a.finish_s,
                "runner_up": (
                    {"robot": a.runner_up[0], "cost_s": a.runner_up[1]}
                    if a.runner_up is not None
                    else None
                ),
            }
        out.append(
            {
                "task_id": tid,
                "at": at,
                "level": d.level,
                "method": d.method,
                "robots": list(robots),
                "reason": d.reason,
                "data": data,
            }
        )
    return out

"""What a caller can ask of the service, whoever the caller is: the HTTP API and the
dashboard's form both submit tasks and take robots in and out of service here, so both
get the same validation, the same stored rows and the same errors.

Errors are the service's own (:mod:`app.errors`: a list of ``{loc, msg, type}`` for
bad input); the API maps them to HTTP statuses, the dashboard shows them as text.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from types import SimpleNamespace
from typing import Any

from pydantic import ValidationError
from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError

from allocation import InfeasibleTask, InvalidInput
from app.db import (
    CommandRow,
    EventRow,
    IdempotencyRow,
    TaskLabelRow,
    TaskRow,
    now_utc,
    session_factory,
    table,
)
from app.errors import (
    Conflict,
    InvalidField,
    NotFound,
    Overloaded,
    ServiceError,
    invalid_field,
)
from app.group_commit import GroupCommit
from app.ha import add_command
from app.lease import NotLeader
from app.metrics import ServiceMetrics
from app.runtime import RobotView, Runtime
from app.runtime.loop import sim_deadline
from app.schemas import LocationRef, Point, PointOut, TaskIn, TaskOut, clean_loc
from app.simulation import FINAL, Simulation, TaskStatus
from app.webhooks import Subscriptions, WebhookEvent, write_deliveries
from sim import MapError, Scenario, SimError, TaskSpec

__all__ = ["Admission", "TaskService", "describe_error", "spec_of", "task_out"]

log = logging.getLogger("dispatcher.service")

# Core statements, compiled once: the ORM's per-call work is most of a POST's cost
_INSERT_TASK = insert(table(TaskRow)).returning(table(TaskRow).c.seq)
_INSERT_TASKS = insert(table(TaskRow))  # several at once, none with labels
_INSERT_LABEL = insert(table(TaskLabelRow))
_INSERT_IDEMPOTENCY = insert(table(IdempotencyRow))
_INSERT_EVENT = insert(table(EventRow))

Loc = tuple[str | int, ...]
"""Where in the request body a field is (``("body", "tasks", 3)`` in a batch)."""


def task_out(row: TaskRow | SimpleNamespace) -> TaskOut:
    """The API's view of a stored task (a row, or the values just inserted)."""
    return TaskOut(
        id=row.id,
        status=row.status,  # type: ignore[arg-type]
        phase=row.phase,  # type: ignore[arg-type]
        pickup=PointOut(x=row.pickup_x, y=row.pickup_y, location=row.pickup_location),
        dropoff=PointOut(
            x=row.dropoff_x, y=row.dropoff_y, location=row.dropoff_location
        ),
        dropoff_heading=row.dropoff_heading,
        robots_required=row.robots_required,
        priority=row.priority,
        formation=row.formation,
        assign_to=row.assign_to,
        labels=row.labels or {},
        robots=row.robots or [],
        reason=row.reason or "",
        attempts=row.attempts or 0,
        created_at=row.created_at,
        assigned_at=row.assigned_at,
        started_at=row.started_at,
        finished_at=row.finished_at,
        estimated_duration_s=row.estimated_s,
        actual_duration_s=row.actual_s,
        deadline_at=row.deadline_at,
        at_risk=bool(row.at_risk),
        lateness_s=row.lateness_s,
    )


def resolve(
    scenario: Scenario, where: Point | LocationRef, loc: Loc
) -> tuple[tuple[float, float], str | None]:
    """A task end as a point and the place's name (None for raw coordinates);
    :class:`InvalidField` naming the field when the place is unknown."""
    if isinstance(where, Point):
        return (where.x, where.y), None
    place = scenario.location(where.location)
    if place is None:
        raise invalid_field(
            [*loc, "location"],
            f"unknown location {where.location!r} (GET /v1/layout lists them)",
            "value_error.location",
        )
    return place.point, place.name


def deadline_of(body: TaskIn, now: datetime, loc: Loc = ("body",)) -> datetime | None:
    """When the task is due (UTC), from ``deadline_at`` or ``deadline_in_s``;
    :class:`InvalidField` naming the field for a time already past."""
    if body.deadline_in_s is not None:
        return now + timedelta(seconds=body.deadline_in_s)
    if body.deadline_at is None:
        return None
    due = body.deadline_at.astimezone(UTC)
    if due <= now:
        raise invalid_field(
            [*loc, "deadline_at"],
            f"{due.isoformat()} is in the past",
            "value_error.deadline",
        )
    return due


def spec_of(
    task_id: str,
    body: TaskIn,
    scenario: Scenario,
    loc: Loc = ("body",),
    deadline: float | None = None,
) -> TaskSpec:
    """The simulation's task for an API body, its places resolved; ``deadline``
    in simulated seconds."""
    pickup, pickup_name = resolve(scenario, body.pickup, (*loc, "pickup"))
    dropoff, dropoff_name = resolve(scenario, body.dropoff, (*loc, "dropoff"))
    return TaskSpec.model_validate(
        {
            "id": task_id,
            "pickup": list(pickup),
            "dropoff": list(dropoff),
            "pickup_location": pickup_name,
            "dropoff_location": dropoff_name,
            "dropoff_heading": body.dropoff_heading,
            "robots_required": body.robots_required,
            "priority": body.priority,
            "formation": body.formation.model_dump(exclude_none=True)
            if body.formation
            else None,
            "deadline": deadline,
        }
    )


def geometry_error(exc: Exception, loc: Loc = ("body",)) -> InvalidField:
    """A map or fleet problem as bad input naming the field."""
    if isinstance(exc, MapError):
        field = "dropoff" if "dropoff" in exc.what else "pickup"
        msg = f"{field} ({exc.point[0]:g}, {exc.point[1]:g}) {exc.reason}"
        return invalid_field([*loc, field], msg, "value_error.map")
    if isinstance(exc, InfeasibleTask):
        return invalid_field([*loc, "robots_required"], exc.reason, "value_error.fleet")
    return invalid_field(list(loc), str(exc), "value_error")


def describe_error(exc: Exception) -> str:
    """One line per problem, each naming its field: for people reading a panel."""
    if isinstance(exc, ValidationError):
        items: Any = exc.errors(include_url=False, include_context=False)
    elif isinstance(exc, ServiceError):
        items = exc.detail
    else:
        return str(exc)
    if isinstance(items, str):
        return items
    out = []
    for e in items:
        loc = ".".join(str(x) for x in clean_loc(e.get("loc", ())) if x != "body")
        out.append(f"{loc}: {e.get('msg', '')}" if loc else str(e.get("msg", "")))
    return "\n".join(out)


@dataclass(frozen=True)
class Admission:
    """Bounds on what the service takes: open tasks (stored, not ended) and tasks
    per batch."""

    max_open_tasks: int = 10_000
    max_batch: int = 200


def _overloaded(open_tasks: int, limit: int, asked: int) -> Overloaded:
    return Overloaded(
        f"the backlog is full: {open_tasks} open tasks, at most {limit}; "
        f"this request adds {asked}. Retry later.",
        retry_after_s=5,
    )


@dataclass(frozen=True)
class _Accepted:
    """The tasks of one request, checked and counted open, not stored yet."""

    bodies: Sequence[TaskIn]
    specs: list[TaskSpec]
    rows: list[dict[str, Any]]
    key: str | None
    digest: str
    at: datetime


class TaskService:
    """Task submission and robot maintenance over a runtime and its database."""

    def __init__(
        self,
        runtime: Runtime,
        lock: Any,
        metrics: ServiceMetrics | None = None,
        subscriptions: Subscriptions | None = None,
        admission: Admission | None = None,
        shared: bool = False,
    ) -> None:
        self.runtime = runtime
        self.shared = shared  # other instances may lead: store commands for them
        self.engine = runtime.engine
        self.lock = lock
        self._group: GroupCommit[_Accepted, list[TaskOut]] = GroupCommit(self._commit)
        self.metrics = metrics
        self.subscriptions = subscriptions
        self.admission = admission or Admission()
        self.sessions = session_factory(runtime.engine)

    # -- tasks ---------------------------------------------------------------

    def spec(self, task_id: str, body: TaskIn, loc: Loc = ("body",)) -> TaskSpec:
        """The task ``body`` describes, its places resolved and checked against the
        map and the fleet; :class:`InvalidField` naming the field otherwise."""
        now = datetime.now(UTC)
        rt = self.runtime
        due = sim_deadline(deadline_of(body, now, loc), now, rt.sim.time, rt.speed)
        spec = spec_of(task_id, body, rt.scenario, loc, due)
        try:
            self.runtime.sim.validate(spec)
        except (SimError, InfeasibleTask) as exc:
            raise geometry_error(exc, loc) from None
        if body.assign_to:
            snap = self.runtime.snapshot
            for rid in body.assign_to:
                robot = snap.robot(rid)
                if robot is None or not robot.online:
                    why = "unknown robot" if robot is None else "offline robot"
                    raise invalid_field(
                        [*loc, "assign_to"], f"{why} {rid!r}", "value_error.robot"
                    )
        return spec

    def submit(
        self, body: TaskIn, idempotency_key: str | None = None
    ) -> tuple[TaskOut, bool]:
        """Store the task and hand it to the runtime; ``(task, replayed)``. The same
        ``idempotency_key`` with the same body returns the first task
        (:class:`Conflict` with another body). Nothing is stored unless validation
        passes; :class:`Overloaded` when the backlog is full."""
        digest = _digest(body.model_dump(mode="json"))
        tasks, replayed = self._accept([body], idempotency_key, digest, batch=False)
        return tasks[0], replayed

    async def submit_async(
        self, body: TaskIn, idempotency_key: str | None = None
    ) -> tuple[TaskOut, bool]:
        """:meth:`submit` from a handler on the event loop: the tasks of requests
        that arrive together are stored in one transaction (:class:`GroupCommit`),
        each answered once its own are committed."""
        digest = _digest(body.model_dump(mode="json"))
        tasks, replayed = await self._accept_async(
            [body], idempotency_key, digest, batch=False
        )
        return tasks[0], replayed

    def submit_batch(
        self, bodies: Sequence[TaskIn], idempotency_key: str | None = None
    ) -> tuple[list[TaskOut], bool]:
        """Store every task of a batch in one transaction, or none: any bad item is
        an :class:`InvalidField` whose ``loc`` holds its index. Idempotent as
        :meth:`submit`."""
        digest = self._batch_digest(bodies)
        return self._accept(bodies, idempotency_key, digest, batch=True)

    async def submit_batch_async(
        self, bodies: Sequence[TaskIn], idempotency_key: str | None = None
    ) -> tuple[list[TaskOut], bool]:
        """:meth:`submit_batch` from the event loop, grouped as
        :meth:`submit_async`; a batch is still all stored or none."""
        digest = self._batch_digest(bodies)
        return await self._accept_async(bodies, idempotency_key, digest, batch=True)

    def _batch_digest(self, bodies: Sequence[TaskIn]) -> str:
        limit = self.admission.max_batch
        if len(bodies) > limit:
            raise invalid_field(
                ["body", "tasks"],
                f"a batch holds at most {limit} tasks, this one {len(bodies)}",
                "too_long",
            )
        return _digest({"batch": [b.model_dump(mode="json") for b in bodies]})

    def _accept(
        self,
        bodies: Sequence[TaskIn],
        key: str | None,
        digest: str,
        batch: bool,
    ) -> tuple[list[TaskOut], bool]:
        """Create the tasks, or answer with those an earlier request with the same
        key made. Keys are nearly always new, so the key is not looked up first:
        storing it fails if it was seen (unique), and only then, or when the body
        is refused now (the map or the backlog changed since), is it replayed."""
        try:
            return self._commit([self._prepare(bodies, key, digest, batch)])[0], False
        except (IntegrityError, InvalidField, Overloaded):
            existing = self._replayed(key, digest)
            if existing is None:
                raise
            return existing, True

    async def _accept_async(
        self,
        bodies: Sequence[TaskIn],
        key: str | None,
        digest: str,
        batch: bool,
    ) -> tuple[list[TaskOut], bool]:
        """:meth:`_accept`, its write grouped with others on the event loop."""
        try:
            return await self._group(self._prepare(bodies, key, digest, batch)), False
        except (IntegrityError, InvalidField, Overloaded):
            existing = self._replayed(key, digest)
            if existing is None:
                raise
            return existing, True

    def _replayed(self, key: str | None, digest: str) -> list[TaskOut] | None:
        """The tasks an earlier request with ``key`` made, if any."""
        return None if key is None else self._replay(key, digest)

    def _prepare(
        self,
        bodies: Sequence[TaskIn],
        key: str | None,
        digest: str,
        batch: bool,
    ) -> _Accepted:
        """The tasks checked and counted open (:class:`Overloaded` past the
        backlog), not stored yet."""
        specs = [
            self.spec(
                "t-" + uuid.uuid4().hex[:16],
                body,
                ("body", "tasks", i) if batch else ("body",),
            )
            for i, body in enumerate(bodies)
        ]
        n = len(specs)
        limit = self.admission.max_open_tasks
        if not self.runtime.reserve(n, limit):
            if self.metrics is not None:
                self.metrics.admission_refused.inc()
            raise _overloaded(self.runtime.open_tasks, limit, n)
        at = now_utc()
        rows = [
            _row_values(spec, body, at)
            for spec, body in zip(specs, bodies, strict=True)
        ]
        return _Accepted(bodies, specs, rows, key, digest, at)

    def _commit(self, items: Sequence[_Accepted]) -> list[list[TaskOut]]:
        """Store ``items`` in one transaction and hand them to the runtime; their
        tasks as answered. A lone item that fails is no longer counted open."""
        try:
            self._store(items)
        except BaseException:
            if len(items) == 1:
                self.runtime.release(len(items[0].rows))
            raise
        if self.metrics is not None:
            self.metrics.task_writes.inc()
        return [self._stored(item) for item in items]

    def _stored(self, item: _Accepted) -> list[TaskOut]:
        if self.metrics is not None:
            self.metrics.tasks_created.inc(len(item.rows))
        jobs = [
            (spec, tuple(body.assign_to) if body.assign_to else None)
            for spec, body in zip(item.specs, item.bodies, strict=True)
        ]
        self.runtime.post(lambda sim: self._admit(sim, jobs))
        return [task_out(SimpleNamespace(**_NOT_YET, **v)) for v in item.rows]

    def _store(self, items: Sequence[_Accepted]) -> None:
        """One transaction: the tasks, their labels, the idempotency keys, their
        ``created`` events and the webhook deliveries those cause."""
        sim_time = self.runtime.snapshot.time
        rows = [values for item in items for values in item.rows]
        with self.lock, self.engine.begin() as conn:
            if any(body.labels for item in items for body in item.bodies):
                for item in items:
                    for values, body in zip(item.rows, item.bodies, strict=True):
                        seq = conn.execute(_INSERT_TASK, values).scalar_one()
                        if body.labels:
                            conn.execute(
                                _INSERT_LABEL,
                                [
                                    {"task_seq": seq, "key": k, "value": v}
                                    for k, v in body.labels.items()
                                ],
                            )
            else:
                conn.execute(_INSERT_TASKS, rows)
            keys = [
                {
                    "key": item.key,
                    "request_hash": item.digest,
                    "task_id": item.rows[0]["id"],
                    "task_ids": [r["id"] for r in item.rows]
                    if len(item.rows) > 1
                    else None,
                    "created_at": item.at,
                }
                for item in items
                if item.key is not None
            ]
            if keys:
                conn.execute(_INSERT_IDEMPOTENCY, keys)
            conn.execute(
                _INSERT_EVENT,
                [
                    {
                        "at": values["created_at"],
                        "sim_time": sim_time,
                        "kind": "created",
                        "task_id": values["id"],
                        "robot_id": None,
                        "data": {"priority": values["priority"]},
                    }
                    for values in rows
                ],
            )
            for item in items:
                write_deliveries(
                    conn,
                    self.subscriptions,
                    [_created_hook(values, sim_time) for values in item.rows],
                    item.at,
                )
            if self.shared:  # whichever instance leads admits them from here
                add_command(conn, "admit", {"tasks": [r["id"] for r in rows]})

    def _admit(
        self,
        sim: Simulation,
        jobs: list[tuple[TaskSpec, tuple[str, ...] | None]],
    ) -> None:
        for spec, assign in jobs:
            try:
                self.runtime.admit(spec, assign, reserved=True)
            except (InvalidInput, SimError, InfeasibleTask) as exc:
                # the fleet changed between the check and now (a robot went offline)
                self.runtime.fail_stored(spec.id, str(exc))
                self.runtime.release()

    def cancel(self, task_id: str) -> TaskOut:
        """Cancel a task that has not ended (a carrying team sets its load down):
        at once where this instance runs the floor, else through the leader,
        waiting a few seconds for it. :class:`Conflict` if it already ended."""
        row = self._task(task_id)
        if row.status in FINAL:
            raise Conflict(f"task {task_id!r} is already {row.status}")

        def cancel(sim: Simulation) -> None:
            sim.cancel(task_id, "canceled by request")

        try:
            self.runtime.call(cancel)
        except InvalidInput as exc:
            raise Conflict(str(exc)) from None
        except NotLeader:
            self._command("cancel", {"task_id": task_id})
            self._wait(lambda: self._task(task_id).status in FINAL)
        return task_out(self._task(task_id))

    def _task(self, task_id: str) -> TaskRow:
        with self.sessions() as s:
            row = s.scalar(select(TaskRow).where(TaskRow.id == task_id))
        if row is None:
            raise NotFound(f"no task {task_id!r}")
        return row

    def _command(self, kind: str, payload: dict[str, Any]) -> None:
        with self.lock, self.engine.begin() as conn:
            add_command(conn, kind, payload)

    @staticmethod
    def _wait(done: Callable[[], bool], limit_s: float = 5.0) -> None:
        """Wait for the leader to apply a command (no longer than ``limit_s``)."""
        end = time.monotonic() + limit_s
        while not done() and time.monotonic() < end:
            time.sleep(0.1)

    def apply_commands(self, rows: Sequence[CommandRow]) -> None:
        """The leader applies commands any instance stored, in order; each is
        idempotent (a takeover may repeat one)."""
        admit = [tid for r in rows if r.kind == "admit" for tid in r.payload["tasks"]]
        stored: dict[str, TaskRow] = {}
        if admit:
            with self.sessions() as s:
                stored = {
                    r.id: r
                    for r in s.scalars(select(TaskRow).where(TaskRow.id.in_(admit)))
                }
        rt = self.runtime

        def apply(sim: Simulation) -> None:
            for r in rows:
                p = r.payload
                try:
                    if r.kind == "admit":
                        rt.admit_rows([stored[t] for t in p["tasks"] if t in stored])
                    elif r.kind == "cancel":
                        sim.cancel(p["task_id"], "canceled by request")
                    elif r.kind == "online":
                        sim.set_online(p["robot_id"], bool(p["online"]))
                    elif r.kind == "charger":
                        sim.set_charger(p["name"], bool(p["online"]))
                    elif r.kind == "pause" and rt.drivers is not None:
                        rt.drivers.pause(p["robot_id"], bool(p["on"]))
                except (InvalidInput, SimError, RuntimeError) as exc:  # nothing to do
                    log.info("command %s %s: %s", r.kind, p, exc)

        rt.call(apply)

    def _replay(self, key: str, digest: str) -> list[TaskOut] | None:
        # most keys are new: one indexed lookup, no session, answers them
        with self.engine.connect() as conn:
            seen = conn.execute(
                select(IdempotencyRow.key).where(IdempotencyRow.key == key)
            ).first()
        if seen is None:
            return None
        with self.sessions() as s:
            idem = s.get(IdempotencyRow, key)
            if idem is None:
                return None
            if idem.request_hash != digest:
                raise Conflict("Idempotency-Key was used before with a different body")
            ids = idem.task_ids or [idem.task_id]
            rows = {
                r.id: r for r in s.scalars(select(TaskRow).where(TaskRow.id.in_(ids)))
            }
            if any(i not in rows for i in ids):
                return None
            return [task_out(rows[i]) for i in ids]

    # -- robots --------------------------------------------------------------

    def robot(self, robot_id: str) -> RobotView:
        """The robot as the latest snapshot shows it; :class:`NotFound` if none."""
        robot = self.runtime.snapshot.robot(robot_id)
        if robot is None:
            raise NotFound(f"no robot {robot_id!r}")
        return robot

    def set_online(self, robot_id: str, online: bool) -> RobotView:
        """Take a robot out of service (what it held is reallocated) or back: at
        once where this instance runs the floor, else through the leader."""
        self.robot(robot_id)
        try:
            self.runtime.call(lambda sim: sim.set_online(robot_id, online))
        except NotLeader:
            self._command("online", {"robot_id": robot_id, "online": online})
            self._wait(lambda: self.robot(robot_id).online == online)
        return self.robot(robot_id)

    def pause(self, robot_id: str, on: bool) -> RobotView:
        """``startPause`` / ``stopPause`` to a VDA 5050 vehicle (:class:`Conflict`
        for a simulated robot, or a vehicle not connected); through the leader
        where this instance stands by."""
        robot = self.robot(robot_id)
        if robot.driver is None:
            raise Conflict(
                f"robot {robot_id!r} is simulated: only VDA 5050 vehicles pause"
            )
        drivers = self.runtime.drivers
        if drivers is None:
            raise Conflict(f"robot {robot_id!r}: no VDA 5050 driver runs")

        def act(sim: Simulation) -> None:
            drivers.pause(robot_id, on)

        try:
            self.runtime.call(act)
        except NotLeader:
            self._command("pause", {"robot_id": robot_id, "on": on})
        except RuntimeError as exc:
            raise Conflict(str(exc)) from None
        return self.robot(robot_id)

    def set_charger(self, name: str, online: bool) -> None:
        """Take a charger out of service or back (:class:`NotFound` if there is
        none of that name); through the leader where this instance stands by,
        its own view changed at once."""

        def act(sim: Simulation) -> None:
            try:
                sim.set_charger(name, online)
            except InvalidInput:
                raise NotFound(f"no charger {name!r}") from None

        try:
            self.runtime.call(act)
        except NotLeader:
            self.runtime.call(act, write=False)  # this standby's view
            self._command("charger", {"name": name, "online": online})


def _digest(body: Any) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


# what a task just stored has not had yet (an ORM row built to answer with cost an
# eighth of the request's own work)
_NOT_YET: dict[str, Any] = dict.fromkeys(
    (
        "assigned_at",
        "started_at",
        "finished_at",
        "estimated_s",
        "actual_s",
        "lateness_s",
    )
)


def _row_values(spec: TaskSpec, body: TaskIn, at: Any) -> dict[str, Any]:
    return {
        "id": spec.id,
        "status": TaskStatus.QUEUED,
        "phase": None,
        "pickup_x": spec.pickup[0],
        "pickup_y": spec.pickup[1],
        "dropoff_x": spec.dropoff[0],
        "dropoff_y": spec.dropoff[1],
        "pickup_location": spec.pickup_location,
        "dropoff_location": spec.dropoff_location,
        "dropoff_heading": spec.dropoff_heading,
        "robots_required": spec.robots_required,
        "priority": spec.priority,
        "formation": spec.formation.model_dump(exclude_none=True)
        if spec.formation
        else None,
        "assign_to": body.assign_to,
        "labels": dict(body.labels),
        "robots": [],
        "reason": "",
        "attempts": 0,
        "created_at": at,
        "deadline_at": at + timedelta(seconds=body.deadline_in_s)
        if body.deadline_in_s is not None
        else body.deadline_at.astimezone(UTC)
        if body.deadline_at is not None
        else None,
        "at_risk": False,
    }


def _created_hook(values: dict[str, Any], sim_time: float) -> WebhookEvent:
    return WebhookEvent(
        "task.created",
        {
            "task_id": values["id"],
            "status": str(TaskStatus.QUEUED),
            "pickup": {
                "x": values["pickup_x"],
                "y": values["pickup_y"],
                "location": values["pickup_location"],
            },
            "dropoff": {
                "x": values["dropoff_x"],
                "y": values["dropoff_y"],
                "location": values["dropoff_location"],
            },
            "robots_required": values["robots_required"],
            "priority": values["priority"],
            "labels": values["labels"],
            "sim_time": sim_time,
        },
    )

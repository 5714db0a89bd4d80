"""``/v1/tasks`` and ``/v1/estimates``: submit, list, read, cancel and price tasks."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Query, Response
from sqlalchemy import String, cast, select
from sqlalchemy.orm import Session

from allocation import InfeasibleTask
from app.api.deps import (
    Reader,
    RuntimeDep,
    ServiceDep,
    SessionsDep,
    SettingsDep,
    Writer,
)
from app.api.errors import MAX_ID, error_docs, invalid
from app.db import DecisionRow, EventRow, TaskLabelRow, TaskRow
from app.schemas import (
    AllocationOut,
    BatchIn,
    BatchOut,
    DecisionOut,
    EstimateOut,
    EventOut,
    TaskIn,
    TaskOut,
    TaskPage,
)
from app.service import geometry_error, task_out
from sim import SimError

__all__ = ["router"]

router = APIRouter(tags=["tasks"])


def _row(s: Session, task_id: str) -> TaskRow:
    row = s.scalar(select(TaskRow).where(TaskRow.id == task_id))
    if row is None:
        raise HTTPException(404, f"no task {task_id!r}")
    return row


def _created(body: str, replayed: bool) -> Response:
    """A 201 serialised by pydantic's own encoder (skipping FastAPI's second
    validation), saying whether an Idempotency-Key replayed it."""
    return Response(
        body,
        status_code=201,
        media_type="application/json",
        headers={"Idempotent-Replayed": "true"} if replayed else None,
    )


@router.post(
    "/v1/tasks",
    status_code=201,
    response_model=TaskOut,
    responses=error_docs(409, 503),
)
async def create_task(
    body: TaskIn,
    _: Writer,
    service: ServiceDep,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> Any:
    """Accept a task; it is stored before the answer. The same
    ``Idempotency-Key`` with the same body returns the same task.

    Runs on the event loop: its database work is one short local transaction,
    shared with the requests that arrive with it, cheaper than the hand-off to a
    worker thread it would otherwise take."""
    task, replayed = await service.submit_async(body, idempotency_key)
    return _created(task.model_dump_json(), replayed)


@router.post(
    "/v1/tasks/batch",
    status_code=201,
    response_model=BatchOut,
    responses=error_docs(409, 503),
)
async def create_tasks(
    body: BatchIn,
    _: Writer,
    service: ServiceDep,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> Any:
    """Accept several tasks in one transaction: all of them, or none (a bad item is
    a 422 whose ``loc`` holds its index). Urgent items are auctioned at once, as
    single tasks are. The same ``Idempotency-Key`` with the same body returns the
    same tasks."""
    tasks, replayed = await service.submit_batch_async(body.tasks, idempotency_key)
    return _created(BatchOut(tasks=tasks).model_dump_json(), replayed)


@router.get("/v1/tasks", response_model=TaskPage)
def list_tasks(
    _: Reader,
    sessions: SessionsDep,
    settings: SettingsDep,
    status: Annotated[str | None, Query(max_length=16)] = None,
    robot: Annotated[str | None, Query(max_length=64)] = None,
    label: Annotated[str | None, Query(max_length=321, description="key:value")] = None,
    cursor: Annotated[str | None, Query(max_length=20)] = None,
    limit: Annotated[int, Query(ge=1)] = 50,
) -> TaskPage:
    """Tasks, oldest first, filtered by status, robot or label."""
    if limit > settings.max_page_size:
        raise invalid(["query", "limit"], f"at most {settings.max_page_size}")
    q = select(TaskRow).order_by(TaskRow.seq).limit(limit + 1)
    if status is not None:
        q = q.where(TaskRow.status == status)
    if robot is not None:
        q = q.where(cast(TaskRow.robots, String).like(f'%"{robot}"%'))
    if label is not None:
        key, sep, value = label.partition(":")
        if not sep:
            raise invalid(["query", "label"], "must be key:value")
        q = q.join(TaskLabelRow, TaskLabelRow.task_seq == TaskRow.seq).where(
            TaskLabelRow.key == key, TaskLabelRow.value == value
        )
    if cursor is not None:
        if not cursor.isdigit() or int(cursor) > MAX_ID:
            raise invalid(["query", "cursor"], "not a cursor this API gave")
        q = q.where(TaskRow.seq > int(cursor))
    with sessions() as s:
        rows = list(s.scalars(q).all())
    more = len(rows) > limit
    rows = rows[:limit]
    return TaskPage(
        items=[task_out(r) for r in rows],
        next_cursor=str(rows[-1].seq) if more and rows else None,
    )


@router.get("/v1/tasks/{task_id}", response_model=TaskOut, responses=error_docs(404))
def get_task(task_id: str, _: Reader, sessions: SessionsDep) -> TaskOut:
    """One task: status and phase, robots, timestamps, durations."""
    with sessions() as s:
        return task_out(_row(s, task_id))


@router.get(
    "/v1/tasks/{task_id}/events",
    response_model=list[EventOut],
    responses=error_docs(404),
)
def task_events(task_id: str, _: Reader, sessions: SessionsDep) -> list[EventOut]:
    """Every recorded change of the task, oldest first."""
    with sessions() as s:
        _row(s, task_id)
        rows = s.scalars(
            select(EventRow).where(EventRow.task_id == task_id).order_by(EventRow.id)
        ).all()
        return [EventOut.model_validate(r, from_attributes=True) for r in rows]


@router.get(
    "/v1/tasks/{task_id}/allocation",
    response_model=AllocationOut,
    responses=error_docs(404),
)
def task_allocation(task_id: str, _: Reader, sessions: SessionsDep) -> AllocationOut:
    """The allocation decisions about the task: method, bids, costs, why."""
    with sessions() as s:
        _row(s, task_id)
        rows = s.scalars(
            select(DecisionRow)
            .where(DecisionRow.task_id == task_id)
            .order_by(DecisionRow.id)
        ).all()
        return AllocationOut(
            task_id=task_id,
            decisions=[
                DecisionOut.model_validate(r, from_attributes=True) for r in rows
            ],
        )


@router.post(
    "/v1/tasks/{task_id}/cancel",
    response_model=TaskOut,
    responses=error_docs(404, 409),
)
def cancel_task(task_id: str, _: Writer, service: ServiceDep) -> TaskOut:
    """Cancel a task that has not ended; a carrying team sets the load down."""
    return service.cancel(task_id)


@router.post("/v1/estimates", response_model=EstimateOut)
def estimate(
    body: TaskIn, _: Reader, service: ServiceDep, runtime: RuntimeDep
) -> EstimateOut:
    """What the task would cost and when it would finish, without booking it."""
    spec = service.spec("estimate", body)
    try:
        now, quote = runtime.call(lambda sim: (sim.time, sim.quote(spec)), write=False)
    except (InfeasibleTask, SimError) as exc:
        raise geometry_error(exc) from None
    return EstimateOut(
        robots=quote["robots"],
        start_in_s=max(0.0, quote["start_s"] - now),
        duration_s=quote["finish_s"] - quote["start_s"],
        finish_in_s=max(0.0, quote["finish_s"] - now),
        travel_s=quote["travel_s"],
    )

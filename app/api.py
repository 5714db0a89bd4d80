"""The REST API: ``create_app(settings)`` builds the database, the runtime and the
routes; nothing connects at import.

Every ``/v1`` route needs ``Authorization: Bearer <key>``; read-only keys may not
write. A task is committed before 201 is answered, then handed to the runtime.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request, Response
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import String, cast, func, select
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

import scenarios
from allocation import DispatcherParams, InfeasibleTask, InvalidInput
from app.db import (
    DecisionRow,
    EventRow,
    TaskLabelRow,
    TaskRow,
    create_engine_for,
    session_factory,
    write_lock,
)
from app.metrics import ServiceMetrics
from app.migrate import upgrade
from app.runtime import Runtime
from app.schemas import (
    AllocationOut,
    DecisionOut,
    ErrorOut,
    EstimateOut,
    EventOut,
    FleetOut,
    RobotOut,
    TaskIn,
    TaskOut,
    TaskPage,
    TeamOut,
)
from app.service import TaskService, geometry_error, spec_of, task_out
from app.settings import Role, Settings, hash_key
from app.simulation import FINAL
from sim import Scenario, SimError, load_scenario

__all__ = ["create_app", "load_service_scenario"]

log = logging.getLogger("dispatcher.api")


def load_service_scenario(name_or_path: str) -> Scenario:
    """A shipped scenario by name, or a scenario file."""
    p = Path(name_or_path)
    if not p.exists() and name_or_path in scenarios.names():
        p = scenarios.path(name_or_path)
    return load_scenario(p)


def _error(status: int, loc: list[str], msg: str, kind: str) -> JSONResponse:
    return JSONResponse(
        {"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code=status
    )


class _BodyLimit:
    """413 for bodies over ``limit`` bytes, declared or streamed."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        too_big = _error(
            413,
            ["body"],
            f"request body over {self.limit} bytes",
            "body_too_large",
        )
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await too_big(scope, receive, send)
            return
        seen = 0

        async def limited() -> Any:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooBig
            return message

        try:
            await self.app(scope, limited, send)
        except _TooBig:
            await too_big(scope, receive, send)


class _TooBig(Exception):
    pass


# one server-sent event: its id (resume from it), kind, and a JSON payload
_SSE_EVENT = {
    "type": "object",
    "required": ["id", "event", "data"],
    "properties": {
        "id": {"type": "string"},
        "event": {"type": "string"},
        "data": {"type": "string", "contentMediaType": "application/json"},
    },
}


class _EventStream(StreamingResponse):
    media_type = "text/event-stream"


class _PrometheusText(Response):
    media_type = "text/plain"


def create_app(
    settings: Settings | None = None,
    threaded: bool = True,
    scenario: Scenario | None = None,
) -> FastAPI:
    """The service: migrations applied, runtime built (started with the app unless
    ``threaded`` is False: then tests drive it with ``app.state.runtime.advance``)."""
    settings = settings or Settings()
    upgrade(settings.database_url)
    engine = create_engine_for(settings.database_url)
    sessions = session_factory(engine)
    lock = write_lock(engine)
    scenario = scenario or load_service_scenario(settings.scenario)
    metrics = ServiceMetrics()
    runtime = Runtime(
        scenario,
        engine,
        DispatcherParams(
            urgent_threshold=settings.urgent_threshold,
            batch_period_s=settings.batch_period_s,
            method=settings.method,
            time_budget_s=settings.time_budget_s,
        ),
        settings.control_rate_hz,
        settings.speed,
        settings.retry_budget,
        threaded=threaded,
        event_retention=settings.event_retention,
        metrics=metrics,
        lock=lock,
    )
    metrics.bind(
        lambda: float(runtime.snapshot.pool),
        lambda: _count_states(runtime),
        lambda: runtime.tick_s[-1] if runtime.tick_s else 0.0,
    )
    app_keys = settings.keys()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime.start()
        dashboard = None
        if settings.dashboard:
            from app.dashboard import Dashboard

            dashboard = Dashboard(
                runtime,
                service,
                scenario,
                settings.dashboard_host,
                settings.dashboard_port,
                settings.dashboard_rate_hz,
            )
            dashboard.start()
            app.state.dashboard = dashboard
            print(f"Dashboard: {dashboard.url}  (local only, no authentication)")
            sys.stdout.flush()
        try:
            yield
        finally:
            if dashboard is not None:
                dashboard.stop()
            runtime.stop()
            engine.dispose()

    app = FastAPI(
        title="Warehouse dispatcher",
        version="0.1.0",
        description=(
            "Pick-and-drop tasks for a robot fleet: allocation by Contract-Net and "
            "Tabu search, team carries in rigid formation. Every /v1 route needs "
            "`Authorization: Bearer <key>`."
        ),
        lifespan=lifespan,
        responses=_errors(401, 403, 413, 429),
    )
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.engine = engine
    app.state.metrics = metrics
    app.state.keys = app_keys
    app.state.rates = {}
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key"],
        )
    app.add_middleware(_BodyLimit, limit=settings.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "loc": list(e.get("loc", ())),
                "msg": e.get("msg", ""),
                "type": e.get("type", ""),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        headers = dict(exc.headers or {})
        if exc.status_code == 400:  # a body that is not JSON at all (bad UTF-8)
            return _error(
                422, ["body"], f"not valid JSON: {exc.detail}", "json_invalid"
            )
        if exc.status_code == 405:
            # Starlette names only the first route on the path; list them all
            headers["Allow"] = ", ".join(sorted(_methods_at(app, request.scope)))
        return await http_exception_handler(
            request, StarletteHTTPException(exc.status_code, exc.detail, headers)
        )

    # -- tasks ---------------------------------------------------------------

    service = TaskService(runtime, lock, metrics)
    app.state.service = service

    @app.post(
        "/v1/tasks",
        status_code=201,
        response_model=TaskOut,
        tags=["tasks"],
        responses=_errors(409),
    )
    async def create_task(
        body: TaskIn,
        _: Writer,
        idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
    ) -> Any:
        """Accept a task; it is stored before the answer. The same
        ``Idempotency-Key`` with the same body returns the same task.

        Runs on the event loop: its database work is one short local transaction,
        cheaper than the hand-off to a worker thread it would otherwise take."""
        task, replayed = service.submit(body, idempotency_key)
        # serialised by pydantic's own encoder: skips FastAPI's second validation
        return Response(
            task.model_dump_json(),
            status_code=201,
            media_type="application/json",
            headers={"Idempotent-Replayed": "true"} if replayed else None,
        )

    def _row(s: Any, task_id: str) -> TaskRow:
        row = s.scalar(select(TaskRow).where(TaskRow.id == task_id))
        if row is None:
            raise HTTPException(404, f"no task {task_id!r}")
        return row  # type: ignore[no-any-return]

    @app.get("/v1/tasks", response_model=TaskPage, tags=["tasks"])
    def list_tasks(
        _: Reader,
        status: Annotated[str | None, Query(max_length=16)] = None,
        robot: Annotated[str | None, Query(max_length=64)] = None,
        label: Annotated[
            str | None, Query(max_length=321, description="key:value")
        ] = None,
        cursor: Annotated[str | None, Query(max_length=20)] = None,
        limit: Annotated[int, Query(ge=1)] = 50,
    ) -> TaskPage:
        """Tasks, oldest first, filtered by status, robot or label."""
        if limit > settings.max_page_size:
            raise HTTPException(
                422,
                [
                    {
                        "loc": ["query", "limit"],
                        "msg": f"at most {settings.max_page_size}",
                        "type": "value_error",
                    }
                ],
            )
        q = select(TaskRow).order_by(TaskRow.seq).limit(limit + 1)
        if status is not None:
            q = q.where(TaskRow.status == status)
        if robot is not None:
            q = q.where(cast(TaskRow.robots, String).like(f'%"{robot}"%'))
        if label is not None:
            key, sep, value = label.partition(":")
            if not sep:
                raise HTTPException(
                    422,
                    [
                        {
                            "loc": ["query", "label"],
                            "msg": "must be key:value",
                            "type": "value_error",
                        }
                    ],
                )
            q = q.join(TaskLabelRow, TaskLabelRow.task_seq == TaskRow.seq).where(
                TaskLabelRow.key == key, TaskLabelRow.value == value
            )
        if cursor is not None:
            if not cursor.isdigit() or int(cursor) > _MAX_ID:
                raise HTTPException(
                    422,
                    [
                        {
                            "loc": ["query", "cursor"],
                            "msg": "not a cursor this API gave",
                            "type": "value_error",
                        }
                    ],
                )
            q = q.where(TaskRow.seq > int(cursor))
        with sessions() as s:
            rows = list(s.scalars(q).all())
        more = len(rows) > limit
        rows = rows[:limit]
        return TaskPage(
            items=[task_out(r) for r in rows],
            next_cursor=str(rows[-1].seq) if more and rows else None,
        )

    @app.get(
        "/v1/tasks/{task_id}",
        response_model=TaskOut,
        tags=["tasks"],
        responses=_errors(404),
    )
    def get_task(task_id: str, _: Reader) -> TaskOut:
        """One task: status and phase, robots, timestamps, durations."""
        with sessions() as s:
            return task_out(_row(s, task_id))

    @app.get(
        "/v1/tasks/{task_id}/events",
        response_model=list[EventOut],
        tags=["tasks"],
        responses=_errors(404),
    )
    def task_events(task_id: str, _: Reader) -> list[EventOut]:
        """Every recorded change of the task, oldest first."""
        with sessions() as s:
            _row(s, task_id)
            rows = s.scalars(
                select(EventRow)
                .where(EventRow.task_id == task_id)
                .order_by(EventRow.id)
            ).all()
            return [EventOut.model_validate(r, from_attributes=True) for r in rows]

    @app.get(
        "/v1/tasks/{task_id}/allocation",
        response_model=AllocationOut,
        tags=["tasks"],
        responses=_errors(404),
    )
    def task_allocation(task_id: str, _: Reader) -> AllocationOut:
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

    @app.post(
        "/v1/tasks/{task_id}/cancel",
        response_model=TaskOut,
        tags=["tasks"],
        responses=_errors(404, 409),
    )
    def cancel_task(task_id: str, _: Writer) -> TaskOut:
        """Cancel a task that has not ended; a carrying team sets the load down."""
        with sessions() as s:
            row = _row(s, task_id)
            if row.status in FINAL:
                raise HTTPException(409, f"task {task_id!r} is already {row.status}")

        def cancel(sim: Any) -> None:
            sim.cancel(task_id, "canceled by request")

        try:
            runtime.call(cancel)
        except InvalidInput as exc:
            raise HTTPException(409, str(exc)) from None
        with sessions() as s:
            return task_out(_row(s, task_id))

    @app.post("/v1/estimates", response_model=EstimateOut, tags=["tasks"])
    def estimate(body: TaskIn, _: Reader) -> EstimateOut:
        """What the task would cost and when it would finish, without booking it."""
        spec = spec_of("estimate", body)
        service.validate(spec, body)
        try:
            q = runtime.call(lambda sim: (sim.time, sim.quote(spec)))
        except (InfeasibleTask, SimError) as exc:
            raise geometry_error(exc) from None
        now, quote = q
        return EstimateOut(
            robots=quote["robots"],
            start_in_s=max(0.0, quote["start_s"] - now),
            duration_s=quote["finish_s"] - quote["start_s"],
            finish_in_s=max(0.0, quote["finish_s"] - now),
            travel_s=quote["travel_s"],
        )

    # -- robots, teams, fleet -------------------------------------------------

    def _robot_out(rid: str) -> RobotOut:
        robot = service.robot(rid)
        return RobotOut(
            id=robot.id,
            x=robot.x,
            y=robot.y,
            theta=robot.theta,
            state=robot.state,
            online=robot.online,
            task=robot.task,
            queue=list(robot.queue),
            stage=robot.stage,
        )

    @app.get("/v1/robots", response_model=list[RobotOut], tags=["robots"])
    def robots(_: Reader) -> list[RobotOut]:
        """Every robot: pose, state, task, queue."""
        return [_robot_out(r.id) for r in runtime.snapshot.robots]

    @app.get(
        "/v1/robots/{robot_id}",
        response_model=RobotOut,
        tags=["robots"],
        responses=_errors(404),
    )
    def robot(robot_id: str, _: Reader) -> RobotOut:
        """One robot."""
        return _robot_out(robot_id)

    def _maintenance(robot_id: str, online: bool) -> RobotOut:
        service.set_online(robot_id, online)
        return _robot_out(robot_id)

    @app.post(
        "/v1/robots/{robot_id}/offline",
        response_model=RobotOut,
        tags=["robots"],
        responses=_errors(404),
    )
    def offline(robot_id: str, _: Writer) -> RobotOut:
        """Take a robot out of service; what it held is reallocated."""
        return _maintenance(robot_id, False)

    @app.post(
        "/v1/robots/{robot_id}/online",
        response_model=RobotOut,
        tags=["robots"],
        responses=_errors(404),
    )
    def online(robot_id: str, _: Writer) -> RobotOut:
        """Return a robot to service."""
        return _maintenance(robot_id, True)

    @app.get("/v1/teams", response_model=list[TeamOut], tags=["robots"])
    def teams(_: Reader) -> list[TeamOut]:
        """Teams carrying or forming now."""
        return [
            TeamOut(
                task=t.task,
                robots=list(t.robots),
                edges=list(t.edges),
                stage=t.stage,
                max_interdistance_error_m=max(t.errors) if t.errors else None,
                heading_error_rad=t.heading_error,
            )
            for t in runtime.snapshot.teams
        ]

    @app.get("/v1/fleet", response_model=FleetOut, tags=["robots"])
    def fleet(_: Reader) -> FleetOut:
        """Robots by state, tasks by status, queue depth, the last allocation."""
        snap = runtime.snapshot
        with sessions() as s:
            counts = dict(
                s.execute(
                    select(TaskRow.status, func.count()).group_by(TaskRow.status)
                ).all()
            )
        return FleetOut(
            sim_time_s=snap.time,
            robots_by_state=_count_states(runtime),
            tasks_by_status={k: int(v) for k, v in counts.items()},
            queue_depth=snap.pool,
            teams=len(snap.teams),
            allocation=snap.allocation,
        )

    @app.get(
        "/v1/events",
        tags=["events"],
        response_class=_EventStream,
        responses={
            200: {"content": {"text/event-stream": {"schema": {"type": "string"}}}}
        },
    )
    async def events(
        request: Request,
        _: Reader,
        last_event_id: Annotated[str | None, Header()] = None,
        after: Annotated[int | None, Query(ge=0, le=_MAX_ID)] = None,
        follow: bool = True,
    ) -> StreamingResponse:
        """Server-sent events of task, robot and team changes. Resume with
        ``Last-Event-ID`` (or ``after``); ``follow=false`` sends what is stored and
        ends."""
        start = after if after is not None else 0
        if last_event_id is not None and last_event_id.isdigit():
            start = min(int(last_event_id), _MAX_ID)

        async def stream() -> AsyncIterator[bytes]:
            last = start
            while True:
                rows = await asyncio.to_thread(_events_after, last)
                for r in rows:
                    last = r.id
                    payload = {
                        "kind": r.kind,
                        "task_id": r.task_id,
                        "robot_id": r.robot_id,
                        "sim_time": r.sim_time,
                        "data": r.data,
                    }
                    yield (
                        f"id: {r.id}\nevent: {r.kind}\ndata: {json.dumps(payload)}\n\n"
                    ).encode()
                if not follow and len(rows) < 500:
                    return
                if await request.is_disconnected():
                    return
                if len(rows) < 500:
                    await asyncio.sleep(0.25)

        return StreamingResponse(stream(), media_type="text/event-stream")

    def _events_after(last: int) -> list[EventRow]:
        with sessions() as s:
            return list(
                s.scalars(
                    select(EventRow)
                    .where(EventRow.id > last)
                    .order_by(EventRow.id)
                    .limit(500)
                ).all()
            )

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, Any]:
        """Liveness: the runtime's clock and tick count."""
        snap = runtime.snapshot
        return {"status": "ok", "sim_time_s": snap.time, "ticks": snap.tick}

    @app.get(
        "/metrics",
        tags=["ops"],
        response_class=_PrometheusText,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
    )
    def prometheus() -> Response:
        """Prometheus text format."""
        metrics.refresh()
        return Response(
            generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST
        )

    def openapi() -> dict[str, Any]:
        """The generated schema, with the event stream's events described."""
        if app.openapi_schema is None:
            schema = FastAPI.openapi(app)
            ok = schema["paths"]["/v1/events"]["get"]["responses"]["200"]
            ok["content"] = {"text/event-stream": {"schema": _SSE_EVENT}}
            _link_tasks(schema)
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
    return app


async def _caller(
    request: Request, authorization: Annotated[str | None, Header()] = None
) -> Role:
    """The role of the bearer key; 401 without a valid one. Every key is compared
    (in constant time), so timing does not tell which key nearly matched."""
    if authorization is None or not authorization.startswith("Bearer "):
        raise HTTPException(
            401,
            "missing bearer key: send Authorization: Bearer <key>",
            headers={"WWW-Authenticate": "Bearer"},
        )
    digest = hash_key(authorization[len("Bearer ") :].strip())
    role: Role | None = None
    for known, r in request.app.state.keys:
        if hmac.compare_digest(known, digest) and role is None:
            role = r
    if role is None:
        raise HTTPException(401, "unknown key", headers={"WWW-Authenticate": "Bearer"})
    limit = request.app.state.settings.rate_limit_per_s
    if limit > 0:
        _rate_limit(request.app.state.rates, digest, limit)
    return role


async def _writer(role: Annotated[Role, Depends(_caller)]) -> Role:
    """An operator key: read-only keys get 403 on writes."""
    if role != "operator":
        raise HTTPException(403, "this key is read-only")
    return role


Reader = Annotated[Role, Depends(_caller)]
Writer = Annotated[Role, Depends(_writer)]


_ERROR_WHY = {
    401: "no valid bearer key",
    403: "a read-only key on a write",
    404: "no such task or robot",
    409: "the task has ended, or the Idempotency-Key was used with another body",
    413: "the request body is over the limit",
    429: "too many requests for this key (see Retry-After)",
}


def _link_tasks(schema: dict[str, Any]) -> None:
    """OpenAPI links from a created task to what can be asked about it, so clients
    and stateful fuzzers can follow them."""
    paths = schema["paths"]
    task = {"task_id": "$response.body#/id"}
    targets = {
        "GetTask": ("/v1/tasks/{task_id}", "get"),
        "TaskEvents": ("/v1/tasks/{task_id}/events", "get"),
        "TaskAllocation": ("/v1/tasks/{task_id}/allocation", "get"),
        "CancelTask": ("/v1/tasks/{task_id}/cancel", "post"),
    }
    links = {
        name: {"operationId": paths[path][verb]["operationId"], "parameters": task}
        for name, (path, verb) in targets.items()
    }
    paths["/v1/tasks"]["post"]["responses"]["201"]["links"] = links


_MAX_ID = 2**63 - 1  # the largest id a database integer column holds


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for error statuses, all with the :class:`ErrorOut` body."""
    return {c: {"model": ErrorOut, "description": _ERROR_WHY[c]} for c in codes}


def _methods_at(app: FastAPI, scope: Any) -> set[str]:
    """Every method some route accepts at the request's path."""
    methods: set[str] = set()
    for route in app.router.routes:
        match, _ = route.matches({**scope, "method": "GET"})
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
        for m in ("POST", "PUT", "DELETE", "PATCH"):
            match, _ = route.matches({**scope, "method": m})
            if match == Match.FULL:
                methods.add(m)
    if "GET" in methods:
        methods.add("HEAD")
    return methods


def _count_states(runtime: Runtime) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in runtime.snapshot.robots:
        counts[r.state] = counts.get(r.state, 0) + 1
    return counts


def _rate_limit(
    rates: dict[str, tuple[float, float]], digest: str, per_s: float
) -> None:
    """A token bucket per key: ``per_s`` requests a second, bursts of that many."""
    import time as _t

    now = _t.monotonic()
    tokens, last = rates.get(digest, (per_s, now))
    tokens = min(per_s, tokens + (now - last) * per_s)
    if tokens < 1.0:
        rates[digest] = (tokens, now)
        raise HTTPException(
            429, "too many requests for this key", headers={"Retry-After": "1"}
        )
    rates[digest] = (tokens - 1.0, now)

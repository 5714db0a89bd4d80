"""``create_app(settings)`` builds the database, the runtime and the app from the
routers; nothing connects at import.

Every ``/v1`` route needs ``Authorization: Bearer <key>``; read-only keys may not
write. A task is committed before 201 is answered, then handed to the runtime.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

import scenarios
from allocation import DispatcherParams
from app.api import events, fleet, layout, ops, robots, tasks, webhooks
from app.api.errors import error_docs, install_handlers
from app.api.middleware import BodyLimit, RequestTimer
from app.api.ratelimit import RateLimiter
from app.db import create_engine_for, session_factory, write_lock
from app.metrics import ServiceMetrics
from app.migrate import upgrade
from app.runtime import Runtime
from app.service import Admission, TaskService
from app.settings import Settings
from app.webhooks import DeliveryPolicy, DeliveryWorker, Subscriptions
from sim import Scenario, load_scenario
from sim.executor import ExecutorParams

__all__ = ["create_app", "load_service_scenario"]

log = logging.getLogger("dispatcher.api")


def load_service_scenario(name_or_path: str) -> Scenario:
    """A shipped scenario by name, or a scenario file."""
    p = Path(name_or_path)
    if not p.exists() and name_or_path in scenarios.names():
        p = scenarios.path(name_or_path)
    return load_scenario(p)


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
    lock = write_lock(engine)
    subscriptions = Subscriptions()
    subscriptions.load(engine)
    scenario = scenario or load_service_scenario(settings.scenario)
    metrics = ServiceMetrics()
    runtime = Runtime(
        scenario,
        engine,
        DispatcherParams(
            urgent_threshold=settings.urgent_threshold,
            batch_period_s=settings.batch_period_s,
            method=settings.method,
            objective=settings.objective,
            time_budget_s=settings.time_budget_s,
            replan_queued=settings.replan_queued,
        ),
        settings.control_rate_hz,
        settings.speed,
        settings.retry_budget,
        threaded=threaded,
        event_retention=settings.event_retention,
        metrics=metrics,
        lock=lock,
        subscriptions=subscriptions,
        executor=ExecutorParams(traffic=settings.traffic),
    )
    metrics.bind(
        lambda: float(runtime.snapshot.pool),
        lambda: fleet.count_states(runtime),
        lambda: runtime.tick_s[-1] if runtime.tick_s else 0.0,
        lambda: {
            r.id: r.battery.soc
            for r in runtime.snapshot.robots
            if r.battery is not None
        },
    )
    service = TaskService(
        runtime,
        lock,
        metrics,
        subscriptions,
        Admission(settings.max_open_tasks, settings.max_batch),
    )
    worker = (
        DeliveryWorker(
            engine,
            lock,
            DeliveryPolicy(
                timeout_s=settings.webhook_timeout_s,
                max_attempts=settings.webhook_max_attempts,
                base_s=settings.webhook_retry_base_s,
                max_s=settings.webhook_retry_max_s,
                allowed=settings.webhook_destinations(),
            ),
            on_result=metrics.webhook_result,
        )
        if settings.webhooks
        else None
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime.start()
        if worker is not None and threaded:
            worker.start()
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
            if worker is not None:
                worker.stop()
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
        responses=error_docs(401, 403, 413, 429),
    )
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = session_factory(engine)
    app.state.metrics = metrics
    app.state.keys = settings.keys()
    app.state.rates = RateLimiter(settings.rate_limit_per_s)
    app.state.service = service
    app.state.subscriptions = subscriptions
    app.state.write_lock = lock
    app.state.webhook_worker = worker
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key"],
        )
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(RequestTimer, metrics=metrics)  # outermost: all of it
    install_handlers(app)
    for module in (tasks, robots, fleet, layout, webhooks, events, ops):
        app.include_router(module.router)

    def openapi() -> dict[str, Any]:
        """The generated schema, with the event stream's events described."""
        if app.openapi_schema is None:
            schema = FastAPI.openapi(app)
            ok = schema["paths"]["/v1/events"]["get"]["responses"]["200"]
            ok["content"] = {"text/event-stream": {"schema": events.SSE_EVENT}}
            _link_tasks(schema)
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
    return app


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

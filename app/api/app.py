"""``create_app(settings)`` builds the database, the runtime and the app from the
routers; nothing connects at import.

Every ``/v1`` route needs ``Authorization: Bearer <key>``; read-only keys may not
write. A task is committed before 201 is answered, then handed to the runtime.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import (
    AbstractAsyncContextManager,
    AbstractContextManager,
    asynccontextmanager,
)
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from sqlalchemy.engine import Engine

import scenarios
from allocation import DispatcherParams
from app.api import events, fleet, layout, ops, robots, tasks, webhooks
from app.api.errors import error_docs, install_handlers
from app.api.middleware import BodyLimit, RequestTimer
from app.api.ratelimit import RateLimiter
from app.db import create_engine_for, session_factory, write_lock
from app.drivers import Vda5050Drivers
from app.ha import Node
from app.lease import Fence, Lease, instance_name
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


@dataclass
class _Service:
    """The parts ``create_app`` wires, in the order it builds them."""

    settings: Settings
    engine: Engine
    lock: AbstractContextManager[Any]
    scenario: Scenario
    metrics: ServiceMetrics
    subscriptions: Subscriptions
    runtime: Runtime
    service: TaskService
    worker: DeliveryWorker | None
    node: Node
    drivers: Vda5050Drivers | None


def create_app(
    settings: Settings | None = None,
    threaded: bool = True,
    scenario: Scenario | None = None,
) -> FastAPI:
    """The service: migrations applied, runtime built (started with the app unless
    ``threaded`` is False: then tests drive it with ``app.state.runtime.advance``).

    The wiring order: settings, database, runtime, services, the app with its
    state, middleware and routers; the dashboard starts with the app."""
    settings = settings or Settings()
    instance = instance_name()
    engine, lock = _database(settings, instance)
    subscriptions = Subscriptions()
    subscriptions.load(engine)
    scenario = scenario or load_service_scenario(settings.scenario)
    metrics = ServiceMetrics()
    shared = engine.dialect.name == "postgresql"  # several instances may share it
    lease = Lease(engine, instance, settings.lease_ttl_s) if shared else None
    runtime = _runtime(
        settings, engine, lock, scenario, metrics, subscriptions, threaded, lease
    )
    drivers = None
    if any(r.driver is not None for r in scenario.robots):
        drivers = Vda5050Drivers(runtime, scenario, settings, metrics)
        runtime.attach(drivers)
    service = TaskService(
        runtime,
        lock,
        metrics,
        subscriptions,
        Admission(settings.max_open_tasks, settings.max_batch),
        shared=shared,
    )
    node = Node(
        engine,
        runtime,
        instance,
        lease,
        settings.lease_renew_s,
        metrics,
        subscriptions,
        apply=service.apply_commands,
    )
    node.join()
    parts = _Service(
        settings,
        engine,
        lock,
        scenario,
        metrics,
        subscriptions,
        runtime,
        service,
        _webhook_worker(settings, engine, lock, metrics, runtime.fence, node),
        node,
        drivers,
    )
    app = FastAPI(
        title="Warehouse dispatcher",
        version="0.1.0",
        description=(
            "Pick-and-drop tasks for a robot fleet: allocation by Contract-Net and "
            "Tabu search, team carries in rigid formation. Every /v1 route needs "
            "`Authorization: Bearer <key>`."
        ),
        lifespan=_lifespan(parts, threaded),
        responses=error_docs(401, 403, 413, 429),
    )
    _state(app, parts)
    _middleware(app, settings, metrics)
    _routers(app)
    return app


def _database(
    settings: Settings, instance: str
) -> tuple[Engine, AbstractContextManager[Any]]:
    """The database at its newest schema, and the lock its writers share."""
    upgrade(settings.database_url)
    engine = create_engine_for(settings.database_url, application_name=instance)
    return engine, write_lock(engine)


def _runtime(
    settings: Settings,
    engine: Engine,
    lock: AbstractContextManager[Any],
    scenario: Scenario,
    metrics: ServiceMetrics,
    subscriptions: Subscriptions,
    threaded: bool,
    lease: Lease | None = None,
) -> Runtime:
    """The simulation and its dispatcher as the settings ask, and the metrics that
    read from it."""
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
            queue_move_gain=settings.queue_move_gain,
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
        fence=Fence(lease),
        active=False,  # the node activates it while this instance leads
        snapshot_rate_hz=settings.snapshot_rate_hz,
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
    return runtime


def _webhook_worker(
    settings: Settings,
    engine: Engine,
    lock: AbstractContextManager[Any],
    metrics: ServiceMetrics,
    fence: Fence,
    node: Node,
) -> DeliveryWorker | None:
    """What delivers webhooks, None when they are turned off."""
    if not settings.webhooks:
        return None
    return DeliveryWorker(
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
        fence=fence,
        may_send=lambda: node.is_leader,
    )


def _lifespan(
    parts: _Service, threaded: bool
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Start the runtime, the webhook worker and the dashboard with the app; stop
    them, newest first, when it ends."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        parts.runtime.start()
        if parts.drivers is not None:
            parts.drivers.start()
        if threaded:
            parts.node.start()
        if parts.worker is not None and threaded:
            parts.worker.start()
        dashboard = _dashboard(parts)
        app.state.dashboard = dashboard
        try:
            yield
        finally:
            if dashboard is not None:
                dashboard.stop()
            if parts.worker is not None:
                parts.worker.stop()
            parts.node.stop()
            if parts.drivers is not None:
                parts.drivers.stop()
            parts.runtime.stop()
            parts.node.release()  # after the runtime stored what it held
            parts.engine.dispose()

    return lifespan


def _dashboard(parts: _Service) -> Any:
    """The operators' page, started, when the settings ask for it."""
    settings = parts.settings
    if not settings.dashboard:
        return None
    from app.dashboard import Dashboard  # viser loads only when it is used

    dashboard = Dashboard(
        parts.runtime,
        parts.service,
        parts.scenario,
        settings.dashboard_host,
        settings.dashboard_port,
        settings.dashboard_rate_hz,
        role=lambda: _role_line(parts.node),
    )
    dashboard.start()
    print(f"Dashboard: {dashboard.url}  (local only, no authentication)")
    sys.stdout.flush()
    return dashboard


def _role_line(node: Node) -> str:
    """The dashboard's line on this instance, where several share the database."""
    if node.lease is None:
        return ""
    if node.is_leader:
        return f"**Leader** ({node.instance})"
    return (
        f"**Standby** ({node.instance}): the fleet as leader {node.leader or '?'} "
        f"stored it {node.snapshot_age_s():.1f} s ago"
    )


def _state(app: FastAPI, parts: _Service) -> None:
    """What the routes' dependencies take from the app (``app.api.deps``)."""
    app.state.runtime = parts.runtime
    app.state.settings = parts.settings
    app.state.engine = parts.engine
    app.state.sessions = session_factory(parts.engine)
    app.state.metrics = parts.metrics
    app.state.keys = parts.settings.keys()
    app.state.rates = RateLimiter(parts.settings.rate_limit_per_s)
    app.state.service = parts.service
    app.state.subscriptions = parts.subscriptions
    app.state.write_lock = parts.lock
    app.state.webhook_worker = parts.worker
    app.state.node = parts.node
    app.state.drivers = parts.drivers
    app.state.dashboard = None


def _middleware(app: FastAPI, settings: Settings, metrics: ServiceMetrics) -> None:
    """CORS where origins are set, the body limit, the request timer outermost."""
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


def _routers(app: FastAPI) -> None:
    """Every route, and the OpenAPI schema with the event stream described."""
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

"""The service's tables (SQLAlchemy 2.0) and how to open the database.

Tasks, their labels, every event (the history and the stream clients resume from),
allocation decisions, robots' last known state, idempotency keys, and webhook
subscriptions with their delivery outbox and attempts. The schema is
owned by Alembic (``migrations/``); ``create_engine_for`` only connects.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager, nullcontext
from datetime import UTC, datetime
from typing import Any, ClassVar, cast

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Table,
    Text,
    TypeDecorator,
    UniqueConstraint,
    create_engine,
    event,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, sessionmaker
from sqlalchemy.sql.expression import false

__all__ = [
    "AttemptRow",
    "Base",
    "CommandRow",
    "DecisionRow",
    "DeliveryRow",
    "EventRow",
    "IdempotencyRow",
    "LeaseRow",
    "RobotRow",
    "SnapshotRow",
    "TaskLabelRow",
    "TaskRow",
    "WebhookRow",
    "create_engine_for",
    "now_utc",
    "session_factory",
    "table",
    "write_lock",
]


def now_utc() -> datetime:
    """Timestamps are stored in UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC timestamps on every backend (SQLite keeps none)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> Any:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value

    def process_result_value(self, value: Any, dialect: Any) -> datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value  # type: ignore[no-any-return]


class Base(DeclarativeBase):
    """Declarative base of the service's tables."""

    type_annotation_map: ClassVar[dict[Any, Any]] = {datetime: UTCDateTime()}


class TaskRow(Base):
    """A task as accepted, and where it stands."""

    __tablename__ = "tasks"

    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    phase: Mapped[str | None] = mapped_column(String(16))
    pickup_x: Mapped[float] = mapped_column(Float)
    pickup_y: Mapped[float] = mapped_column(Float)
    dropoff_x: Mapped[float] = mapped_column(Float)
    dropoff_y: Mapped[float] = mapped_column(Float)
    pickup_location: Mapped[str | None] = mapped_column(String(64))
    dropoff_location: Mapped[str | None] = mapped_column(String(64))
    dropoff_heading: Mapped[float | None] = mapped_column(Float)
    robots_required: Mapped[int] = mapped_column(Integer)
    priority: Mapped[int] = mapped_column(Integer)
    formation: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    assign_to: Mapped[list[str] | None] = mapped_column(JSON)
    labels: Mapped[dict[str, str]] = mapped_column(JSON, default=dict)
    robots: Mapped[list[str]] = mapped_column(JSON, default=list)
    reason: Mapped[str] = mapped_column(Text, default="")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    load_x: Mapped[float | None] = mapped_column(Float)
    load_y: Mapped[float | None] = mapped_column(Float)
    load_heading: Mapped[float | None] = mapped_column(Float)
    estimated_s: Mapped[float | None] = mapped_column(Float)
    actual_s: Mapped[float | None] = mapped_column(Float)
    deadline_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    at_risk: Mapped[bool] = mapped_column(
        Boolean, default=False, server_default=false()
    )
    lateness_s: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    assigned_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class TaskLabelRow(Base):
    """One free key-value label of a task (the WMS's order, say), for filtering."""

    __tablename__ = "task_labels"
    __table_args__ = (Index("ix_task_labels_key_value", "key", "value"),)

    task_seq: Mapped[int] = mapped_column(
        ForeignKey("tasks.seq", ondelete="CASCADE"), primary_key=True
    )
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class EventRow(Base):
    """Every change of a task, robot or team; ``id`` orders the event stream."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime())
    sim_time: Mapped[float] = mapped_column(Float)
    kind: Mapped[str] = mapped_column(String(32))
    task_id: Mapped[str | None] = mapped_column(String(64), index=True)
    robot_id: Mapped[str | None] = mapped_column(String(64), index=True)
    data: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class DecisionRow(Base):
    """An allocation decision about a task: level, method, costs, and why."""

    __tablename__ = "decisions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    task_id: Mapped[str] = mapped_column(String(64), index=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime())
    level: Mapped[int] = mapped_column(Integer)
    method: Mapped[str] = mapped_column(String(16))
    robots: Mapped[list[str]] = mapped_column(JSON)
    reason: Mapped[str] = mapped_column(Text)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)


class RobotRow(Base):
    """A robot's last stored pose and state (where it resumes after a restart)."""

    __tablename__ = "robots"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    theta: Mapped[float] = mapped_column(Float)
    state: Mapped[str] = mapped_column(String(16))
    online: Mapped[bool] = mapped_column(Boolean, default=True)
    task_id: Mapped[str | None] = mapped_column(String(64))
    soc: Mapped[float | None] = mapped_column(Float)  # None: no battery model
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime())


class IdempotencyRow(Base):
    """An ``Idempotency-Key`` and the task it created (same key, same task)."""

    __tablename__ = "idempotency_keys"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    request_hash: Mapped[str] = mapped_column(String(64))
    task_id: Mapped[str] = mapped_column(String(64))
    task_ids: Mapped[list[str] | None] = mapped_column(JSON)  # a batch's, in order
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())


class WebhookRow(Base):
    """A webhook subscription. The secret signs deliveries, so it is kept as given
    (a hash could not sign); it is never returned by the API nor logged."""

    __tablename__ = "webhooks"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    url: Mapped[str] = mapped_column(Text)
    events: Mapped[list[str]] = mapped_column(JSON)
    secret: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class DeliveryRow(Base):
    """One event to deliver to one subscription: the durable outbox. Written in the
    transaction of the change it reports; delivered in ``id`` order per webhook."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (
        Index("ix_webhook_deliveries_due", "status", "webhook_id", "id"),
        UniqueConstraint("webhook_id", "event_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    webhook_id: Mapped[str] = mapped_column(String(32))
    event_id: Mapped[str] = mapped_column(String(40))
    type: Mapped[str] = mapped_column(String(32))
    body: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    status: Mapped[str] = mapped_column(String(16))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[datetime] = mapped_column(UTCDateTime())
    delivered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class AttemptRow(Base):
    """One try at a delivery: the receiver's status code, or the error."""

    __tablename__ = "webhook_attempts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    delivery_id: Mapped[int] = mapped_column(Integer, index=True)
    webhook_id: Mapped[str] = mapped_column(String(32), index=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime())
    status_code: Mapped[int | None] = mapped_column(Integer)
    error: Mapped[str] = mapped_column(Text, default="")
    duration_ms: Mapped[float] = mapped_column(Float)


class LeaseRow(Base):
    """Who runs the floor: the leader's lease, on the database's clock. ``epoch``
    rises with every new holder and fences the writes of any earlier one."""

    __tablename__ = "leader_lease"

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    holder: Mapped[str] = mapped_column(String(128))
    epoch: Mapped[int] = mapped_column(Integer)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime())
    acquired_at: Mapped[datetime] = mapped_column(UTCDateTime())


class CommandRow(Base):
    """A write any instance took for the runtime (a task to admit, a cancel, a robot
    out of service): the leader applies each once, oldest first."""

    __tablename__ = "commands"
    __table_args__ = (Index("ix_commands_pending", "done_at", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    done_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class SnapshotRow(Base):
    """The leader's last fleet snapshot, for standbys to serve robots and fleet."""

    __tablename__ = "fleet_snapshots"

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    holder: Mapped[str] = mapped_column(String(128))
    epoch: Mapped[int] = mapped_column(Integer)
    at: Mapped[datetime] = mapped_column(UTCDateTime())
    body: Mapped[dict[str, Any]] = mapped_column(JSON)


def create_engine_for(url: str, application_name: str | None = None) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys.
    PostgreSQL sessions carry ``application_name`` (the instance, in the lease), so
    a successor can end a hung holder's sessions."""
    if url.startswith("sqlite"):
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": 30}
        )

        @event.listens_for(engine, "connect")
        def _pragmas(conn: Any, _record: Any) -> None:
            cur = conn.cursor()
            if ":memory:" not in url:
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url[len("postgresql://") :]
    # a session left idle inside a transaction (a process hung by SIGSTOP) is ended
    # by the server, so the locks it held cannot keep a standby from taking over
    args: dict[str, Any] = {
        "options": f"-c idle_in_transaction_session_timeout={IDLE_TX_MS}"
    }
    if application_name:
        args["application_name"] = application_name[:63]
    return create_engine(url, pool_pre_ping=True, connect_args=args)


IDLE_TX_MS = 3000
"""How long PostgreSQL lets a session sit idle inside a transaction."""


def table(model: type[Base]) -> Table:
    """The Core table of a model (for compiled-once bulk statements)."""
    return cast(Table, model.__table__)


def write_lock(engine: Engine) -> AbstractContextManager[Any]:
    """What a writer holds around its transaction: SQLite has one writer at a time,
    and threads that queue here wait less than on its sleeping busy handler."""
    return threading.Lock() if engine.dialect.name == "sqlite" else nullcontext()


def session_factory(engine: Engine) -> sessionmaker[Any]:
    """Sessions that keep loaded rows usable after commit."""
    return sessionmaker(engine, expire_on_commit=False)

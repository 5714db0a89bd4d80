"""The API's request and response bodies (pydantic), with examples for /docs."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    field_validator,
    model_validator,
)

from app.webhooks import EventType
from sim.scenario import Formation, LocationKind, TaskFields

__all__ = [
    "AttemptOut",
    "BatchIn",
    "BatchOut",
    "DeliveryOut",
    "DriverOut",
    "ErrorOut",
    "EstimateOut",
    "FormationIn",
    "LayoutOut",
    "LocationRef",
    "Point",
    "PointOut",
    "RobotOut",
    "TaskIn",
    "TaskOut",
    "TaskPage",
    "WebhookIn",
    "WebhookOut",
]

Status = Literal["queued", "assigned", "in_progress", "completed", "failed", "canceled"]
Phase = Literal["to_pickup", "gathering", "forming", "carrying"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Point(_Strict):
    """A point on the map, metres from its lower-left corner."""

    x: float
    y: float


class LocationRef(_Strict):
    """A named place of the layout (``GET /v1/layout`` lists them)."""

    location: Annotated[str, Field(min_length=1, max_length=64)]


def _end_kind(value: Any) -> str:
    if isinstance(value, LocationRef) or (
        isinstance(value, dict) and "location" in value
    ):
        return "LocationRef"
    return "Point"


TaskEnd = Annotated[
    Annotated[Point, Tag("Point")] | Annotated[LocationRef, Tag("LocationRef")],
    Discriminator(_end_kind),
]
"""A task's pickup or dropoff: ``{"x", "y"}``, or ``{"location": name}``."""

UNION_TAGS = frozenset({"Point", "LocationRef"})
"""Tags pydantic puts in an error's ``loc`` for :data:`TaskEnd`; clients are shown
the field's own path without them (:func:`clean_loc`)."""


def clean_loc(loc: Sequence[str | int]) -> list[str | int]:
    """An error location without union tags: ``body.pickup.y``."""
    return [part for part in loc if part not in UNION_TAGS]


class PointOut(BaseModel):
    """A point, and the place's name where the task gave one."""

    x: float
    y: float
    location: str | None = None


class FormationIn(Formation):
    """A team's shape: a regular polygon of side ``spacing`` (two robots: a line),
    or one mounting point per robot; graph ``minimal`` (2n-3 edges) by default."""

    spacing: Annotated[float, Field(gt=0, le=20)] | None = None


class TaskIn(TaskFields):
    """A pick-and-drop task as a WMS posts it.

    Its fields are checked as a scenario file's tasks are; the API adds its points
    as objects, a bound on what one request may ask for, the robots to use and
    labels.
    """

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "pickup": {"x": 46.0, "y": 2.0},
                    "dropoff": {"x": 22.4, "y": 13.1},
                    "priority": 50,
                    "labels": {"order": "SO-1042"},
                },
                {
                    "pickup": {"location": "dock-3"},
                    "dropoff": {"location": "rack0-16-north"},
                },
                {
                    "pickup": {"x": 12.2, "y": 6.5},
                    "dropoff": {"x": 48.3, "y": 5.3},
                    "dropoff_heading": 1.5708,
                    "robots_required": 3,
                    "formation": {"spacing": 2.0},
                    "priority": 90,
                },
                {
                    "pickup": {"location": "dock-1"},
                    "dropoff": {"location": "rack0-3-south"},
                    "deadline_in_s": 600,
                },
            ]
        },
    )

    pickup: TaskEnd
    dropoff: TaskEnd
    robots_required: Annotated[int, Field(ge=1, le=64)] = 1
    formation: FormationIn | None = None
    assign_to: Annotated[list[str], Field(max_length=64)] | None = None
    labels: dict[
        Annotated[str, Field(max_length=64)], Annotated[str, Field(max_length=256)]
    ] = Field(default_factory=dict, max_length=32)
    deadline_at: AwareDatetime | None = Field(
        None, description="When the task should be done (RFC 3339, with a zone)."
    )
    deadline_in_s: (
        Annotated[float, Field(gt=0, le=7 * 86400, allow_inf_nan=False)] | None
    ) = Field(None, description="Or: seconds from now it should be done in.")

    @field_validator("deadline_at")
    @classmethod
    def _in_utc(cls, value: datetime | None) -> datetime | None:
        if value is None:
            return None
        try:
            return value.astimezone(UTC)
        except OverflowError:
            raise ValueError("is out of range") from None

    @model_validator(mode="after")
    def _one_deadline(self) -> TaskIn:
        if self.deadline_at is not None and self.deadline_in_s is not None:
            raise ValueError("give deadline_at or deadline_in_s, not both")
        return self

    @model_validator(mode="after")
    def _assignees(self) -> TaskIn:
        if self.assign_to is not None:
            if len(set(self.assign_to)) != len(self.assign_to):
                raise ValueError("assign_to: names a robot twice")
            if len(self.assign_to) != self.robots_required:
                raise ValueError(
                    f"assign_to: names {len(self.assign_to)} robots but "
                    f"robots_required is {self.robots_required}"
                )
        return self


class TaskOut(BaseModel):
    """A task and where it stands."""

    id: str
    status: Status
    phase: Phase | None
    pickup: PointOut
    dropoff: PointOut
    dropoff_heading: float | None
    robots_required: int
    priority: int
    formation: dict[str, Any] | None
    assign_to: list[str] | None
    labels: dict[str, str]
    robots: list[str]
    reason: str
    attempts: int
    created_at: datetime
    assigned_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    estimated_duration_s: float | None
    actual_duration_s: float | None
    deadline_at: datetime | None = None
    at_risk: bool = Field(
        False, description="Its estimated end is past its deadline (task.at_risk)."
    )
    lateness_s: float | None = Field(
        None, description="How late it ended, in simulated seconds (0: on time)."
    )


class TaskPage(BaseModel):
    """A page of tasks; pass ``next_cursor`` as ``cursor`` for the next one."""

    items: list[TaskOut]
    next_cursor: str | None


class EventOut(BaseModel):
    """One recorded change."""

    id: int
    at: datetime
    sim_time: float
    kind: str
    task_id: str | None
    robot_id: str | None
    data: dict[str, Any]


class DecisionOut(BaseModel):
    """An allocation decision about a task: level (0 named by the client, 1 urgent
    auction, 2 batch), method, the robots chosen, the costs, and why."""

    at: datetime
    level: int
    method: str
    robots: list[str]
    reason: str
    data: dict[str, Any]


class AllocationOut(BaseModel):
    """Every decision taken about a task, newest last."""

    task_id: str
    decisions: list[DecisionOut]


class EstimateOut(BaseModel):
    """What a task would cost and when it would finish, not booked."""

    robots: list[str]
    start_in_s: float
    duration_s: float
    finish_in_s: float
    travel_s: float


class BatteryOut(BaseModel):
    """A robot's charge: ``soc`` in [0, 1], charging or not, and the minutes it
    could drive on what is left (at its driving power)."""

    soc: float
    charging: bool
    range_min: float


class DriverOut(BaseModel):
    """Who drives a real robot: a VDA 5050 vehicle on the broker."""

    kind: Literal["vda5050"]
    manufacturer: str
    serial_number: str


class RobotOut(BaseModel):
    """A robot's pose, state, task and queue, and its battery (None where the
    warehouse has no battery model)."""

    id: str
    x: float
    y: float
    theta: float
    state: str
    online: bool
    task: str | None
    queue: list[str]
    stage: str
    battery: BatteryOut | None = None
    driver: DriverOut | None = None
    connection: Literal["ONLINE", "OFFLINE", "CONNECTIONBROKEN"] | None = Field(
        default=None,
        description="A VDA 5050 vehicle's connection as it last reported it "
        "(OFFLINE until it does); None for a simulated robot.",
    )


class TeamOut(BaseModel):
    """A running team."""

    task: str
    robots: list[str]
    edges: list[tuple[int, int]]
    stage: str
    max_interdistance_error_m: float | None
    heading_error_rad: float | None


class FleetOut(BaseModel):
    """The fleet at a glance."""

    sim_time_s: float
    robots_by_state: dict[str, int]
    tasks_by_status: dict[str, int]
    queue_depth: int
    teams: int
    allocation: dict[str, Any]
    snapshot_age_s: float = Field(
        0.0,
        description="How old the fleet view is: 0 on the leader; on a standby, the "
        "age of the snapshot the leader last stored",
    )


class ErrorItem(BaseModel):
    """One problem with a request: where (``loc``), what (``msg``), its kind."""

    loc: list[str | int]
    msg: str
    type: str


class ErrorOut(BaseModel):
    """Every 4xx body: a sentence, or the problems each naming its field."""

    detail: str | list[ErrorItem]


class BatchIn(_Strict):
    """Tasks to accept together: all of them, or none (``max_batch`` at most)."""

    tasks: Annotated[list[TaskIn], Field(min_length=1)]


class BatchOut(BaseModel):
    """The tasks a batch created, in its order."""

    tasks: list[TaskOut]


class WebhookIn(_Strict):
    """A subscription: where to POST (http or https), which events, and the secret
    that signs them (kept, never shown again)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "url": "https://wms.example.com/hooks/dispatcher",
                    "events": ["task.completed", "task.failed"],
                    "secret": "whsec-change-me-0123456789",
                }
            ]
        },
    )

    url: Annotated[str, Field(min_length=1, max_length=2048)]
    events: Annotated[list[EventType], Field(min_length=1, max_length=32)]
    secret: Annotated[str, Field(min_length=16, max_length=256)]

    @model_validator(mode="after")
    def _unique(self) -> WebhookIn:
        if len(set(self.events)) != len(self.events):
            raise ValueError("events: names an event type twice")
        return self


class WebhookOut(BaseModel):
    """A subscription, without its secret."""

    id: str
    url: str
    events: list[str]
    created_at: datetime


class AttemptOut(BaseModel):
    """One try at a delivery: the receiver's status code, or what went wrong."""

    at: datetime
    status_code: int | None
    error: str
    duration_ms: float


class DeliveryOut(BaseModel):
    """One event sent (or to be sent) to a subscription, with every attempt."""

    id: int
    event_id: str
    type: str
    status: Literal["pending", "delivered", "failed", "canceled"]
    created_at: datetime
    next_attempt_at: datetime | None
    delivered_at: datetime | None
    attempts: list[AttemptOut]


class MapOut(BaseModel):
    """The known map: size (m), grid resolution (m), racks
    ``[x_min, y_min, x_max, y_max]``."""

    width: float
    height: float
    resolution: float
    racks: list[tuple[float, float, float, float]]


class PlaceOut(BaseModel):
    """A named place a task may use as pickup or dropoff."""

    name: str
    kind: LocationKind
    x: float
    y: float


class HomeOut(BaseModel):
    """A robot's home pose (where the scenario starts it), axle centre and heading."""

    id: str
    x: float
    y: float
    theta: float


class ChargerOut(BaseModel):
    """A charger: where, whether in service, and the robot booked on it."""

    name: str
    x: float
    y: float
    in_service: bool
    robot: str | None


class LayoutOut(BaseModel):
    """What a client needs to draw the warehouse and pick valid points."""

    name: str
    map: MapOut
    places: list[PlaceOut]
    robots: list[HomeOut]
    robot_model: dict[str, Any]

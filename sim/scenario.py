"""Scenario files (shared scenario-format.md): parsing and structural validation.

Geometry (is a point free and reachable?) is checked by
:class:`sim.warehouse.Warehouse`; this module only guarantees a well-formed document,
with errors that name the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from sim.errors import ScenarioError

__all__ = [
    "LOCATION_KINDS",
    "BatterySpec",
    "BoxObstacle",
    "CircleObstacle",
    "DriverSpec",
    "Event",
    "Formation",
    "Location",
    "LocationKind",
    "MapSpec",
    "RobotModel",
    "RobotSpec",
    "Scenario",
    "TaskFields",
    "TaskSpec",
    "load_scenario",
    "parse_scenario",
]

Point = tuple[float, float]
Pose = tuple[float, float, float]
Positive = Annotated[float, Field(gt=0)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class OneWay(_Strict):
    """A one-way lane: in ``rect`` ``[x_min, y_min, x_max, y_max]`` planned traffic
    moves only along ``direction`` (or across it), never against it."""

    rect: tuple[float, float, float, float]
    direction: Literal["+x", "-x", "+y", "-y"]

    @property
    def step(self) -> tuple[int, int]:
        """The direction as a grid step."""
        sign = 1 if self.direction[0] == "+" else -1
        return (sign, 0) if self.direction[1] == "x" else (0, sign)


class MapSpec(_Strict):
    """The known map: size, grid resolution, racks ``[x_min, y_min, x_max, y_max]``,
    one-way lanes."""

    width: Positive
    height: Positive
    resolution: Positive = 0.25
    racks: list[tuple[float, float, float, float]] = Field(default_factory=list)
    one_way: list[OneWay] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> MapSpec:
        if self.resolution > min(self.width, self.height):
            raise ValueError("resolution must not exceed the map's width or height")
        for k, (x0, y0, x1, y1) in enumerate(self.racks):
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"racks[{k}] needs x_min < x_max and y_min < y_max")
            if x0 < 0 or y0 < 0 or x1 > self.width or y1 > self.height:
                raise ValueError(f"racks[{k}] extends beyond the map")
        for k, lane in enumerate(self.one_way):
            x0, y0, x1, y1 = lane.rect
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"one_way[{k}] needs x_min < x_max and y_min < y_max")
            if x0 < 0 or y0 < 0 or x1 > self.width or y1 > self.height:
                raise ValueError(f"one_way[{k}] extends beyond the map")
        return self


class CircleObstacle(_Strict):
    """An unmapped round obstacle."""

    type: Literal["circle"]
    center: Point
    radius: Positive


class BoxObstacle(_Strict):
    """An unmapped rectangular obstacle, ``size`` = (length along yaw, width)."""

    type: Literal["box"]
    center: Point
    size: tuple[Positive, Positive]
    yaw: float = 0.0


Obstacle = Annotated[CircleObstacle | BoxObstacle, Field(discriminator="type")]


class BatterySpec(_Strict):
    """A robot's battery (Wh) and what it draws (W): standing, driving, and driving
    with a whole load on its back; what a charger puts in (W)."""

    capacity_wh: Positive
    idle_w: Annotated[float, Field(ge=0)]
    moving_w: Annotated[float, Field(ge=0)]
    carrying_w: Annotated[float, Field(ge=0)]
    charge_w: Positive

    @model_validator(mode="after")
    def _order(self) -> BatterySpec:
        if not self.idle_w <= self.moving_w <= self.carrying_w:
            raise ValueError("battery: needs idle_w <= moving_w <= carrying_w")
        return self


class RobotModel(_Strict):
    """Differential-drive parameters (thesis Fig. 2.1, Eq. 2.52); Husky defaults.
    ``battery`` None: batteries never run down (the thesis' case)."""

    wheel_radius: Positive = 0.165
    wheel_base: Positive = 0.555
    offset: Positive = 0.2
    max_wheel_speed: Positive = 6.0
    radius: Positive = 0.5
    battery: BatterySpec | None = None

    @property
    def max_speed(self) -> float:
        """Top linear speed of the axle centre in m/s (both wheels at their limit)."""
        return self.wheel_radius * self.max_wheel_speed


TopicLevel = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[^/$+#]+$")]
"""A name that is one MQTT topic level: no ``/``, ``$``, ``+`` or ``#``."""


class DriverSpec(_Strict):
    """Who drives a robot: ``vda5050``, a vehicle on the MQTT broker known by its
    manufacturer and serial number (each one topic level; the serial only
    ``A-Z a-z 0-9 _ . : -``). Without a driver the robot is simulated."""

    kind: Literal["vda5050"]
    manufacturer: TopicLevel
    serial_number: Annotated[
        str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:\-]+$")
    ]


class RobotSpec(_Strict):
    """A robot, its starting pose ``[x, y, theta]`` of the axle centre, and its state
    of charge at start (0 to 1; used only with a ``robot_model.battery``); a
    ``driver`` if it is a real vehicle, not simulated."""

    id: Annotated[str, Field(min_length=1, max_length=64)]
    pose: Pose
    battery: Annotated[float, Field(ge=0, le=1)] = 1.0
    driver: DriverSpec | None = None


class Formation(_Strict):
    """Team shape: a regular polygon of side ``spacing``, or explicit mount offsets."""

    spacing: Positive | None = None
    offsets: list[Point] | None = None
    graph: Literal["complete", "minimal"] | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> Formation:
        if self.spacing is not None and self.offsets is not None:
            raise ValueError("give either spacing or offsets, not both")
        return self


class TaskFields(_Strict):
    """A task's fields that scenario files and the service's API share, validated
    in one place: heading, team size, priority and shape, and that they agree."""

    dropoff_heading: float | None = None
    robots_required: Annotated[int, Field(ge=1)] = 1
    priority: Annotated[int, Field(ge=0, le=100)] = 50
    formation: Formation | None = None

    @field_validator("priority", "robots_required", mode="before")
    @classmethod
    def _integers(cls, value: Any) -> Any:
        if isinstance(value, float | bool):
            raise ValueError("must be an integer")
        return value

    @model_validator(mode="after")
    def _check_formation(self) -> TaskFields:
        f = self.formation
        if (
            f is not None
            and f.offsets is not None
            and len(f.offsets) != self.robots_required
        ):
            raise ValueError(
                f"formation.offsets has {len(f.offsets)} points but robots_required is "
                f"{self.robots_required}"
            )
        return self


class TaskSpec(TaskFields):
    """A pick-and-drop task as the scenario file states it. A file may name a place
    instead of a point (``"pickup": "dock-3"``): the scenario puts the place's point
    in ``pickup`` and keeps its name in ``pickup_location``."""

    id: Annotated[str, Field(min_length=1, max_length=64)]
    pickup: Point
    dropoff: Point
    release_time: Annotated[float, Field(ge=0)] = 0.0
    deadline: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    pickup_location: str | None = None
    dropoff_location: str | None = None

    @model_validator(mode="after")
    def _deadline_after_release(self) -> TaskSpec:
        if self.deadline is not None and self.deadline <= self.release_time:
            raise ValueError(
                f"deadline {self.deadline:g} s is not after the release time "
                f"{self.release_time:g} s: it would be in the past"
            )
        return self


LocationKind = Literal["dock", "station", "rack_face", "charger", "parking", "spot"]
LOCATION_KINDS: tuple[str, ...] = get_args(LocationKind)


class Location(_Strict):
    """A named place on the floor (docks, stations, rack faces, chargers, parking,
    floor spots for team loads): a free, reachable point tasks may name.
    ``station_type`` is what a VDA 5050 vehicle's pick or drop there is told
    (default: the service's setting)."""

    name: Annotated[str, Field(min_length=1, max_length=64)]
    kind: LocationKind
    x: float
    y: float
    station_type: Annotated[str, Field(min_length=1, max_length=64)] | None = None

    @property
    def point(self) -> Point:
        """Where it is (m)."""
        return (self.x, self.y)


class Event(_Strict):
    """A fault or maintenance event: a robot going offline or back online, or a
    charger (a ``charger`` location, by name) taken out of service or back."""

    time: Annotated[float, Field(ge=0)]
    type: Literal["offline", "online", "charger_offline", "charger_online"]
    robot: str | None = None
    charger: str | None = None

    @model_validator(mode="after")
    def _subject(self) -> Event:
        if self.type.startswith("charger_"):
            if self.charger is None:
                raise ValueError(f"a {self.type} event needs a charger")
        elif self.robot is None:
            raise ValueError(f"an {self.type} event needs a robot")
        return self


class Scenario(_Strict):
    """A whole scenario document (shared scenario-format.md)."""

    name: Annotated[str, Field(min_length=1)]
    map: MapSpec
    obstacles: list[Obstacle] = Field(default_factory=list)
    robot_model: RobotModel = Field(default_factory=RobotModel)
    robots: Annotated[list[RobotSpec], Field(min_length=1)]
    tasks: list[TaskSpec] = Field(default_factory=list)
    events: list[Event] = Field(default_factory=list)
    locations: list[Location] = Field(default_factory=list)

    @model_validator(mode="before")
    @classmethod
    def _places_by_name(cls, data: Any) -> Any:
        """Tasks that name a place get its point, and keep the name."""
        if not isinstance(data, dict) or not isinstance(data.get("tasks"), list):
            return data
        places = {
            loc.get("name"): [loc.get("x"), loc.get("y")]
            for loc in data.get("locations") or []
            if isinstance(loc, dict)
        }
        tasks = []
        for k, task in enumerate(data["tasks"]):
            if isinstance(task, dict):
                task = dict(task)
                for end in ("pickup", "dropoff"):
                    name = task.get(end)
                    if isinstance(name, str):
                        if name not in places:
                            raise ValueError(
                                f"tasks[{k}].{end}: unknown location {name!r}"
                            )
                        task[end] = places[name]
                        task[f"{end}_location"] = name
            tasks.append(task)
        return {**data, "tasks": tasks}

    def location(self, name: str) -> Location | None:
        """The place called ``name``, or None."""
        return next((loc for loc in self.locations if loc.name == name), None)

    @model_validator(mode="after")
    def _check_ids(self) -> Scenario:
        _unique([r.id for r in self.robots], "robots")
        vehicles: dict[tuple[str, str], str] = {}
        for k, r in enumerate(self.robots):
            if r.driver is None:
                continue
            key = (r.driver.manufacturer, r.driver.serial_number)
            if key in vehicles:
                raise ValueError(
                    f"robots[{k}].driver: vehicle {key[0]}/{key[1]} already drives "
                    f"robot {vehicles[key]!r}"
                )
            vehicles[key] = r.id
        _unique([t.id for t in self.tasks], "tasks")
        _unique([loc.name for loc in self.locations], "locations", "name")
        for k, loc in enumerate(self.locations):
            if not (0 <= loc.x <= self.map.width and 0 <= loc.y <= self.map.height):
                raise ValueError(
                    f"locations[{k}] {loc.name!r} ({loc.x:g}, {loc.y:g}) is off the map"
                )
        known = {r.id for r in self.robots}
        chargers = {loc.name for loc in self.locations if loc.kind == "charger"}
        for k, e in enumerate(self.events):
            if e.robot is not None and e.robot not in known:
                raise ValueError(f"events[{k}].robot: unknown robot {e.robot!r}")
            if e.charger is not None and e.charger not in chargers:
                raise ValueError(f"events[{k}].charger: no charger {e.charger!r}")
        for k, r in enumerate(self.robots):
            x, y, _ = r.pose
            if not (0 <= x <= self.map.width and 0 <= y <= self.map.height):
                raise ValueError(f"robots[{k}].pose ({x:g}, {y:g}) is off the map")
        return self


def _unique(ids: list[str], what: str, key: str = "id") -> None:
    seen: set[str] = set()
    for k, i in enumerate(ids):
        if i in seen:
            raise ValueError(f"{what}[{k}].{key}: duplicate {key} {i!r}")
        seen.add(i)


def _field_path(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("circle", "box", "function-after[_one_shape(), Formation]"):
            continue  # discriminator / validator tags pydantic puts in the path
        else:
            out += f".{part}" if out else str(part)
    return out


def parse_scenario(data: Any, source: str = "scenario") -> Scenario:
    """Validate a decoded JSON document; :class:`ScenarioError` names each bad field."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            field = _field_path(tuple(err["loc"]))
            msg = err["msg"].removeprefix("Value error, ")
            problems.append((field, msg))
        raise ScenarioError(source, problems) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; any failure is a :class:`ScenarioError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(
            str(p), [("", f"cannot read file: {exc.strerror}")]
        ) from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError) as exc:
        raise ScenarioError(str(p), [("", f"not valid JSON: {exc}")]) from None
    return parse_scenario(data, str(p))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")

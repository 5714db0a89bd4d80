"""The panels that act: post a task, take a robot out of service or back, set the
simulation's speed. Each goes through :class:`app.service.TaskService` or the
runtime's own setters, as the API does, and shows what came back."""

from __future__ import annotations

from typing import Any

import viser
from pydantic import ValidationError

from app.errors import ServiceError
from app.runtime import Runtime, Snapshot
from app.schemas import TaskIn
from app.service import TaskService, describe_error
from sim import Scenario

__all__ = [
    "COORDINATES",
    "SPEED_SLIDER_MAX",
    "RobotControls",
    "SimulationControls",
    "TaskForm",
    "post",
]

COORDINATES = "(coordinates below)"
"""The form's place dropdowns: this entry means the point typed under it."""

SPEED_SLIDER_MAX = 20.0
"""The speed slider's top, raised to the service's speed when that is higher."""


def _end(place: str, point: tuple[float, float]) -> dict[str, Any]:
    """A task end as the API takes it: the chosen place, else the typed point."""
    if place != COORDINATES:
        return {"location": place}
    return {"x": float(point[0]), "y": float(point[1])}


def post(service: TaskService, body: dict[str, Any]) -> str:
    """Submit ``body`` as the API would; the panel's message, errors named."""
    try:
        task, _ = service.submit(TaskIn.model_validate(body))
    except (ValidationError, ServiceError) as exc:
        return "**Rejected**\n\n" + describe_error(exc).replace("\n", "\n\n")
    return f"**Posted** `{task.id}` ({task.status}, priority {task.priority})"


class TaskForm:
    """The "Post a task" folder: ends by place name or coordinates, team size and
    spacing, priority."""

    def __init__(
        self, gui: viser.GuiApi, service: TaskService, scenario: Scenario
    ) -> None:
        self.service = service
        with gui.add_folder("Post a task", expand_by_default=False):
            places = [COORDINATES, *(p.name for p in scenario.locations)]
            self.dd_pickup = gui.add_dropdown("Pickup place", places)
            self.in_pickup = gui.add_vector2("Pickup (m)", (2.0, 2.0), step=0.1)
            self.dd_dropoff = gui.add_dropdown("Dropoff place", places)
            self.in_dropoff = gui.add_vector2("Dropoff (m)", (10.0, 2.0), step=0.1)
            self.in_heading = gui.add_text("Dropoff heading (rad)", "")
            self.in_robots = gui.add_number("Robots required", 1, min=1, max=64, step=1)
            self.in_spacing = gui.add_number("Team spacing (m)", 2.0, min=0.1, step=0.1)
            self.in_priority = gui.add_slider("Priority", 0, 100, 1, 50)
            self.bt_post = gui.add_button("Post task")
            self.md_post = gui.add_markdown("")
            self.bt_post.on_click(lambda _: self.post_form())

    def body(self) -> dict[str, Any]:
        """The task the form describes, as an API body."""
        body: dict[str, Any] = {
            "pickup": _end(self.dd_pickup.value, self.in_pickup.value),
            "dropoff": _end(self.dd_dropoff.value, self.in_dropoff.value),
            "robots_required": int(self.in_robots.value),
            "priority": int(self.in_priority.value),
        }
        heading = self.in_heading.value.strip()
        if heading:
            body["dropoff_heading"] = heading  # pydantic names it if it is no number
        if body["robots_required"] > 1:
            body["formation"] = {"spacing": float(self.in_spacing.value)}
        return body

    def post(self, body: dict[str, Any]) -> str:
        """Submit ``body`` as the API would; the message, errors named."""
        return post(self.service, body)

    def post_form(self) -> None:
        """The form's button: post what it describes, show the answer."""
        self.md_post.content = self.post(self.body())


class RobotControls:
    """The "Robot" folder: one robot's state, and taking it offline or back."""

    def __init__(self, gui: viser.GuiApi, service: TaskService, snap: Snapshot) -> None:
        self.service = service
        with gui.add_folder("Robot", expand_by_default=False):
            ids = [r.id for r in snap.robots]
            self.dd_robot = gui.add_dropdown("Robot", ids, initial_value=ids[0])
            self.md_robot = gui.add_markdown("")
            self.bt_offline = gui.add_button("Take offline", color="red")
            self.bt_online = gui.add_button("Bring online", color="green")
            self.bt_offline.on_click(lambda _: self._button(False))
            self.bt_online.on_click(lambda _: self._button(True))

    def maintenance(self, online: bool, robot_id: str | None = None) -> str:
        """Take the selected robot (or ``robot_id``) offline or back, through the
        service; the panel's message."""
        rid = robot_id or str(self.dd_robot.value)
        try:
            robot = self.service.set_online(rid, online)
        except ServiceError as exc:
            msg = f"**Refused**: {describe_error(exc)}"
        except Exception as exc:  # the runtime did not answer in time
            msg = f"**Refused**: {exc}"
        else:
            msg = f"`{robot.id}` is now **{robot.state}**"
        self.md_robot.content = msg
        return msg

    def _button(self, online: bool) -> None:
        self.maintenance(online)

    def draw(self, snap: Snapshot) -> None:
        """The selected robot's state, unless a refusal is being shown."""
        robot = snap.robot(str(self.dd_robot.value))
        if robot is not None and not self.md_robot.content.startswith("**Refused"):
            text = (
                f"`{robot.id}`: {robot.state}, stage {robot.stage}, "
                f"task {robot.task or '-'}, queue {len(robot.queue)}"
            )
            if robot.driver is not None:
                d = robot.driver
                text += (
                    f"; VDA 5050 vehicle {d['manufacturer']}/{d['serial_number']}, "
                    f"**{robot.connection or 'OFFLINE'}**"
                )
            self.md_robot.content = text


class SimulationControls:
    """The "Simulation" folder: speed (times real time) and pause."""

    def __init__(self, gui: viser.GuiApi, runtime: Runtime) -> None:
        self.runtime = runtime
        with gui.add_folder("Simulation", expand_by_default=False):
            top = max(SPEED_SLIDER_MAX, runtime.speed)
            self.in_speed = gui.add_slider(
                "Speed (x real time)",
                min(0.25, runtime.speed),
                top,
                0.25,
                runtime.speed,
            )
            self.cb_pause = gui.add_checkbox("Pause", runtime.paused)
            self.in_speed.on_update(lambda _: self._set_speed())
            self.cb_pause.on_update(lambda _: self._set_pause())

    def _set_speed(self) -> None:
        self.runtime.speed = float(self.in_speed.value)

    def _set_pause(self) -> None:
        self.runtime.paused = bool(self.cb_pause.value)

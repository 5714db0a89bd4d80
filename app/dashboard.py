"""The operator's dashboard: a viser page served from the service's process.

It reads the runtime's immutable snapshots from its own thread, at its own rate, and
never touches the simulation: posting a task or taking a robot offline goes through
:class:`app.service.TaskService`, the API's own code. The static map (floor, racks,
unmapped obstacles) is sent once; each frame then sends one batched mesh for all
robots, one line node for the paths and one for formation edges, one point cloud for
task markers, and a mesh per carried load, all inside ``server.atomic()``.

Access: viser has no authentication, so the page is kept local. It binds to
127.0.0.1 unless ``dashboard_allow_remote`` is set, its share button is hidden and
share-tunnel requests are refused. Reach it from elsewhere through an SSH tunnel.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
from pydantic import ValidationError
from sqlalchemy import select

from app.db import TaskRow, session_factory
from app.errors import ServiceError
from app.runtime import RobotView, Runtime, Snapshot, TeamView
from app.schemas import TaskIn
from app.service import TaskService, describe_error
from sim import BoxObstacle, Scenario

__all__ = [
    "STAGE_COLORS",
    "Dashboard",
    "TeamHistory",
    "fleet_markdown",
    "prism",
    "robot_colors",
    "robot_instances",
]

log = logging.getLogger("dispatcher.dashboard")

# what a robot is doing, by its stage; saturated and apart so a screenshot can tell
STAGE_COLORS: dict[str, tuple[int, int, int]] = {
    "idle": (120, 144, 156),
    "aside": (255, 214, 0),
    "to_pickup": (33, 120, 243),
    "carrying": (0, 200, 83),
    "gathering": (170, 0, 255),
    "S1": (255, 109, 0),
    "S2": (0, 184, 212),
    "offline": (213, 0, 0),
}
_BUSY = (33, 120, 243)
PATH_COLOR = (84, 110, 122)
PICKUP_COLOR = (0, 137, 123)
DROPOFF_COLOR = (194, 24, 91)
LABELS_UP_TO = 20  # robots; larger fleets start with labels off
_NO_SHADOW: dict[str, Any] = {"cast_shadow": False, "receive_shadow": False}
_BODY_H = 0.35  # robot body height (m)
_LOAD_Z = 0.55  # underside of a carried load


def prism(outline: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism over a convex, counter-clockwise outline ``(K, 2)``: vertices
    and triangles for a mesh."""
    k = len(outline)
    bottom = np.column_stack([outline, np.full(k, z0)])
    top = np.column_stack([outline, np.full(k, z1)])
    vertices = np.vstack([bottom, top]).astype(np.float32)
    faces = []
    for i in range(1, k - 1):
        faces.append((0, i + 1, i))  # bottom, facing down
        faces.append((k, k + i, k + i + 1))  # top, facing up
    for i in range(k):
        j = (i + 1) % k
        faces.append((i, j, k + j))
        faces.append((i, k + j, k + i))
    return vertices, np.asarray(faces, dtype=np.uint32)


def _circle(radius: float, sides: int = 20) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def robot_mesh(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A disc body with a wedge on its nose (+x), so the heading shows from above."""
    body_v, body_f = prism(_circle(radius), 0.0, _BODY_H)
    nose = np.array(
        [
            [radius * 0.35, -radius * 0.45],
            [radius * 1.15, 0.0],
            [radius * 0.35, radius * 0.45],
        ]
    )
    nose_v, nose_f = prism(nose, _BODY_H, _BODY_H + 0.08)
    return (
        np.vstack([body_v, nose_v]),
        np.vstack([body_f, nose_f + len(body_v)]).astype(np.uint32),
    )


def yaw_wxyz(theta: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, 4)`` (w, x, y, z) of rotations by ``theta`` about +z."""
    half = np.asarray(theta, dtype=float) / 2.0
    out = np.zeros((len(half), 4), dtype=np.float32)
    out[:, 0] = np.cos(half)
    out[:, 3] = np.sin(half)
    return out


def robot_colors(robots: Sequence[RobotView], by_charge: bool = False) -> np.ndarray:
    """One colour per robot ``(N, 3)`` by what it is doing (:data:`STAGE_COLORS`),
    or, ``by_charge``, from red (empty) to green (full), charging ones blue."""
    if by_charge:
        out = []
        for r in robots:
            if r.battery is None:
                out.append(STAGE_COLORS.get(r.stage if r.online else "offline", _BUSY))
            elif r.battery.charging:
                out.append(CHARGING_COLOR)
            else:
                s = min(max(r.battery.soc, 0.0), 1.0)
                out.append((int(220 * (1 - s)), int(200 * s), 40))
        return np.array(out, dtype=np.uint8).reshape(-1, 3)
    return np.array(
        [STAGE_COLORS.get(r.stage if r.online else "offline", _BUSY) for r in robots],
        dtype=np.uint8,
    ).reshape(-1, 3)


CHARGING_COLOR = (30, 120, 255)
"""Robots on a charger, coloured by charge."""


def robot_instances(
    robots: Sequence[RobotView], by_charge: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``(N, 3)``, orientations ``(N, 4)`` and colours of the robots."""
    pose = np.array([(r.x, r.y, r.theta) for r in robots], dtype=float).reshape(-1, 3)
    positions = np.column_stack([pose[:, :2], np.zeros(len(pose))]).astype(np.float32)
    return positions, yaw_wxyz(pose[:, 2]), robot_colors(robots, by_charge)


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def fleet_markdown(snap: Snapshot) -> str:
    """The fleet summary: robots by state, tasks by status, queue depth, clock."""
    states = collections.Counter(r.state for r in snap.robots)
    statuses = dict(sorted(snap.tasks_by_status.items()))
    lines = [
        f"**Robots by state** ({len(snap.robots)}): "
        + ", ".join(f"{k} {v}" for k, v in sorted(states.items())),
        "",
        "**Tasks by status**: "
        + (", ".join(f"{k} {v}" for k, v in statuses.items()) or "none yet"),
        "",
        f"**Queue depth**: {snap.pool} &nbsp; **Teams**: {len(snap.teams)} "
        f"&nbsp; **Sim time**: {snap.time:.1f} s",
    ]
    charged = [r for r in snap.robots if r.battery is not None]
    if charged:
        low = min(charged, key=lambda r: r.battery.soc if r.battery else 1.0)
        assert low.battery is not None
        charging = sum(1 for r in charged if r.battery and r.battery.charging)
        lines += [
            "",
            f"**Charging**: {charging} &nbsp; **Lowest charge**: {low.id} "
            f"{low.battery.soc:.0%}",
        ]
    return "\n".join(lines)


def _due(row: TaskRow) -> str:
    """A task's deadline as the table shows it: late by how much, at risk, or the
    time it is due (UTC)."""
    if row.deadline_at is None:
        return ""
    if row.lateness_s:
        return f"**late** {row.lateness_s:.0f} s"
    if row.at_risk:
        return f"**at risk** ({row.deadline_at:%H:%M:%S})"
    return f"{row.deadline_at:%H:%M:%S}"


def tasks_markdown(rows: Sequence[TaskRow]) -> str:
    """Recent tasks, newest first: id, status, phase, priority, robots, and
    deadline (late or at risk in bold). A task at risk or late is listed first."""
    if not rows:
        return "No tasks yet."
    flagged = [r for r in rows if r.at_risk or r.lateness_s]
    rest = [r for r in rows if not (r.at_risk or r.lateness_s)]
    return _table(
        ("task", "status", "phase", "prio", "robots", "due"),
        (
            (
                r.id if len(r.id) <= 12 else r.id[:12] + "…",
                r.status,
                r.phase or "",
                r.priority,
                ", ".join(r.robots or []) or "-",
                _due(r),
            )
            for r in flagged + rest
        ),
    )


def allocation_markdown(alloc: dict[str, Any], by_method: dict[str, int]) -> str:
    """The last allocation decision and how many batches each method won."""
    if not alloc:
        return "No allocation yet."
    level = {0: "direct", 1: "level 1 (urgent, CNP)", 2: "level 2 (batch)"}
    lines = [
        f"**Last**: {alloc.get('method', '?')}, "
        f"{level.get(alloc.get('level', -1), alloc.get('level'))}",
        f"**Compute**: {1000 * float(alloc.get('compute_s') or 0.0):.1f} ms "
        f"&nbsp; **Objective**: {float(alloc.get('objective_s') or 0.0):.1f} s",
        f"**Why**: {alloc.get('reason') or '-'}",
    ]
    if by_method:
        lines.append(
            "**Decisions seen**: "
            + ", ".join(f"{k} {v}" for k, v in sorted(by_method.items()))
        )
    return "\n\n".join(lines)


@dataclass
class TeamHistory:
    """Inter-distance errors per edge and the heading error of one team over time,
    for the live plot (thesis Figs. 2.21 and 2.23)."""

    edges: tuple[tuple[int, int], ...]
    limit: int = 3000
    time: collections.deque[float] = field(default_factory=collections.deque)
    errors: collections.deque[tuple[float, ...]] = field(
        default_factory=collections.deque
    )
    heading: collections.deque[float] = field(default_factory=collections.deque)
    stage: collections.deque[int] = field(default_factory=collections.deque)
    last_stage: str = ""

    def add(self, t: float, team: TeamView) -> None:
        """One sample, if the team reported errors for all its edges."""
        if len(team.errors) != len(self.edges) or (self.time and t <= self.time[-1]):
            return
        self.time.append(t)
        self.errors.append(team.errors)
        self.heading.append(team.heading_error or 0.0)
        self.stage.append(2 if team.stage == "S2" else 1)
        self.last_stage = team.stage
        if len(self.time) > self.limit:
            for d in (self.time, self.errors, self.heading, self.stage):
                d.popleft()

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(time, error per edge in mm..., heading error in mrad, stage)``."""
        t = np.fromiter(self.time, float, len(self.time))
        err = np.asarray(self.errors, dtype=float).reshape(len(t), len(self.edges))
        cols = [err[:, k] * 1000.0 for k in range(len(self.edges))]
        return (
            t,
            *cols,
            np.fromiter(self.heading, float, len(t)) * 1000.0,
            np.fromiter(self.stage, float, len(t)),
        )


class _LocalViser(viser.ViserServer):
    """A viser server that never opens a public share tunnel."""

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning("dashboard share link refused: the dashboard stays local")
        return None


@dataclass
class _Load:
    """A carried load drawn as a slab under the team, rigid in the team's frame."""

    handle: Any
    anchor: float  # bearing of member 0 -> member 1 when the load was made


class Dashboard:
    """The live page. ``start`` serves it and runs the frame thread; ``frame`` draws
    one update (tests and the benchmark call it directly)."""

    def __init__(
        self,
        runtime: Runtime,
        service: TaskService,
        scenario: Scenario,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 10.0,
    ) -> None:
        self.runtime = runtime
        self.service = service
        self.scenario = scenario
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.cb_charge: Any = None  # the "colour by charge" box, once the page is built
        self.sessions = session_factory(runtime.engine)
        self.server: viser.ViserServer | None = None
        self.frames = 0
        self.frame_s: collections.deque[float] = collections.deque(maxlen=1000)
        self.histories: dict[str, TeamHistory] = {}
        self.by_method: collections.Counter[str] = collections.Counter()
        self._last_alloc: tuple[Any, ...] | None = None
        self._stop = threading.Event()
        self._frame_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loads: dict[str, _Load] = {}
        self._labels: dict[str, Any] = {}
        self._lines: dict[str, Any] = {}
        self._last_paths: Any = None
        self._sensed: frozenset[int] = frozenset()
        self._obstacles: list[Any] = []
        self._plot: Any = None
        self._plot_key: tuple[str, int] | None = None
        self._markers_of: Any = None  # the open-task tally the markers show
        self._robots_sent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- life cycle ----------------------------------------------------------

    @property
    def url(self) -> str:
        """Where the page is."""
        return f"http://{self.host}:{self.port}"

    def start(self) -> None:
        """Serve the page and draw at ``rate_hz`` in a background thread."""
        self.server = _LocalViser(
            host=self.host, port=self.port, label="Warehouse dispatcher", verbose=False
        )
        self.port = self.server.get_port()
        self._build()
        self._thread = threading.Thread(
            target=self._loop, name="dashboard", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop drawing and close the server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_at = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.frame()
            except Exception:  # a drawing bug must not take the service down
                log.exception("dashboard frame failed")
            next_at += period
            delay = next_at - time.perf_counter()
            if delay < -1.0:
                next_at = time.perf_counter()
            self._stop.wait(max(0.0, delay))

    # -- the page ------------------------------------------------------------

    def _build(self) -> None:
        server = self.server
        assert server is not None
        server.gui.configure_theme(
            titlebar_content=None,
            control_width="large",
            show_share_button=False,
            brand_color=(0, 120, 200),
        )
        m = self.scenario.map
        # from above and a little south, the map's centre right of the panel
        server.initial_camera.position = (
            0.6 * m.width,
            0.05 * m.height,
            0.7 * max(m.width, m.height),
        )
        server.initial_camera.look_at = (0.6 * m.width, 0.5 * m.height, 0.0)
        # shadows are the costliest part of a frame in a software-rendered browser
        server.scene.configure_default_lights(True, cast_shadow=False)
        self._build_map()
        radius = self.scenario.robot_model.radius
        self._robot_v, self._robot_f = robot_mesh(radius)
        self._draw_robots(self.runtime.snapshot, first=True)
        self._build_panels()

    def _build_map(self) -> None:
        assert self.server is not None
        scene = self.server.scene
        m = self.scenario.map
        # a plain slab and a 5 m line grid: cheaper to draw than a shader grid
        scene.add_box(
            "/floor",
            color=(236, 236, 230),
            dimensions=(m.width, m.height, 0.02),
            position=(m.width / 2, m.height / 2, -0.02),
            material="toon3",
            **_NO_SHADOW,
        )
        xs = np.arange(5.0, m.width, 5.0)
        ys = np.arange(5.0, m.height, 5.0)
        grid = [((x, 0.0, 0.0), (x, m.height, 0.0)) for x in xs] + [
            ((0.0, y, 0.0), (m.width, y, 0.0)) for y in ys
        ]
        if grid:
            scene.add_line_segments(
                "/map/grid",
                np.asarray(grid, dtype=np.float32),
                (200, 200, 195),
                thickness=1.0,
                thickness_units="screen",
            )
        corners = np.array(
            [[0, 0, 0], [m.width, 0, 0], [m.width, m.height, 0], [0, m.height, 0]],
            dtype=np.float32,
        )
        outline = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
        scene.add_line_segments("/map/outline", outline, (40, 40, 40), thickness=0.12)
        if m.racks:  # one draw call for every rack
            racks = np.asarray(m.racks, dtype=np.float32).reshape(-1, 4)
            unit_v, unit_f = prism(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), 0, 1)
            n = len(racks)
            scene.add_batched_meshes_simple(
                "/map/racks",
                unit_v,
                unit_f,
                batched_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (n, 1)),
                batched_positions=np.column_stack([racks[:, :2], np.zeros(n)]),
                batched_scales=np.column_stack(
                    [
                        racks[:, 2] - racks[:, 0],
                        racks[:, 3] - racks[:, 1],
                        np.full(n, 1.2),
                    ]
                ),
                batched_colors=(141, 110, 99),
                material="toon3",
                lod="off",
                **_NO_SHADOW,
            )
        for k, ob in enumerate(self.scenario.obstacles):
            if isinstance(ob, BoxObstacle):
                w, h = ob.size
                shape = np.array(
                    [[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]
                )
                c, s = math.cos(ob.yaw), math.sin(ob.yaw)
                shape = shape @ np.array([[c, s], [-s, c]])
            else:
                shape = _circle(ob.radius)
            v, f = prism(shape + np.asarray(ob.center), 0.0, 0.7)
            self._obstacles.append(
                scene.add_mesh_simple(
                    f"/obstacles/{k}",
                    v,
                    f,
                    color=(255, 160, 0),
                    opacity=0.35,
                    flat_shading=True,
                    **_NO_SHADOW,
                )
            )

    def _build_panels(self) -> None:
        assert self.server is not None
        gui = self.server.gui
        with gui.add_folder("Fleet"):
            self.md_fleet = gui.add_markdown(fleet_markdown(self.runtime.snapshot))
            # a label is one message per move: on by default for small fleets only
            self.cb_labels = gui.add_checkbox(
                "Robot labels", len(self.runtime.snapshot.robots) <= LABELS_UP_TO
            )
            self.cb_paths = gui.add_checkbox("Planned paths", True)
            self.cb_charge = gui.add_checkbox("Colour by charge", False)
        with gui.add_folder("Recent tasks"):
            self.md_tasks = gui.add_markdown("No tasks yet.")
        with gui.add_folder("Post a task", expand_by_default=False):
            places = [COORDINATES, *(p.name for p in self.scenario.locations)]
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
        with gui.add_folder("Robot", expand_by_default=False):
            ids = [r.id for r in self.runtime.snapshot.robots]
            self.dd_robot = gui.add_dropdown("Robot", ids, initial_value=ids[0])
            self.md_robot = gui.add_markdown("")
            self.bt_offline = gui.add_button("Take offline", color="red")
            self.bt_online = gui.add_button("Bring online", color="green")
            self.bt_offline.on_click(lambda _: self._maintenance(False))
            self.bt_online.on_click(lambda _: self._maintenance(True))
        with gui.add_folder("Simulation", expand_by_default=False):
            top = max(SPEED_SLIDER_MAX, self.runtime.speed)
            self.in_speed = gui.add_slider(
                "Speed (x real time)",
                min(0.25, self.runtime.speed),
                top,
                0.25,
                self.runtime.speed,
            )
            self.cb_pause = gui.add_checkbox("Pause", self.runtime.paused)
            self.in_speed.on_update(lambda _: self._set_speed())
            self.cb_pause.on_update(lambda _: self._set_pause())
        with gui.add_folder("Allocation", expand_by_default=False):
            self.md_alloc = gui.add_markdown("No allocation yet.")
        with gui.add_folder("Team plot"):
            self.dd_team = gui.add_dropdown("Team", ["(none yet)"])
            self.md_team = gui.add_markdown(
                "Inter-distance error per edge (mm), "
                "heading error (mrad), stage (1 = S1, 2 = S2)."
            )
            self._plot_folder = gui.add_folder("plot", expand_by_default=True)

    # -- actions -------------------------------------------------------------

    def form_body(self) -> dict[str, Any]:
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
        """Submit ``body`` as the API would; the panel's message, errors named."""
        try:
            task, _ = self.service.submit(TaskIn.model_validate(body))
        except (ValidationError, ServiceError) as exc:
            return "**Rejected**\n\n" + describe_error(exc).replace("\n", "\n\n")
        return f"**Posted** `{task.id}` ({task.status}, priority {task.priority})"

    def post_form(self) -> None:
        """The form's button."""
        self.md_post.content = self.post(self.form_body())

    def maintenance(self, online: bool, robot_id: str | None = None) -> str:
        """Take the selected robot offline or back, through the service."""
        rid = robot_id or str(self.dd_robot.value)
        try:
            robot = self.service.set_online(rid, online)
        except ServiceError as exc:
            msg = f"**Refused**: {describe_error(exc)}"
        except Exception as exc:  # the runtime did not answer in time
            msg = f"**Refused**: {exc}"
        else:
            msg = f"`{robot.id}` is now **{robot.state}**"
        if self.server is not None:
            self.md_robot.content = msg
        return msg

    def _maintenance(self, online: bool) -> None:
        self.maintenance(online)

    def _set_speed(self) -> None:
        self.runtime.speed = float(self.in_speed.value)

    def _set_pause(self) -> None:
        self.runtime.paused = bool(self.cb_pause.value)

    # -- drawing -------------------------------------------------------------

    def frame(self) -> None:
        """Draw the latest snapshot: the scene every frame, panels less often. Safe to
        call beside the frame thread: frames are drawn one at a time."""
        with self._frame_lock:
            self._frame()

    def _frame(self) -> None:
        if self.server is None:
            return
        t0 = time.perf_counter()
        snap = self.runtime.snapshot
        for team in snap.teams:
            hist = self.histories.get(team.task)
            if hist is None:
                hist = self.histories[team.task] = TeamHistory(team.edges)
                while len(self.histories) > 20:
                    self.histories.pop(next(iter(self.histories)))
            hist.add(snap.time, team)
        with self.server.atomic():
            self._draw_robots(snap)
            self._draw_paths(snap)
            self._draw_teams(snap)
            self._draw_markers(snap)
            self._draw_obstacles(snap)
            if self.frames % 2 == 0:  # labels at half the frame rate
                self._draw_labels(snap)
        if self.frames % 5 == 0:
            self._draw_panels(snap)
        if self.frames % 10 == 0:
            self._draw_tasks()
        self.frames += 1
        self.frame_s.append(time.perf_counter() - t0)

    def _draw_robots(self, snap: Snapshot, first: bool = False) -> None:
        assert self.server is not None
        by_charge = self.cb_charge is not None and bool(self.cb_charge.value)
        positions, wxyzs, colors = robot_instances(snap.robots, by_charge)
        if first:
            self._robots = self.server.scene.add_batched_meshes_simple(
                "/robots",
                self._robot_v,
                self._robot_f,
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_colors=colors,
                material="toon3",
                lod="off",
                **_NO_SHADOW,
            )
            self._robots_sent = (positions, wxyzs, colors)
            return
        # only what changed goes out: each property set is a message to every client
        last = self._robots_sent
        if last is None or not np.array_equal(last[0], positions):
            self._robots.batched_positions = positions
        if last is None or not np.array_equal(last[1], wxyzs):
            self._robots.batched_wxyzs = wxyzs
        if last is None or not np.array_equal(last[2], colors):
            self._robots.batched_colors = colors
        self._robots_sent = (positions, wxyzs, colors)

    def _segments(
        self,
        name: str,
        segs: list[np.ndarray],
        color: tuple[int, int, int],
        z: float,
        thickness: float,
        visible: bool = True,
    ) -> None:
        """One line node for many segments; its points are updated in place while
        their count stays the same, the node is re-sent only when it changes."""
        assert self.server is not None
        if not segs or not visible:
            pts = np.zeros((1, 2, 3), dtype=np.float32)
            visible = False
        else:
            xy = np.concatenate(segs).reshape(-1, 2, 2)
            pts = np.concatenate([xy, np.full((*xy.shape[:2], 1), z)], axis=2).astype(
                np.float32
            )
        handle = self._lines.get(name)
        if handle is not None and handle.points.shape == pts.shape:
            if visible and not np.array_equal(handle.points, pts):
                handle.points = pts
            if handle.visible != visible:
                handle.visible = visible
            return
        self._lines[name] = self.server.scene.add_line_segments(
            name,
            pts,
            color,
            thickness=thickness,
            thickness_units="screen",
            visible=visible,
        )

    def _draw_paths(self, snap: Snapshot) -> None:
        show = bool(self.cb_paths.value)
        key = (show, snap.paths)
        if key == self._last_paths:
            return
        self._last_paths = key
        segs = []
        for path in snap.paths.values():
            p = np.asarray(path, dtype=float)
            if len(p) >= 2:
                segs.append(np.stack([p[:-1], p[1:]], axis=1))
        self._segments("/paths", segs, PATH_COLOR, 0.03, 2.0, show)

    def _draw_teams(self, snap: Snapshot) -> None:
        assert self.server is not None
        where = {r.id: (r.x, r.y) for r in snap.robots}
        segs = []
        carrying = set()
        for team in snap.teams:
            pts = np.array([where[m] for m in team.robots if m in where])
            if len(pts) != len(team.robots):
                continue
            if team.edges:
                e = np.asarray(team.edges, dtype=int)
                segs.append(np.stack([pts[e[:, 0]], pts[e[:, 1]]], axis=1))
            if self._carrying(snap, team):
                carrying.add(team.task)
                self._draw_load(team.task, pts)
        self._segments("/teams/edges", segs, (33, 33, 33), _BODY_H + 0.1, 3.0)
        for tid in list(self._loads):
            if tid not in carrying:
                self._loads.pop(tid).handle.remove()

    @staticmethod
    def _carrying(snap: Snapshot, team: TeamView) -> bool:
        robot = snap.robot(team.robots[0])
        return robot is not None and robot.task == team.task and team.stage == "S2"

    def _draw_load(self, tid: str, pts: np.ndarray) -> None:
        assert self.server is not None
        centre = pts.mean(axis=0)
        d = pts[1] - pts[0]
        bearing = math.atan2(d[1], d[0])
        load = self._loads.get(tid)
        if load is None:
            rel = pts - centre
            if len(pts) >= 3:
                order = np.argsort(np.arctan2(rel[:, 1], rel[:, 0]))
                outline = rel[order] * 1.15
            else:  # two robots: a bar along the pair
                u = d / max(float(np.hypot(*d)), 1e-9)
                n = np.array([-u[1], u[0]]) * 0.4
                a, b = rel[0] * 1.15, rel[1] * 1.15
                outline = np.array([a - n, b - n, b + n, a + n])
                if np.cross(outline[1] - outline[0], outline[2] - outline[1]) < 0:
                    outline = outline[::-1]
            v, f = prism(outline, _LOAD_Z, _LOAD_Z + 0.15)
            handle = self.server.scene.add_mesh_simple(
                f"/loads/{tid}",
                v,
                f,
                color=(121, 85, 72),
                material="toon3",
                **_NO_SHADOW,
            )
            load = self._loads[tid] = _Load(handle, bearing)
        load.handle.position = (float(centre[0]), float(centre[1]), 0.0)
        load.handle.wxyz = tuple(yaw_wxyz(np.array([bearing - load.anchor]))[0])

    def _draw_markers(self, snap: Snapshot) -> None:
        assert self.server is not None
        n = len(snap.open_tasks)
        if snap.open_tasks is self._markers_of:  # tallies are shared between ticks
            return
        self._markers_of = snap.open_tasks
        if n == 0:
            pts = np.zeros((1, 3), dtype=np.float32)
            colors = np.zeros((1, 3), dtype=np.uint8)
        else:
            pick = np.array([t[2] for t in snap.open_tasks], dtype=float)
            drop = np.array([t[3] for t in snap.open_tasks], dtype=float)
            xy = np.vstack([pick, drop])
            pts = np.column_stack([xy, np.full(len(xy), 0.05)]).astype(np.float32)
            colors = np.vstack(
                [np.tile(PICKUP_COLOR, (n, 1)), np.tile(DROPOFF_COLOR, (n, 1))]
            ).astype(np.uint8)
        self.server.scene.add_point_cloud(
            "/tasks/markers",
            pts,
            colors,
            point_size=0.45,
            point_shape="diamond",
            visible=n > 0,
        )

    def _draw_obstacles(self, snap: Snapshot) -> None:
        if snap.sensed_obstacles == self._sensed:
            return
        for k in snap.sensed_obstacles - self._sensed:
            if 0 <= k < len(self._obstacles):
                h = self._obstacles[k]
                h.color = (230, 81, 0)
                h.opacity = 1.0
                assert self.server is not None
                ob = self.scenario.obstacles[k]
                self.server.scene.add_label(
                    f"/obstacles/{k}/sensed",
                    "sensed",
                    position=(ob.center[0], ob.center[1], 0.9),
                )
        self._sensed = snap.sensed_obstacles

    def _draw_labels(self, snap: Snapshot) -> None:
        assert self.server is not None
        show = bool(self.cb_labels.value)
        for r in snap.robots:
            label = self._labels.get(r.id)
            if label is None:
                label = self._labels[r.id] = self.server.scene.add_label(
                    f"/labels/{r.id}", r.id, position=(r.x, r.y, _BODY_H + 0.3)
                )
            if label.visible != show:
                label.visible = show
            if not show:
                continue
            x, y, _ = label.position
            if abs(x - r.x) + abs(y - r.y) > 0.03:  # a position message per move
                label.position = (r.x, r.y, _BODY_H + 0.3)

    def _draw_panels(self, snap: Snapshot) -> None:
        self.md_fleet.content = fleet_markdown(snap)
        alloc = snap.allocation
        key = (alloc.get("method"), alloc.get("compute_s"), alloc.get("reason"))
        if alloc and key != self._last_alloc:
            self._last_alloc = key
            self.by_method[str(alloc.get("method"))] += 1
        self.md_alloc.content = allocation_markdown(alloc, dict(self.by_method))
        rid = str(self.dd_robot.value)
        robot = snap.robot(rid)
        if robot is not None and not self.md_robot.content.startswith("**Refused"):
            self.md_robot.content = (
                f"`{robot.id}`: {robot.state}, stage {robot.stage}, "
                f"task {robot.task or '-'}, queue {len(robot.queue)}"
            )
        self._draw_plot()

    def _draw_tasks(self) -> None:
        with self.sessions() as s:
            risky = s.scalars(
                select(TaskRow)
                .where(TaskRow.at_risk.is_(True))
                .order_by(TaskRow.seq.desc())
                .limit(6)
            ).all()
            recent = s.scalars(
                select(TaskRow).order_by(TaskRow.seq.desc()).limit(12)
            ).all()
        shown = {r.id for r in risky}
        self.md_tasks.content = tasks_markdown(
            [*risky, *(r for r in recent if r.id not in shown)]
        )

    def _draw_plot(self) -> None:
        assert self.server is not None
        names = list(self.histories)[::-1]
        if names and tuple(self.dd_team.options) != tuple(names):
            current = self.dd_team.value
            self.dd_team.options = names
            # the newest team unless the operator picked one still listed
            self.dd_team.value = current if current in names else names[0]  # type: ignore[misc]
        tid = str(self.dd_team.value)
        hist = self.histories.get(tid)
        if hist is None or len(hist.time) < 2:
            return
        data = hist.arrays()
        key = (tid, len(hist.edges))
        title = f"{tid}: stage {hist.last_stage}"
        if self._plot is None or self._plot_key != key:
            if self._plot is not None:
                self._plot.remove()
            palette = ["#e53935", "#1e88e5", "#43a047", "#fb8c00", "#8e24aa", "#00acc1"]
            series: list[Any] = [{"label": "t (s)"}]
            series += [
                {
                    "label": f"e{i}-{j} mm",
                    "stroke": palette[k % len(palette)],
                    "width": 1.5,
                }
                for k, (i, j) in enumerate(hist.edges)
            ]
            series += [
                {
                    "label": "heading mrad",
                    "stroke": "#212121",
                    "width": 1.5,
                    "scale": "h",
                },
                {"label": "stage", "stroke": "#9e9e9e", "width": 1, "scale": "s"},
            ]
            with self._plot_folder:
                self._plot = self.server.gui.add_uplot(
                    data,
                    tuple(series),
                    title=title,
                    scales={
                        "x": {"time": False},
                        "y": {},
                        "h": {},
                        "s": {"range": (0, 3)},
                    },
                    axes=(
                        {},
                        {"label": "mm"},
                        {"scale": "h", "side": 1, "label": "mrad"},
                    ),
                    aspect=1.4,
                )
            self._plot_key = key
        else:
            self._plot.data = data
            self._plot.title = title


COORDINATES = "(coordinates below)"
"""The form's place dropdowns: this entry means the point typed under it."""

SPEED_SLIDER_MAX = 20.0
"""The speed slider's top, raised to the service's speed when that is higher."""


def _end(place: str, point: tuple[float, float]) -> dict[str, Any]:
    """A task end as the API takes it: the chosen place, else the typed point."""
    if place != COORDINATES:
        return {"location": place}
    return {"x": float(point[0]), "y": float(point[1])}

"""The operator's dashboard: a viser page served from the service's process.

It reads the runtime's immutable snapshots from its own thread, at its own rate, and
never touches the simulation: posting a task or taking a robot offline goes through
:class:`app.service.TaskService`, the API's own code. The static map (floor, racks,
unmapped obstacles) is sent once; each frame then sends one batched mesh for all
robots, one line node for the paths and one for formation edges, one point cloud for
task markers, and a mesh per carried load, all inside ``server.atomic()``.

The page is made of panels, one module each: :mod:`.floor` (the map and robots),
:mod:`.teams` (paths, formation edges, loads), :mod:`.tables` (fleet summary, recent
tasks, allocation), :mod:`.plots` (the team plot) and :mod:`.controls` (the task
form, robot maintenance, speed); :class:`Dashboard` composes them.

Access: viser has no authentication, so the page is kept local. It binds to
127.0.0.1 unless ``dashboard_allow_remote`` is set, its share button is hidden and
share-tunnel requests are refused. Reach it from elsewhere through an SSH tunnel.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

import viser

from app.dashboard.controls import RobotControls, SimulationControls, TaskForm
from app.dashboard.floor import Floor
from app.dashboard.plots import TeamHistory, TeamPlot
from app.dashboard.shapes import (
    CHARGING_COLOR,
    STAGE_COLORS,
    prism,
    robot_colors,
    robot_instances,
    robot_mesh,
    yaw_wxyz,
)
from app.dashboard.tables import (
    AllocationPanel,
    FleetPanel,
    TaskTable,
    allocation_markdown,
    fleet_markdown,
    tasks_markdown,
)
from app.dashboard.teams import TeamsAndPaths
from app.db import session_factory
from app.runtime import Runtime
from app.service import TaskService
from sim import Scenario

__all__ = [
    "CHARGING_COLOR",
    "STAGE_COLORS",
    "Dashboard",
    "TeamHistory",
    "allocation_markdown",
    "fleet_markdown",
    "prism",
    "robot_colors",
    "robot_instances",
    "robot_mesh",
    "tasks_markdown",
    "yaw_wxyz",
]

log = logging.getLogger("dispatcher.dashboard")


class _LocalViser(viser.ViserServer):
    """A viser server that never opens a public share tunnel."""

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning("dashboard share link refused: the dashboard stays local")
        return None


class Dashboard:
    """The live page. ``start`` serves it and runs the frame thread; ``frame`` draws
    one update (tests and the benchmark call it directly). Its panels exist once
    it has started."""

    floor: Floor
    teams: TeamsAndPaths
    fleet: FleetPanel
    tasks: TaskTable
    form: TaskForm
    robot: RobotControls
    speed: SimulationControls
    allocation: AllocationPanel
    plot: TeamPlot

    def __init__(
        self,
        runtime: Runtime,
        service: TaskService,
        scenario: Scenario,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 10.0,
        role: Callable[[], str] | None = None,
    ) -> None:
        self.runtime = runtime
        self.role = role  # this instance's role line, where several may run
        self.service = service
        self.scenario = scenario
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.sessions = session_factory(runtime.engine)
        self.server: viser.ViserServer | None = None
        self.frames = 0
        self.frame_s: collections.deque[float] = collections.deque(maxlen=1000)
        self._stop = threading.Event()
        self._frame_lock = threading.Lock()
        self._thread: threading.Thread | None = None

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
        self._build(self.server)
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

    def _build(self, server: viser.ViserServer) -> None:
        """The camera and lights, the scene's panels, then the side panels in the
        order the page lists them."""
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
        snap = self.runtime.snapshot
        gui = server.gui
        self.floor = Floor(server.scene, self.scenario)
        self.teams = TeamsAndPaths(server.scene)
        self.fleet = FleetPanel(gui, snap)
        self.floor.draw_robots(snap, self.fleet.by_charge, first=True)
        self.tasks = TaskTable(gui, self.sessions)
        self.form = TaskForm(gui, self.service, self.scenario)
        self.robot = RobotControls(gui, self.service, snap)
        self.speed = SimulationControls(gui, self.runtime)
        self.allocation = AllocationPanel(gui)
        self.plot = TeamPlot(gui)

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
        self.plot.record(snap)
        with self.server.atomic():
            self.floor.draw_robots(snap, self.fleet.by_charge)
            self.teams.draw_paths(snap, self.fleet.paths)
            self.teams.draw_teams(snap)
            self.floor.draw_markers(snap)
            self.floor.draw_obstacles(snap)
            if self.frames % 2 == 0:  # labels at half the frame rate
                self.floor.draw_labels(snap, self.fleet.labels)
        if self.frames % 5 == 0:
            self.fleet.draw(snap, self.role() if self.role else "")
            self.allocation.draw(snap)
            self.robot.draw(snap)
            self.plot.draw()
        if self.frames % 10 == 0:
            self.tasks.draw()
        self.frames += 1
        self.frame_s.append(time.perf_counter() - t0)

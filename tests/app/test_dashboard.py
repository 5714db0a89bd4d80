"""The dashboard without a browser: what it draws from snapshots, and its form and
buttons going through the service like the API."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.api import create_app
from app.dashboard import (
    STAGE_COLORS,
    Dashboard,
    fleet_markdown,
    prism,
    robot_instances,
    robot_mesh,
    yaw_wxyz,
)
from app.dashboard.plots import TeamPlot
from app.dashboard.tables import AllocationPanel, FleetPanel
from app.runtime import RobotView, Snapshot, TeamView
from app.settings import Settings
from tests.app.conftest import AUTH, advance, make_settings
from tests.app.test_api import TEAM


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[TestClient, Dashboard]]:
    """The service in deterministic mode with its dashboard serving on loopback."""
    app = create_app(make_settings(f"sqlite:///{tmp_path / 'd.db'}"), threaded=False)
    with TestClient(app) as client:
        state = client.app.state  # type: ignore[attr-defined]
        dash = Dashboard(
            state.runtime,
            state.service,
            state.runtime.scenario,
            port=_free_port(),
        )
        dash.start()
        try:
            yield client, dash
        finally:
            dash.stop()


def _robot(rid: str, stage: str, online: bool = True, theta: float = 0.0) -> RobotView:
    return RobotView(rid, 1.0, 2.0, theta, "busy", online, None, (), stage)


def test_robots_are_coloured_by_stage_and_turned_by_heading() -> None:
    robots = [
        _robot("a", "idle"),
        _robot("b", "S2", theta=np.pi / 2),
        _robot("c", "to_pickup", online=False),
    ]
    positions, wxyzs, colors = robot_instances(robots)
    assert positions.shape == (3, 3) and np.allclose(positions[0], (1, 2, 0))
    assert [tuple(c) for c in colors] == [
        STAGE_COLORS["idle"],
        STAGE_COLORS["S2"],
        STAGE_COLORS["offline"],
    ]
    # the quaternion turns +x onto the heading
    w, _, _, z = wxyzs[1]
    angle = 2 * np.arctan2(z, w)
    assert angle == pytest.approx(np.pi / 2)
    assert np.allclose(np.linalg.norm(yaw_wxyz(np.linspace(-3, 3, 7)), axis=1), 1.0)


def test_prism_is_closed_and_faces_outwards() -> None:
    square = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)
    v, f = prism(square, 0.0, 0.5)
    edges: dict[tuple[int, int], int] = {}
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    # closed and consistently wound: every directed edge once, its reverse once
    assert all(n == 1 and edges.get((b, a)) == 1 for (a, b), n in edges.items())
    p = v[f]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    assert volume == pytest.approx(2 * 1 * 0.5)
    body_v, body_f = robot_mesh(0.5)
    assert body_f.max() < len(body_v)


def test_fleet_summary_names_states_statuses_and_queue(
    served: tuple[TestClient, Dashboard],
) -> None:
    client, dash = served
    client.post("/v1/robots/r1/offline", headers=AUTH)
    dash.runtime.sim.dispatcher._next_batch = 1e9  # keep the task in the pool
    client.post("/v1/tasks", json=TEAM, headers=AUTH)
    advance(client, 0.6)  # task tallies are refreshed twice a simulated second
    text = fleet_markdown(dash.runtime.snapshot)
    assert "offline 1" in text and "idle 9" in text
    assert "queued 1" in text and "Queue depth**: 1" in text


def test_form_posts_through_the_service_and_shows_errors(
    served: tuple[TestClient, Dashboard],
) -> None:
    client, dash = served
    msg = dash.form.post(
        {"pickup": {"x": 10.0, "y": 14.5}, "dropoff": {"x": 5, "y": 5}}
    )
    assert msg.startswith("**Rejected**") and "pickup" in msg and "rack" in msg
    msg = dash.form.post(
        {
            "pickup": {"x": 46, "y": 2},
            "dropoff": {"x": 22.43, "y": 13.1},
            "dropoff_heading": "north",
        }
    )
    assert "dropoff_heading" in msg
    assert client.get("/v1/tasks", headers=AUTH).json()["items"] == []
    # the form's own widgets, as an operator fills them in
    dash.form.in_pickup.value = (46.0, 2.0)
    dash.form.in_dropoff.value = (22.43, 13.1)
    dash.form.in_priority.value = 85
    dash.form.post_form()
    assert dash.form.md_post.content.startswith("**Posted**")
    (task,) = client.get("/v1/tasks", headers=AUTH).json()["items"]
    assert task["id"] in dash.form.md_post.content and task["priority"] == 85
    with pytest.raises(ValidationError):
        Settings(dashboard_host="0.0.0.0")


def test_form_takes_places_by_name(served: tuple[TestClient, Dashboard]) -> None:
    """The place dropdowns list the layout's places; a chosen place is posted by
    name, an unknown one is refused naming the field."""
    client, dash = served
    assert (
        "dock-3" in dash.form.dd_pickup.options
        and "park-1" in dash.form.dd_dropoff.options
    )
    dash.form.dd_pickup.value = "dock-3"
    dash.form.in_dropoff.value = (22.43, 13.1)
    dash.form.post_form()
    assert dash.form.md_post.content.startswith("**Posted**"), dash.form.md_post.content
    (task,) = client.get("/v1/tasks", headers=AUTH).json()["items"]
    assert task["pickup"]["location"] == "dock-3"
    assert task["dropoff"]["location"] is None
    msg = dash.form.post(
        {"pickup": {"location": "dock-77"}, "dropoff": {"x": 5, "y": 5}}
    )
    assert msg.startswith("**Rejected**") and "pickup.location" in msg
    assert "dock-77" in msg


def test_speed_slider_reaches_the_service_speed(tmp_path: Path) -> None:
    """A service running faster than the slider's usual top gets a slider that
    reaches its speed (serve --speed 25 used to die at start)."""
    settings = make_settings(f"sqlite:///{tmp_path / 's.db'}", speed=25.0)
    with TestClient(create_app(settings, threaded=False)) as client:
        state = client.app.state  # type: ignore[attr-defined]
        dash = Dashboard(
            state.runtime, state.service, state.runtime.scenario, port=_free_port()
        )
        dash.start()
        try:
            assert dash.speed.in_speed.max >= 25.0 and dash.speed.in_speed.value == 25.0
        finally:
            dash.stop()


def test_robot_buttons_take_robots_out_and_back(
    served: tuple[TestClient, Dashboard],
) -> None:
    client, dash = served
    dash.robot.dd_robot.value = "r3"
    assert "offline" in dash.robot.maintenance(False)
    assert client.get("/v1/robots/r3", headers=AUTH).json()["online"] is False
    assert "idle" in dash.robot.maintenance(True)
    assert client.get("/v1/robots/r3", headers=AUTH).json()["online"] is True
    assert "Refused" in dash.robot.maintenance(False, robot_id="nobody")


def test_a_carrying_team_is_drawn_and_plotted(
    served: tuple[TestClient, Dashboard],
) -> None:
    client, dash = served
    task = client.post("/v1/tasks", json=TEAM, headers=AUTH).json()
    drawn_load = False
    for _ in range(300):
        advance(client, 0.5)
        dash.frame()
        drawn_load = drawn_load or task["id"] in dash.teams.loads
        hist = dash.plot.histories.get(task["id"])
        if drawn_load and hist is not None and hist.last_stage == "S2":
            break
    assert drawn_load, "no load drawn while the team carried"
    hist = dash.plot.histories[task["id"]]
    data = hist.arrays()
    assert len(data) == 1 + len(hist.edges) + 2 and len(data[0]) >= 2
    assert set(np.unique(data[-1])) <= {1.0, 2.0} and data[-1][-1] == 2.0
    # the live plot follows the selected team (panels redraw every fifth frame)
    for _ in range(5):
        dash.frame()
    assert dash.plot.uplot is not None and dash.plot.shown == (
        task["id"],
        len(hist.edges),
    )
    assert dash.server is not None
    assert dash.server.request_share_url() is None  # never a public tunnel


def test_robots_coloured_by_charge() -> None:
    """On demand, robots go from red (empty) to green (full), charging ones blue."""
    from app.dashboard import CHARGING_COLOR, robot_colors
    from app.runtime import BatteryView

    def robot(soc: float, charging: bool = False) -> RobotView:
        return RobotView(
            "r",
            0,
            0,
            0,
            "idle",
            True,
            None,
            (),
            "idle",
            BatteryView(soc, charging, 10.0),
        )

    colors = robot_colors([robot(0.0), robot(1.0), robot(0.5, charging=True)], True)
    assert colors[0][0] > colors[0][1] and colors[1][1] > colors[1][0]
    assert tuple(colors[2]) == CHARGING_COLOR
    plain = robot_colors([robot(0.0)], False)
    assert tuple(plain[0]) != tuple(colors[0])


class _Gui:
    """Just enough of viser's GUI for a panel built without a server: folders are
    plain contexts, widgets plain objects holding their value."""

    def add_folder(self, *_: object, **__: object) -> contextlib.nullcontext[None]:
        return contextlib.nullcontext()

    def add_markdown(self, content: str) -> SimpleNamespace:
        return SimpleNamespace(content=content)

    def add_dropdown(self, _: str, options: list[str], **__: object) -> SimpleNamespace:
        return SimpleNamespace(options=options, value=options[0])

    def add_checkbox(self, _: str, value: bool) -> SimpleNamespace:
        return SimpleNamespace(value=value)


def _snap(t: float, teams: tuple[TeamView, ...] = (), **kw: Any) -> Snapshot:
    return Snapshot(t, int(t * 20), (), teams, {}, 0, **kw)


def test_team_plot_keeps_the_newest_teams_and_whole_samples() -> None:
    """The plot keeps the last 20 teams; a sample missing an edge's error, or no
    later than the last one, is not recorded."""
    plot = TeamPlot(_Gui())  # type: ignore[arg-type]
    edges = ((0, 1), (1, 2))
    for k in range(25):
        plot.record(
            _snap(
                float(k),
                (TeamView(f"t{k}", ("a", "b", "c"), edges, "S1", (0.01, 0.02)),),
            )
        )
    assert list(plot.histories) == [f"t{k}" for k in range(5, 25)]
    hist = plot.histories["t24"]
    plot.record(_snap(30.0, (TeamView("t24", ("a", "b", "c"), edges, "S2", (0.01,)),)))
    plot.record(
        _snap(24.0, (TeamView("t24", ("a", "b", "c"), edges, "S2", (0.0, 0.0)),))
    )
    assert len(hist.time) == 1 and hist.last_stage == "S1"
    plot.record(
        _snap(31.0, (TeamView("t24", ("a", "b", "c"), edges, "S2", (0.0, 0.0)),))
    )
    t, _, e12, _, stage = hist.arrays()
    assert list(t) == [24.0, 31.0] and list(e12) == [20.0, 0.0]
    assert list(stage) == [1.0, 2.0]


def test_allocation_panel_counts_each_decision_once() -> None:
    """The panel redraws every fifth frame from the same snapshot: a decision is
    counted once, and the text names the objective used and why."""
    panel = AllocationPanel(_Gui())  # type: ignore[arg-type]
    alloc = {
        "method": "tabu",
        "level": 2,
        "compute_s": 0.012,
        "objective": "lateness",
        "objective_s": 3.5,
        "reason": "deadlines in the batch: lateness objective; auto: ...",
    }
    for _ in range(3):
        panel.draw(_snap(1.0, allocation=alloc))
    panel.draw(_snap(2.0, allocation={**alloc, "method": "cnp", "compute_s": 0.001}))
    assert dict(panel.by_method) == {"tabu": 1, "cnp": 1}
    text = panel.md_alloc.content
    assert "lateness 3.5 s" in text and "deadlines in the batch" in text


def test_fleet_panel_shows_labels_for_small_fleets_only() -> None:
    """Labels cost a message per move: on by default up to 20 robots."""
    few = Snapshot(0.0, 0, tuple(_robot(f"r{k}", "idle") for k in range(20)), (), {}, 0)
    many = Snapshot(
        0.0, 0, tuple(_robot(f"r{k}", "idle") for k in range(21)), (), {}, 0
    )
    assert FleetPanel(_Gui(), few).labels  # type: ignore[arg-type]
    assert not FleetPanel(_Gui(), many).labels  # type: ignore[arg-type]

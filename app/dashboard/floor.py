"""The floor and the robots: the static map sent once (floor, grid, racks, unmapped
obstacles), then per frame one batched mesh for all robots, the open tasks' markers,
obstacles as they are sensed, and the robots' labels."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import viser

from app.dashboard.shapes import (
    BODY_H,
    DROPOFF_COLOR,
    NO_SHADOW,
    PICKUP_COLOR,
    circle,
    prism,
    robot_instances,
    robot_mesh,
)
from app.runtime import Snapshot
from sim import BoxObstacle, Scenario

__all__ = ["Floor"]


class Floor:
    """The scene's map and robots; each ``draw_*`` sends what changed."""

    def __init__(self, scene: viser.SceneApi, scenario: Scenario) -> None:
        self.scene = scene
        self.scenario = scenario
        self._obstacles: list[Any] = []
        self._sensed: frozenset[int] = frozenset()
        self._labels: dict[str, Any] = {}
        self._markers_of: Any = None  # the open-task tally the markers show
        self._robots: Any = None
        self._robots_sent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._robot_v, self._robot_f = robot_mesh(scenario.robot_model.radius)
        self._build_map()

    def _build_map(self) -> None:
        """Floor, grid, outline, racks (one batch) and the unmapped obstacles,
        faint until sensed."""
        scene = self.scene
        m = self.scenario.map
        # a plain slab and a 5 m line grid: cheaper to draw than a shader grid
        scene.add_box(
            "/floor",
            color=(236, 236, 230),
            dimensions=(m.width, m.height, 0.02),
            position=(m.width / 2, m.height / 2, -0.02),
            material="toon3",
            **NO_SHADOW,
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
                **NO_SHADOW,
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
                shape = circle(ob.radius)
            v, f = prism(shape + np.asarray(ob.center), 0.0, 0.7)
            self._obstacles.append(
                scene.add_mesh_simple(
                    f"/obstacles/{k}",
                    v,
                    f,
                    color=(255, 160, 0),
                    opacity=0.35,
                    flat_shading=True,
                    **NO_SHADOW,
                )
            )

    def draw_robots(self, snap: Snapshot, by_charge: bool, first: bool = False) -> None:
        """Every robot in one batched mesh; only what changed is sent."""
        positions, wxyzs, colors = robot_instances(snap.robots, by_charge)
        if first:
            self._robots = self.scene.add_batched_meshes_simple(
                "/robots",
                self._robot_v,
                self._robot_f,
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_colors=colors,
                material="toon3",
                lod="off",
                **NO_SHADOW,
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

    def draw_markers(self, snap: Snapshot) -> None:
        """Open tasks' pickups and dropoffs, one point cloud, sent when they change."""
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
        self.scene.add_point_cloud(
            "/tasks/markers",
            pts,
            colors,
            point_size=0.45,
            point_shape="diamond",
            visible=n > 0,
        )

    def draw_obstacles(self, snap: Snapshot) -> None:
        """Obstacles sensed since the last frame turn solid and are labelled."""
        if snap.sensed_obstacles == self._sensed:
            return
        for k in snap.sensed_obstacles - self._sensed:
            if 0 <= k < len(self._obstacles):
                h = self._obstacles[k]
                h.color = (230, 81, 0)
                h.opacity = 1.0
                ob = self.scenario.obstacles[k]
                self.scene.add_label(
                    f"/obstacles/{k}/sensed",
                    "sensed",
                    position=(ob.center[0], ob.center[1], 0.9),
                )
        self._sensed = snap.sensed_obstacles

    def draw_labels(self, snap: Snapshot, show: bool) -> None:
        """Robots' names above them, moved only when they moved."""
        for r in snap.robots:
            label = self._labels.get(r.id)
            if label is None:
                name = f"{r.id} [VDA 5050]" if r.driver is not None else r.id
                label = self._labels[r.id] = self.scene.add_label(
                    f"/labels/{r.id}", name, position=(r.x, r.y, BODY_H + 0.3)
                )
            if label.visible != show:
                label.visible = show
            if not show:
                continue
            x, y, _ = label.position
            if abs(x - r.x) + abs(y - r.y) > 0.03:  # a position message per move
                label.position = (r.x, r.y, BODY_H + 0.3)

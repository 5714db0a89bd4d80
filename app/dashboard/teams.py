"""Paths and teams in the scene: the robots' planned paths, formation edges, and
the load a team carries, drawn rigid in the team's frame."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from app.dashboard.shapes import BODY_H, LOAD_Z, NO_SHADOW, PATH_COLOR, prism, yaw_wxyz
from app.runtime import Snapshot, TeamView

__all__ = ["TeamsAndPaths"]


@dataclass
class _Load:
    """A carried load drawn as a slab under the team, rigid in the team's frame."""

    handle: Any
    anchor: float  # bearing of member 0 -> member 1 when the load was made


class TeamsAndPaths:
    """Line nodes for paths and formation edges, a mesh per carried load."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self.scene = scene
        self._lines: dict[str, Any] = {}
        self.loads: dict[str, _Load] = {}
        self._last_paths: Any = None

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
        self._lines[name] = self.scene.add_line_segments(
            name,
            pts,
            color,
            thickness=thickness,
            thickness_units="screen",
            visible=visible,
        )

    def draw_paths(self, snap: Snapshot, show: bool) -> None:
        """Every robot's planned path, one line node, sent when the paths change."""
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

    def draw_teams(self, snap: Snapshot) -> None:
        """Formation edges of every team, and a slab under each carrying team."""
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
        self._segments("/teams/edges", segs, (33, 33, 33), BODY_H + 0.1, 3.0)
        for tid in list(self.loads):
            if tid not in carrying:
                self.loads.pop(tid).handle.remove()

    @staticmethod
    def _carrying(snap: Snapshot, team: TeamView) -> bool:
        robot = snap.robot(team.robots[0])
        return robot is not None and robot.task == team.task and team.stage == "S2"

    def _draw_load(self, tid: str, pts: np.ndarray) -> None:
        centre = pts.mean(axis=0)
        d = pts[1] - pts[0]
        bearing = math.atan2(d[1], d[0])
        load = self.loads.get(tid)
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
            v, f = prism(outline, LOAD_Z, LOAD_Z + 0.15)
            handle = self.scene.add_mesh_simple(
                f"/loads/{tid}",
                v,
                f,
                color=(121, 85, 72),
                material="toon3",
                **NO_SHADOW,
            )
            load = self.loads[tid] = _Load(handle, bearing)
        load.handle.position = (float(centre[0]), float(centre[1]), 0.0)
        load.handle.wxyz = tuple(yaw_wxyz(np.array([bearing - load.anchor]))[0])

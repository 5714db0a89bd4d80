"""The simulated world: robots as discs with differential-drive motion, a fixed step,
wheel-speed saturation, optional seeded noise, and collision counting.

Racks come from the map, unmapped obstacles from the scenario; robots only learn of the
latter through :mod:`sim.sensing`. Motion is the exact unicycle step of
:func:`control.integrate` at the saturated command.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control import DiffDrive, integrate, offset_points, saturate
from sim.geometry import Box, Shape, Shapes, shape_of
from sim.neighbours import RackIndex, pairs_within
from sim.scenario import Scenario

__all__ = ["Collisions", "Noise", "World"]


@dataclass(frozen=True)
class Noise:
    """Localisation noise (m, Gaussian sigma on x and y) and actuation noise (a share
    of each commanded speed, Gaussian sigma); both 0 by default."""

    localisation_m: float = 0.0
    actuation: float = 0.0

    def __post_init__(self) -> None:
        if self.localisation_m < 0 or self.actuation < 0:
            raise ValueError("noise levels must be >= 0")


@dataclass
class Collisions:
    """Contacts counted once each, when they begin."""

    robot_obstacle: int = 0
    robot_rack: int = 0
    robot_robot: int = 0

    def as_dict(self) -> dict[str, int]:
        """The keys of scenario-format.md's ``collisions``."""
        return {
            "robot_obstacle": self.robot_obstacle,
            "robot_rack": self.robot_rack,
            "robot_robot": self.robot_robot,
        }


@dataclass(eq=False)
class World:
    """Robot poses ``(n, 3)``, the clock, obstacles and racks of a scenario."""

    scenario: Scenario
    dt: float = 0.05
    noise: Noise = field(default_factory=Noise)
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError("dt must be > 0")
        m = self.scenario.robot_model
        self.model = DiffDrive(
            m.wheel_radius, m.wheel_base, m.offset, m.max_wheel_speed
        )
        self.radius = m.radius
        self.ids = [r.id for r in self.scenario.robots]
        self.poses = np.array([r.pose for r in self.scenario.robots], dtype=float)
        self.obstacles: list[Shape] = [shape_of(o) for o in self.scenario.obstacles]
        self.shapes = Shapes(self.obstacles)
        self.racks = [
            Box(((x0 + x1) / 2, (y0 + y1) / 2), (x1 - x0, y1 - y0))
            for x0, y0, x1, y1 in self.scenario.map.racks
        ]
        self.rack_rects = np.array(self.scenario.map.racks, dtype=float).reshape(-1, 4)
        self.time = 0.0
        self.collisions = Collisions()
        self._rng = np.random.default_rng(self.seed)
        n = len(self.ids)
        self._touch_obstacle = np.zeros((n, len(self.obstacles)), dtype=bool)
        # contacts in progress, as robot * (racks or robots) + other
        self._touch_rack: set[int] = set()
        self._touch_robot: set[int] = set()
        self._rack_index = RackIndex(self.rack_rects, self.radius)

    @property
    def points(self) -> np.ndarray:
        """Control points of every robot ``(n, 2)``."""
        return offset_points(self.poses, self.model.offset)

    def measured_poses(self) -> np.ndarray:
        """Poses as localisation reports them (with noise if any)."""
        if self.noise.localisation_m == 0:
            return self.poses.copy()
        out = self.poses.copy()
        out[:, :2] += self._rng.normal(0.0, self.noise.localisation_m, (len(out), 2))
        return out

    def step(self, commands: np.ndarray) -> np.ndarray:
        """Advance one step at ``commands`` ``(n, 2)``; returns what was applied after
        wheel saturation (and actuation noise)."""
        u = saturate(np.asarray(commands, dtype=float).reshape(-1, 2), self.model)
        if self.noise.actuation:
            u = u * (1.0 + self._rng.normal(0.0, self.noise.actuation, u.shape))
            u = saturate(u, self.model)
        self.poses = integrate(self.poses, u, self.dt)
        self.time += self.dt
        self._count_contacts()
        return u

    def _count_contacts(self) -> None:
        centres = self.poses[:, :2]
        r = self.radius
        if self.obstacles:
            touch = self.shapes.within(centres, r)
            if touch.any():
                touch = self.shapes.distance(centres) < r
            self.collisions.robot_obstacle += int((touch & ~self._touch_obstacle).sum())
            self._touch_obstacle = touch
        n = len(centres)
        if self.racks:
            robot, rack, _, _ = self._rack_index.near(centres, r)
            on_rack = set((robot * len(self.racks) + rack).tolist())
            self.collisions.robot_rack += len(on_rack - self._touch_rack)
            self._touch_rack = on_rack
        i, j, _ = pairs_within(centres, 2 * r)
        upper = i < j
        on_robot = set((i[upper] * n + j[upper]).tolist())
        self.collisions.robot_robot += len(on_robot - self._touch_robot)
        self._touch_robot = on_robot

"""Charging as planned work: who goes to which charger, who queues, who leaves.

Once a second the policy looks at the idle robots (nothing started, nothing queued):
- below ``charge_below`` a robot books the nearest free charger in service and drives
  there; with none free it joins the queue, lowest charge served first;
- a robot left idle while the last batch left work in the pool that nobody could
  afford does the same;
- above that, an idle robot below ``top_up_below`` tops up where a charger is free.

A robot leaves its charger when the dispatcher gives it work (which it does only
when the robot has the charge for it), when it is full, or when it holds more than
``make_way`` and a robot below ``charge_below`` waits for a charger: so no robot
waits longer than a charger takes from the reserve to ``make_way``
(:meth:`ChargePolicy.longest_wait_s`), and the allocation keeps that wait's draw
back with the reserve. A charger taken out of service sends its robot to another
one, or to the queue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from allocation import Dispatcher, TravelTimeOracle
from allocation.energy import EnergyModel
from sim import MapError
from sim.executor import Executor

__all__ = ["ChargePolicy", "Charging"]


@dataclass(frozen=True)
class ChargePolicy:
    """When robots charge (shares of a full battery) and how often it is decided."""

    reserve: float = 0.1
    charge_below: float = 0.3
    make_way: float = 0.5
    top_up_below: float = 0.8
    full: float = 0.98
    period_s: float = 1.0

    def __post_init__(self) -> None:
        if not (
            0.0
            <= self.reserve
            < self.charge_below
            <= self.make_way
            <= self.top_up_below
            <= 1.0
        ):
            raise ValueError(
                "charging: needs 0 <= reserve < charge_below <= make_way <= "
                "top_up_below <= 1"
            )

    def longest_wait_s(self, capacity_wh: float, charge_w: float) -> float:
        """How long a robot below ``charge_below`` may wait for a charger: until a
        robot that came in at the reserve holds ``make_way`` and leaves."""
        if charge_w <= 0:
            return 0.0
        return (self.make_way - self.reserve) * capacity_wh * 3600.0 / charge_w


@dataclass
class Charging:
    """The chargers' bookings and queue; :meth:`step` once a tick."""

    names: tuple[str, ...]
    points: np.ndarray  # (k, 2)
    model: EnergyModel
    oracle: TravelTimeOracle
    policy: ChargePolicy = field(default_factory=ChargePolicy)
    speed: float = 1.0  # m/s, for straight-line times where the oracle has none
    in_service: list[bool] = field(init=False)
    booked: dict[int, str] = field(default_factory=dict)  # charger -> robot
    queue: list[str] = field(default_factory=list)
    _next: float = -math.inf

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=float).reshape(-1, 2)
        self.in_service = [True] * len(self.names)

    def charger_of(self, robot: str) -> str | None:
        """The charger ``robot`` is booked on, if any."""
        k = self._booking(robot)
        return None if k is None else self.names[k]

    def _booking(self, robot: str) -> int | None:
        return next((k for k, r in self.booked.items() if r == robot), None)

    def in_service_points(self) -> list[tuple[float, float]]:
        """Where the chargers in service are (what the dispatcher plans with)."""
        return [
            (float(p[0]), float(p[1]))
            for p, on in zip(self.points, self.in_service, strict=True)
            if on
        ]

    def set_in_service(self, name: str, on: bool, ex: Executor) -> None:
        """Take a charger out of service (its robot leaves it) or put it back."""
        k = self.names.index(name)
        self.in_service[k] = on
        ex.set_charger(name, on)
        if not on and k in self.booked:
            robot = self.booked.pop(k)
            ex.recall(robot)
            self._next = -math.inf  # find it another charger now
            if robot not in self.queue:
                self.queue.append(robot)

    def step(self, now: float, ex: Executor, dispatcher: Dispatcher) -> None:
        """Bookings after what robots did: release, send, queue."""
        if now < self._next:
            return
        self._next = now + self.policy.period_s
        p = self.policy
        idle = {
            rid
            for rid in dispatcher.online()
            if ex.is_free(rid)
            and dispatcher.active(rid) is None
            and not dispatcher.queue(rid)
            and not ex.external(rid)  # a real vehicle charges by its own rules
        }
        for k, rid in list(self.booked.items()):
            charge = ex.charge(rid)
            if rid not in idle or charge is None or charge >= p.full:
                del self.booked[k]  # it has work now, or it is full
                if rid in idle:
                    ex.recall(rid)
        self.queue = [r for r in self.queue if r in idle]
        self._make_way(ex)
        pool_waits = bool(dispatcher.starved)
        booked = set(self.booked.values())
        for rid in sorted(idle - booked, key=lambda r: ex.charge(r) or 1.0):
            charge = ex.charge(rid)
            if charge is None:
                continue
            needs = charge < p.charge_below or (pool_waits and charge < p.full)
            if not needs and charge >= p.top_up_below:
                continue
            c = self._free_near(ex.position(rid), charge)
            if c is None:
                if needs and rid not in self.queue:
                    self.queue.append(rid)
                continue
            if rid in self.queue:
                self.queue.remove(rid)
            self.booked[c] = rid
            pt = self.points[c]
            ex.send(rid, (float(pt[0]), float(pt[1])))
        # the queue is served lowest charge first
        self.queue.sort(key=lambda r: ex.charge(r) or 1.0)

    def _make_way(self, ex: Executor) -> None:
        """Robots topping up leave their chargers to those queued; for one below
        ``charge_below``, so do those charged above ``make_way``, fullest first."""
        if not self.queue:
            return
        p = self.policy
        needy = sum((ex.charge(r) or 1.0) < p.charge_below for r in self.queue)
        by_charge = sorted(
            self.booked.items(), key=lambda kv: -(ex.charge(kv[1]) or 0.0)
        )
        for k, rid in by_charge:
            charge = ex.charge(rid) or 0.0
            if charge >= p.top_up_below or (needy > 0 and charge >= p.make_way):
                needy -= 1
                del self.booked[k]
                ex.recall(rid)

    def _free_near(self, where: tuple[float, float], charge: float) -> int | None:
        """The free charger in service nearest by travel, if the robot has the
        charge to drive there."""
        free = [
            k
            for k in range(len(self.names))
            if self.in_service[k] and k not in self.booked
        ]
        if not free:
            return None
        # from the chargers: their searches are kept, a robot's position is new
        pts = self.points[free]
        try:
            t = np.asarray(self.oracle.times(pts.tolist(), [where]))[:, 0]
        except MapError:  # pushed too near a rack for the grid: straight lines
            t = np.hypot(*(pts - np.asarray(where)).T) / self.speed
        k = int(np.argmin(t))
        need = self.model.drive_wh(float(t[k])) / self.model.capacity_wh
        return free[k] if need < charge else None

"""Batteries: each robot's state of charge, drained by what it does, charged at
chargers.

Power (W) per robot and step: ``idle_w`` standing still; ``moving_w`` driving;
driving with a load, ``moving_w`` plus the load's share of ``carrying_w - moving_w``
(a team of n shares its load: each carries 1/n of it). A robot standing still on a
charger place, the only one using it (the lowest-numbered robot there wins), gains
``charge_w`` instead. Charge is in [0, 1]; one that reaches 0 is flat.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.scenario import BatterySpec, Scenario

__all__ = ["Batteries", "BatteryReport"]

CHARGER_REACH_M = 0.8
"""How close to a charger place a robot's centre must stand to charge."""


@dataclass
class BatteryReport:
    """What the batteries went through (scenario-format.md ``battery``)."""

    min_soc: float = 1.0
    ran_flat: int = 0
    charges: int = 0
    charging_s: float = 0.0

    def as_dict(self) -> dict[str, float | int]:
        """The keys of scenario-format.md, rounded for printing."""
        return {
            "min_soc": round(self.min_soc, 4),
            "ran_flat": self.ran_flat,
            "charges": self.charges,
            "charging_s": round(self.charging_s, 1),
        }


@dataclass(eq=False)
class Batteries:
    """The fleet's batteries: ``soc`` ``(N,)`` in [0, 1], one per robot."""

    spec: BatterySpec
    soc: np.ndarray
    chargers: np.ndarray  # (k, 2) charger places (m)
    names: tuple[str, ...] = ()  # the chargers' location names
    report: BatteryReport = field(default_factory=BatteryReport)
    in_service: np.ndarray = field(init=False, repr=False)  # (k,) bool
    _charging: np.ndarray = field(init=False, repr=False)
    _flat: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.soc = np.asarray(self.soc, dtype=float).copy()
        self.chargers = np.asarray(self.chargers, dtype=float).reshape(-1, 2)
        if not self.names:
            self.names = tuple(f"charger-{k}" for k in range(len(self.chargers)))
        self.in_service = np.ones(len(self.chargers), dtype=bool)
        self._charging = np.zeros(len(self.soc), dtype=bool)
        self._flat = self.soc <= 0.0
        self.report.min_soc = float(self.soc.min()) if len(self.soc) else 1.0

    @classmethod
    def of(cls, scenario: Scenario) -> Batteries | None:
        """The scenario's batteries, None where it has no battery model."""
        spec = scenario.robot_model.battery
        if spec is None:
            return None
        places = [loc for loc in scenario.locations if loc.kind == "charger"]
        return cls(
            spec,
            np.array([r.battery for r in scenario.robots]),
            np.array([loc.point for loc in places]),
            tuple(loc.name for loc in places),
        )

    def set_in_service(self, name: str, on: bool) -> None:
        """Take the charger called ``name`` out of service, or put it back."""
        try:
            k = self.names.index(name)
        except ValueError:
            raise KeyError(f"no charger {name!r}") from None
        self.in_service[k] = on

    def power(self, moving: np.ndarray, load: np.ndarray) -> np.ndarray:
        """Draw (W) per robot: ``moving`` ``(N,)`` bool, ``load`` ``(N,)`` the share
        of a load each carries (0 none, 1 a whole one, 1/n in a team of n)."""
        s = self.spec
        driving = s.moving_w + np.clip(load, 0.0, 1.0) * (s.carrying_w - s.moving_w)
        return np.where(moving, driving, s.idle_w)

    def step(
        self, dt: float, positions: np.ndarray, moving: np.ndarray, load: np.ndarray
    ) -> np.ndarray:
        """Advance ``dt`` s with robots at ``positions`` ``(N, 2)``; the indices of
        robots that went flat in this step."""
        s = self.spec
        charging = self._on_chargers(positions, moving)
        started = charging & ~self._charging
        self.report.charges += int(started.sum())
        self.report.charging_s += float(charging.sum()) * dt
        self._charging = charging
        delta = (
            np.where(charging, s.charge_w, -self.power(moving, load))
            * dt
            / (3600.0 * s.capacity_wh)
        )
        self.soc = np.clip(self.soc + delta, 0.0, 1.0)
        self.report.min_soc = min(self.report.min_soc, float(self.soc.min()))
        now_flat = self.soc <= 0.0
        new = np.flatnonzero(now_flat & ~self._flat & ~charging)
        self._flat = now_flat
        self.report.ran_flat += len(new)
        return new

    def flat(self, k: int) -> bool:
        """Whether robot ``k`` has no charge left."""
        return bool(self.soc[k] <= 0.0)

    def charging(self, k: int) -> bool:
        """Whether robot ``k`` is on a charger, charging."""
        return bool(self._charging[k])

    def _on_chargers(self, positions: np.ndarray, moving: np.ndarray) -> np.ndarray:
        out = np.zeros(len(self.soc), dtype=bool)
        if not len(self.chargers):
            return out
        d = np.hypot(*(positions[:, None, :] - self.chargers[None]).transpose(2, 0, 1))
        for j in np.flatnonzero(self.in_service):
            here = np.flatnonzero((d[:, j] < CHARGER_REACH_M) & ~moving & ~out)
            if len(here):
                out[here[0]] = True  # one robot per charger
        return out

"""Battery-feasible plans: what a queue of work costs a robot's battery.

The library sees no battery and no charger, only numbers: the power a robot draws
standing, driving and carrying, how much energy each robot may still spend (its charge
above the reserve), and the travel time from every task's dropoff to the nearest
charger, which the caller's oracle answers. A robot's queue is feasible when doing it
and then driving to a charger fits in what it may spend.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from allocation.errors import InvalidInput
from allocation.oracle import TravelTimeOracle

__all__ = ["EnergyBudget", "EnergyModel"]


@dataclass(frozen=True)
class EnergyModel:
    """Power draw (W) and battery size (Wh) of the fleet's robots.

    Driving with a load costs ``moving_w`` plus the robot's share of
    ``carrying_w - moving_w`` (a team of n shares a load: each carries 1/n).
    ``reserve`` is the share of ``capacity_wh`` a robot keeps when it reaches a
    charger after its work; ``charger_wait_s`` the longest it may then stand
    there before a charger is free, whose idle draw is kept back as well.
    """

    capacity_wh: float
    idle_w: float
    moving_w: float
    carrying_w: float
    reserve: float = 0.1
    charger_wait_s: float = 0.0

    def __post_init__(self) -> None:
        if not (self.capacity_wh > 0 and math.isfinite(self.capacity_wh)):
            raise InvalidInput("energy.capacity_wh: must be a positive number")
        for name in ("idle_w", "moving_w", "carrying_w"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise InvalidInput(f"energy.{name}: must be finite and >= 0")
        if not 0.0 <= self.reserve < 1.0:
            raise InvalidInput("energy.reserve: must lie in [0, 1)")
        if not (self.charger_wait_s >= 0 and math.isfinite(self.charger_wait_s)):
            raise InvalidInput("energy.charger_wait_s: must be finite and >= 0")

    def usable_wh(self, soc: float) -> float:
        """What a robot at state of charge ``soc`` may spend on work before its
        reserve, less what waiting for a charger after it may take."""
        wait_wh = self.idle_w * self.charger_wait_s / 3600.0
        return (float(soc) - self.reserve) * self.capacity_wh - wait_wh

    def work_wh(
        self, span_s: float, empty_s: float, carry_s: float, share: float = 1.0
    ) -> float:
        """Energy of ``span_s`` seconds of which ``empty_s`` are driving empty and
        ``carry_s`` driving with a ``share`` of a load; the rest is standing."""
        standing = max(0.0, span_s - empty_s - carry_s)
        joules = (
            self.idle_w * standing
            + self.moving_w * (empty_s + carry_s)
            + (self.carrying_w - self.moving_w) * share * carry_s
        )
        return joules / 3600.0

    def drive_wh(self, seconds: float) -> float:
        """Energy of driving empty for ``seconds``."""
        return self.moving_w * seconds / 3600.0


@dataclass(frozen=True, eq=False)
class EnergyBudget:
    """The energy side of one allocation problem.

    ``budget_wh[r]``: what robot r may spend from when it is free
    (``Robot.available_at``) on, its reserve already kept back. ``to_charger_s[j]``:
    driving time from task j's dropoff to the nearest charger; ``home_s[r]``: from
    robot r's position (what an empty queue still owes).
    """

    model: EnergyModel
    budget_wh: np.ndarray
    to_charger_s: np.ndarray
    home_s: np.ndarray

    @classmethod
    def of(
        cls,
        model: EnergyModel,
        budget_wh: Sequence[float],
        dropoffs: Sequence[Sequence[float]],
        positions: Sequence[Sequence[float]],
        chargers: Sequence[Sequence[float]],
        oracle: TravelTimeOracle,
    ) -> EnergyBudget:
        """Charger distances from ``oracle``: every dropoff and robot position to
        its nearest charger."""
        budget = np.asarray(budget_wh, dtype=float).reshape(-1)
        if not len(chargers):
            return cls(model, budget, np.zeros(len(dropoffs)), np.zeros(len(positions)))
        to = np.zeros(len(dropoffs))
        if len(dropoffs):
            to = np.asarray(oracle.times(dropoffs, chargers), dtype=float).min(axis=1)
        home = np.zeros(len(positions))
        if len(positions):
            home = np.asarray(oracle.times(positions, chargers), dtype=float).min(
                axis=1
            )
        # an unreachable charger makes no work feasible; keep it finite but huge
        to = np.where(np.isfinite(to), to, 1e9)
        home = np.where(np.isfinite(home), home, 1e9)
        return cls(model, budget, to, home)

    def queue_wh(
        self,
        r: int,
        queue: Sequence[int],
        end: float,
        available: float,
        legs: Sequence[float],
        carry: Sequence[float],
        required: Sequence[int],
    ) -> float:
        """Energy robot ``r`` spends on ``queue`` (task indices) ending at ``end``,
        then driving to a charger. ``legs[k]``: empty drive to the k-th task's
        pickup; waits for team-mates count as standing."""
        if not queue:
            return 0.0
        m = self.model
        empty = float(sum(legs))
        carried = float(sum(carry[t] for t in queue))
        share_extra = float(sum(carry[t] / required[t] for t in queue))
        standing = max(0.0, end - available - empty - carried)
        joules = (
            m.idle_w * standing
            + m.moving_w * (empty + carried)
            + (m.carrying_w - m.moving_w) * share_extra
        )
        return joules / 3600.0 + m.drive_wh(float(self.to_charger_s[queue[-1]]))

"""Traffic: how the fleet shares the floor, one interface with an implementation
per ``ExecutorParams.traffic``. :meth:`Executor.step` calls ``update(ctx)`` once a
tick, before the commands; nothing else in the tick knows which one runs.

- ``reactive`` (:class:`Reactive`): no plan between robots; each drives its own
  path keeping clear of the others, with the rules of :mod:`sim.executor.reactive`
  (give way, go round held floor, aside and parking once a second);
- ``planned`` (:class:`WindowedAStar`): windowed prioritized space-time A* for the
  whole fleet on a clock (RHCR), executed through the dependency graph
  (:mod:`sim.executor.planned`);
- ``pibt`` (:class:`GuidedPibt`): guided lifelong PIBT rolled a few steps ahead on
  events, teams planned first by space-time A*, executed through the same
  dependency graph (:mod:`sim.executor.pibt`).
"""

from __future__ import annotations

import math
from typing import Protocol

from sim.executor import aside, pibt, planned, reactive
from sim.executor.context import Context
from sim.executor.params import TRAFFIC_MODES
from sim.executor.parking import Parking, park_idle
from sim.executor.traffic_state import TrafficState

__all__ = ["GuidedPibt", "Reactive", "Traffic", "WindowedAStar", "build"]


class Traffic(Protocol):
    """One traffic policy: ``state`` is the planned layer's (None: no plan)."""

    name: str
    state: TrafficState | None

    def update(self, ctx: Context) -> None:
        """This tick's traffic decisions, before the robots' commands."""
        ...


class Reactive:
    """The reactive rules alone (round one's traffic): paths go round held floor
    and what was sensed, carrying teams give way in turn, idle robots move aside
    and park once every ``aside_check_s``."""

    name = "reactive"
    state: TrafficState | None = None

    def __init__(self, parking: Parking) -> None:
        self._parking = parking
        self._zone_key: tuple[str, ...] = ()
        self._last_aside = -math.inf

    def update(self, ctx: Context) -> None:
        """Replan into held floor and round sensed obstacles, right of way, and
        (once a second) idle robots aside and parked."""
        self._zone_key = reactive.replan_into_zones(ctx, self._zone_key)
        reactive.replan_blocked(ctx)
        reactive.right_of_way(ctx)
        now = ctx.fleet.time
        if now - self._last_aside >= ctx.params.aside_check_s:
            self._last_aside = now
            aside.move_aside(ctx)
            park_idle(ctx, self._parking, now)


class WindowedAStar:
    """Windowed prioritized space-time A* for the whole fleet every
    ``traffic_replan_s`` (sooner when a goal changes), executed through the
    dependency graph."""

    name = "planned"

    def __init__(self, ctx: Context) -> None:
        self.state: TrafficState | None = planned.build(ctx)

    def update(self, ctx: Context) -> None:
        """Moves done, a new plan when due, what each robot may drive to."""
        assert self.state is not None
        planned.update(ctx, self.state)


class GuidedPibt(WindowedAStar):
    """Guided lifelong PIBT on the planned layer's survey and execution: a plan
    when a goal changes or an agent runs low on moves (``traffic_low_moves``)."""

    name = "pibt"

    def __init__(self, ctx: Context) -> None:
        super().__init__(ctx)
        assert self.state is not None
        self.state.planner, self.state.running_low = pibt.plan, pibt.running_low


def build(ctx: Context, parking: Parking) -> Traffic:
    """The policy ``ctx.params.traffic`` names."""
    mode = ctx.params.traffic
    if mode == "reactive":
        return Reactive(parking)
    if mode == "planned":
        return WindowedAStar(ctx)
    if mode == "pibt":
        return GuidedPibt(ctx)
    raise ValueError(f"traffic: {mode!r} is not one of {', '.join(TRAFFIC_MODES)}")

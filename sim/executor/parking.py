"""Parking: idle robots with nothing to do wait at the scenario's ``parking``
places, each robot on its own, so they stand off the routes.

Both traffic modes use it: planned traffic drives an idle robot to its place in the
plan; the reactive rules send a robot idle for ``park_after_s`` there as they send
robots aside. A place is a robot's until it is given work. With every place taken,
or none in the scenario, idle robots keep off the routes as before (aside, or
pushed by the plan).
"""

from __future__ import annotations

import numpy as np

from sim.executor.context import Context
from sim.executor.parking_state import Parking
from sim.executor.routing import route

__all__ = ["Parking", "park_idle"]

_RETRY_S = 60.0  # a robot that did not reach its place tries again after this


def park_idle(ctx: Context, parking: Parking, now: float) -> None:
    """Reactive traffic: robots idle for ``park_after_s`` drive to their place."""
    if not len(parking.places):
        return
    fleet = ctx.fleet
    pts = fleet.points()
    wait = ctx.params.park_after_s
    for r in fleet.robots:
        if not r.online or r.task is not None or r.errand is not None or r.external:
            parking.idle_since.pop(r.index, None)
            continue
        since = parking.idle_since.setdefault(r.index, now)
        if r.aside or now - since < wait:
            continue
        if now - parking.sent_at.get(r.index, -np.inf) < _RETRY_S:
            continue  # it did not get there last time: not again at once
        spot = parking.place_of(r.index, pts[r.index])
        if spot is None or float(np.hypot(*(pts[r.index] - spot))) < 1.0:
            continue
        parking.sent_at[r.index] = now
        r.clear_motion()
        if route(ctx, r, (float(spot[0]), float(spot[1]))):
            r.aside = True
        else:
            r.clear_motion()

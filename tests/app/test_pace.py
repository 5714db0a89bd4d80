"""Estimates that learn the traffic: the pace factor from completed tasks."""

from __future__ import annotations

import pytest

from app.simulation import Pace, Simulation
from sim import generate_scenario


def test_pace_moves_toward_what_tasks_took_and_is_bounded() -> None:
    pace = Pace(weight=0.5)
    pace.learn(30.0, 20.0)  # took 1.5x the free-flow time
    assert pace.factor == pytest.approx(1.25)
    pace.learn(1000.0, 10.0)  # a freak is clipped to 4x
    assert pace.factor == pytest.approx(1.25 + 0.5 * (4.0 - 1.25))
    pace.learn(5.0, 0.0)  # nothing to learn from
    assert pace.factor == pytest.approx(2.625)


def test_later_estimates_allow_for_the_congestion_seen() -> None:
    """Each started task's estimate is its free-flow time times the pace learned
    from the tasks done before it started."""
    sc = generate_scenario(8, 30, 0.0, seed=2, release_span_s=200.0)
    sim = Simulation(sc, seed=0)
    sim.run(900)
    recs = [r for r in sim.records.values() if r.free_flow_s]
    assert recs and sim.pace.factor != 1.0
    for r in recs:
        assert r.estimated_s is not None and r.estimated_s >= 0.5 * r.free_flow_s
    assert any(r.estimated_s != r.free_flow_s for r in recs)

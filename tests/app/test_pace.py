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


def test_a_team_carry_is_estimated_at_the_formation_pace() -> None:
    """One team task on an open floor (thesis-sim1's shape): its estimate includes
    the formation's slower carry and its final approach. At a robot's speed it was
    71% short."""
    from sim import parse_scenario

    doc = {
        "name": "team-estimate",
        "map": {"width": 30.0, "height": 12.0, "resolution": 0.25, "racks": []},
        "robots": [
            {"id": f"r{k}", "pose": [1.0 + 1.5 * (k % 2), 1.0 + 1.5 * (k // 2), 0.0]}
            for k in range(4)
        ],
        "tasks": [
            {
                "id": "carry",
                "pickup": [3.0, 3.0],
                "dropoff": [25.0, 8.0],
                "robots_required": 4,
                "formation": {"spacing": 1.5},
            }
        ],
    }
    res = Simulation(parse_scenario(doc), seed=0).run(300)
    rec = res.tasks["carry"]
    assert rec.actual_s is not None and rec.estimated_s is not None
    assert abs(rec.actual_s - rec.estimated_s) / rec.estimated_s < 0.15


def test_team_tasks_learn_their_own_pace() -> None:
    """Team tasks teach the team pace and leave the robots' (the dispatcher's)
    alone: a team carry is slower than a robot's whatever the traffic."""
    sc = generate_scenario(6, 10, 0.3, seed=1)
    sim = Simulation(sc, seed=0)
    sim.run(900)
    teams = [r for r in sim.records.values() if len(r.robots) > 1 and r.actual_s]
    assert teams, "the scenario should have team tasks done"
    alone = Pace()
    for r in sorted(sim.records.values(), key=lambda r: r.ended_at or 0.0):
        if len(r.robots) == 1 and r.actual_s and r.free_flow_s:
            alone.learn(r.actual_s, r.free_flow_s)
    assert sim.pace.factor == pytest.approx(alone.factor)
    assert sim.team_pace.factor != 1.0

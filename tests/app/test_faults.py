"""Robots taken offline and back at random, through the API, while single tasks and
team carries run: nothing is lost and no team drives on short-handed."""

from __future__ import annotations

import random
from pathlib import Path

from fastapi.testclient import TestClient

from app.api import create_app
from tests.app.conftest import AUTH, advance, make_settings
from tests.app.test_api import SINGLE, TEAM

SINGLES = [
    SINGLE,
    {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 2.0, "y": 2.0}},
    {"pickup": {"x": 30.0, "y": 2.0}, "dropoff": {"x": 55.0, "y": 38.0}},
]


def test_random_maintenance_loses_nothing(tmp_path: Path) -> None:
    rng = random.Random(7)
    app = create_app(
        make_settings(f"sqlite:///{tmp_path / 'f.db'}", retry_budget=3), threaded=False
    )
    with TestClient(app) as c:
        ids = [c.post("/v1/tasks", json=b, headers=AUTH).json()["id"] for b in SINGLES]
        ids.append(c.post("/v1/tasks", json=TEAM, headers=AUTH).json()["id"])
        robots = [r["id"] for r in c.get("/v1/robots", headers=AUTH).json()]
        down: set[str] = set()
        # 400 s: idle robots drive off to the parking row and come back for work
        for step in range(800):
            if step < 240 and step % 15 == 0:
                rid = rng.choice(robots)
                verb = "online" if rid in down else "offline"
                assert (
                    c.post(f"/v1/robots/{rid}/{verb}", headers=AUTH).status_code == 200
                )
                (down.discard if verb == "online" else down.add)(rid)
            if step == 240:  # everyone back, so every task can finish
                for rid in list(down):
                    c.post(f"/v1/robots/{rid}/online", headers=AUTH)
                down.clear()
            advance(c, 0.5)
            fleet = {r["id"]: r for r in c.get("/v1/robots", headers=AUTH).json()}
            for team in c.get("/v1/teams", headers=AUTH).json():
                if team["stage"] in ("S1", "S2"):
                    # a team moves its load only with every member in service
                    assert all(fleet[m]["online"] for m in team["robots"]), team
            for tid in ids:
                t = c.get(f"/v1/tasks/{tid}", headers=AUTH).json()
                if t["status"] == "in_progress":
                    assert t["robots"] and all(
                        fleet[r]["online"] or fleet[r]["task"] != tid
                        for r in t["robots"]
                    ), t
            tasks = [c.get(f"/v1/tasks/{t}", headers=AUTH).json() for t in ids]
            if all(t["status"] in ("completed", "failed") for t in tasks):
                break
        for t in tasks:
            assert t["status"] in ("completed", "failed"), t
            if t["status"] == "failed":
                assert t["reason"], t
        assert sum(t["status"] == "completed" for t in tasks) >= 1

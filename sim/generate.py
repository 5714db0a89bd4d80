"""Generated warehouse scenarios for benchmarks: rack rows, docks, a fleet and tasks.

The layout scales with the fleet: rows of racks with aisles between them and a cross
aisle in the middle, docks along the bottom wall. Tasks carry a load from a dock to a
rack face or back (a team task from one open floor spot to another), so travel times
follow the aisles as in a real warehouse. Same arguments, same scenario.
"""

from __future__ import annotations

import math

import numpy as np

from sim.scenario import Scenario, parse_scenario
from sim.warehouse import Warehouse

__all__ = ["generate_scenario"]


def generate_scenario(
    robots: int,
    tasks: int,
    team_share: float = 0.1,
    seed: int = 0,
    max_team: int = 4,
    name: str | None = None,
    release_span_s: float = 0.0,
    cross_aisle_m: float = 0.0,
    team_spacing_m: float = 0.0,
    rows: int | None = None,
    blocks: int = 2,
) -> Scenario:
    """A warehouse with ``robots`` robots and ``tasks`` tasks, ``team_share`` of teams.

    Team tasks need 2 to ``max_team`` robots (never more than the fleet). Tasks are
    posted at random times over ``release_span_s`` seconds (0: all at the start).
    ``cross_aisle_m`` > 0 splits every rack in two with an aisle that wide, as
    real layouts do, so traffic is not funnelled through the aisles' ends.
    ``team_spacing_m`` > 0 sets team loads' floor spots in one row that far apart,
    pickup and dropoff spots alternating (default: two rows 3 m by 2 m apart, closer
    than two teams' footprints, any spot either). ``rows`` rows of racks (default:
    from the fleet's size) in ``blocks`` blocks side by side, 6 m apart.
    """
    if robots < 1 or tasks < 0:
        raise ValueError("need at least one robot and a non-negative number of tasks")
    if not 0.0 <= team_share <= 1.0:
        raise ValueError("team_share must lie in [0, 1]")
    if blocks < 1 or (rows is not None and rows < 1):
        raise ValueError("need at least one row and one block of racks")
    rng = np.random.default_rng(seed)
    if rows is None:
        rows = max(3, min(12, math.ceil(math.sqrt(robots) * 1.5)))
    spec = _layout(rows, blocks, cross_aisle_m)
    faces, docks, floor = _spots(spec, team_spacing_m)
    n_teams = round(tasks * team_share)
    team_ids = (
        set(rng.choice(tasks, size=n_teams, replace=False).tolist()) if tasks else set()
    )
    releases = (
        np.sort(rng.uniform(0.0, release_span_s, tasks)) if release_span_s > 0 else None
    )
    task_list = _tasks(
        rng, tasks, team_ids, robots, max_team, faces, docks, floor, team_spacing_m
    )
    if releases is not None:
        for j, t in enumerate(task_list):
            t["release_time"] = round(float(releases[j]), 2)
    starts = rng.choice(len(faces), size=min(robots, len(faces)), replace=False)
    robot_list = [
        {"id": f"r{i}", "pose": [*faces[int(s)], 0.0]} for i, s in enumerate(starts)
    ]
    if len(robot_list) < robots:
        raise ValueError(
            "the generated warehouse has too few parking spots for the fleet"
        )
    doc = {
        "name": name or f"generated-{robots}x{tasks}-s{seed}",
        "map": spec,
        "robots": robot_list,
        "tasks": task_list,
    }
    return parse_scenario(doc, str(doc["name"]))


_RACK_LEN, _RACK_DEPTH, _AISLE = 20.0, 1.2, 3.8
_BLOCK_GAP = 6.0  # between blocks
_DOCK_BAND = 10.0  # open floor along the bottom wall: docks, team spots
_RADIUS = 0.5


def _layout(rows: int, blocks: int, cross_aisle_m: float) -> dict[str, object]:
    """The map: ``rows`` rows of racks in ``blocks`` blocks above the dock band,
    each rack split by a cross aisle when ``cross_aisle_m`` > 0."""
    width = blocks * _RACK_LEN + (blocks - 1) * _BLOCK_GAP + 10.0
    height = _DOCK_BAND + rows * (_RACK_DEPTH + _AISLE) + 6.0
    racks = []
    for k in range(rows):
        y0 = _DOCK_BAND + _AISLE / 2 + k * (_RACK_DEPTH + _AISLE)
        for x0 in (5.0 + b * (_RACK_LEN + _BLOCK_GAP) for b in range(blocks)):
            if cross_aisle_m > 0:
                half = (_RACK_LEN - cross_aisle_m) / 2
                racks.append([x0, y0, x0 + half, y0 + _RACK_DEPTH])
                racks.append(
                    [x0 + _RACK_LEN - half, y0, x0 + _RACK_LEN, y0 + _RACK_DEPTH]
                )
            else:
                racks.append([x0, y0, x0 + _RACK_LEN, y0 + _RACK_DEPTH])
    return {"width": width, "height": height, "resolution": 0.5, "racks": racks}


Spot = list[float]


def _spots(
    spec: dict[str, object], team_spacing_m: float
) -> tuple[list[Spot], list[Spot], list[Spot]]:
    """Free places on the map: rack faces (work and robots' starts), docks along
    the bottom wall, and team loads' floor spots (one row ``team_spacing_m``
    apart, or two rows 3 m by 2 m apart)."""
    racks: list[list[float]] = spec["racks"]  # type: ignore[assignment]
    width = float(spec["width"])  # type: ignore[arg-type]
    height = float(spec["height"])  # type: ignore[arg-type]
    wh = Warehouse(
        width, height, 0.5, tuple((r[0], r[1], r[2], r[3]) for r in racks), _RADIUS
    )

    def free_spot(x: float, y: float) -> Spot | None:
        try:
            wh.cell_of((x, y))
        except ValueError:
            return None
        return [round(x, 2), round(y, 2)]

    faces = []
    for x0, y0, x1, y1 in racks:
        for y in (y0 - 0.9, y1 + 0.9):
            for x in np.arange(x0 + 1.0, x1 - 0.5, 2.0):
                p = free_spot(float(x), y)
                if p is not None:
                    faces.append(p)
    docks = [
        p
        for x in np.arange(4.0, width - 3.0, 5.0)
        if (p := free_spot(float(x), 2.0)) is not None
    ]
    if team_spacing_m > 0:
        floor = [
            p
            for x in np.arange(6.0, width - 6.0, team_spacing_m)
            if (p := free_spot(float(x), 6.5)) is not None
        ]
    else:
        floor = [
            p
            for x in np.arange(6.0, width - 6.0, 3.0)
            for y in (5.5, 7.5)
            if (p := free_spot(float(x), y)) is not None
        ]
    return faces, docks, floor


def _tasks(
    rng: np.random.Generator,
    tasks: int,
    team_ids: set[int],
    robots: int,
    max_team: int,
    faces: list[Spot],
    docks: list[Spot],
    floor: list[Spot],
    team_spacing_m: float,
) -> list[dict[str, object]]:
    """``tasks`` tasks: those in ``team_ids`` team carries between floor spots,
    the rest single carries between a dock and a rack face, either way."""
    out: list[dict[str, object]] = []
    for j in range(tasks):
        if j in team_ids and robots >= 2:
            if team_spacing_m > 0:
                # loads are picked up from even spots and set down on odd ones, so a
                # team never carries onto a load that another team is forming round
                a = 2 * int(rng.integers((len(floor) + 1) // 2))
                b = 2 * int(rng.integers(len(floor) // 2)) + 1
            else:
                a, b = rng.choice(len(floor), size=2, replace=False)
            size = int(rng.integers(2, min(max_team, robots) + 1))
            out.append(
                {
                    "id": f"t{j}",
                    "pickup": floor[a],
                    "dropoff": floor[b],
                    "robots_required": size,
                    "formation": {"spacing": 2.0},
                }
            )
            continue
        dock = docks[int(rng.integers(len(docks)))]
        face = faces[int(rng.integers(len(faces)))]
        pick, drop = (dock, face) if rng.random() < 0.5 else (face, dock)
        out.append(
            {
                "id": f"t{j}",
                "pickup": pick,
                "dropoff": drop,
                "priority": int(rng.choice([20, 50, 50, 50, 90])),
            }
        )
    return out

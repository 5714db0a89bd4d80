"""Operations benchmark: a shift with batteries, chargers and deadlines.

A generated layout (40 robots by default, cross aisles), chargers for a tenth of the
fleet and parking places along the top wall, robots starting at a random charge
between 35% and 100%, tasks posted at random over the whole shift, 30% of them with a
deadline. The same shift runs three ways, each as ``dispatcher simulate`` runs it:

- ``operations``: batteries, battery-feasible allocation, the ``lateness`` objective;
- ``infinite``: the same tasks with no battery model (the thesis' case);
- ``blind``: batteries, but deadline-blind: the ``completion`` objective and no
  urgency by slack.

    python bench/operations.py [--hours H] [--robots N] [--tasks-per-hour K]
                               [--runs operations infinite blind] [--jobs J]

It prints, per run: tasks done, throughput (tasks per hour of the shift), robots that
ran flat, charges and charging time, the lowest charge, on-time share of the tasks
with a deadline, the largest lateness, how many late tasks raised ``task.at_risk``
first and how long before their deadline, and the real-time factor. The issue's
targets: ``ran_flat`` 0 and every task done; throughput at least 0.9x ``infinite``;
on-time share above ``blind``; every late task warned first; faster than real time.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from allocation import DispatcherParams, Objective  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from sim import Scenario, Warehouse, generate_scenario, parse_scenario  # noqa: E402

BATTERY = {
    "capacity_wh": 400.0,
    "idle_w": 20.0,
    "moving_w": 80.0,
    "carrying_w": 120.0,
    "charge_w": 600.0,
}


def shift(
    robots: int, hours: float, per_hour: float, seed: int = 0, battery: bool = True
) -> Scenario:
    """The shift's scenario (see the module docstring)."""
    tasks = round(per_hour * hours)
    base = generate_scenario(
        robots,
        tasks,
        0.05,
        seed=seed,
        release_span_s=hours * 3600.0,
        cross_aisle_m=4.0,
        team_spacing_m=5.0,
    )
    doc = base.model_dump(mode="json", exclude_none=True)
    m = base.map
    wh = Warehouse.from_spec(m, base.robot_model.radius)
    rng = np.random.default_rng(seed + 1)

    def row(y: float, n: int, kind: str) -> list[dict[str, Any]]:
        xs = np.linspace(4.0, m.width - 4.0, n)
        out = []
        for k, x in enumerate(xs):
            wh.cell_of((float(x), y), f"{kind} {k}")  # free, or the bench is wrong
            out.append(
                {
                    "name": f"{kind}-{k + 1}",
                    "kind": kind,
                    "x": round(float(x), 2),
                    "y": y,
                }
            )
        return out

    top = m.height
    doc["locations"] = row(top - 1.5, max(1, robots // 10), "charger") + row(
        top - 4.0, max(1, robots // 4), "parking"
    )
    for t in doc["tasks"]:
        t.pop("pickup_location", None)
        t.pop("dropoff_location", None)
        if rng.random() < 0.3:
            t["deadline"] = round(t.get("release_time", 0.0) + rng.uniform(120, 300), 1)
    if battery:
        doc["robot_model"]["battery"] = dict(BATTERY)
        for r in doc["robots"]:
            r["battery"] = round(float(rng.uniform(0.35, 1.0)), 3)
    doc["name"] = f"shift-{robots}r-{hours:g}h"
    return parse_scenario(doc, doc["name"])


def run(name: str, robots: int, hours: float, per_hour: float) -> dict[str, Any]:
    """One of the three runs; its simulate metrics."""
    scenario = shift(robots, hours, per_hour, battery=name != "infinite")
    # deadline-blind: the completion objective, and no urgency by slack either
    params = (
        DispatcherParams(
            objective=Objective.COMPLETION, urgent_slack_s=0.0, replan_queued=True
        )
        if name == "blind"
        else DispatcherParams(objective=Objective.LATENESS, replan_queued=True)
    )
    sim = Simulation(scenario, seed=0, dispatcher=params)
    try:
        res = sim.run(max_time=hours * 3600.0 + 1800.0)
    except Exception as exc:  # some errors do not survive the trip between processes
        raise RuntimeError(
            f"{name} at t={sim.time:.1f} s:\n{traceback.format_exc()}"
        ) from exc
    return res.metrics


def line(name: str, m: dict[str, Any], hours: float) -> str:
    """One run's figures."""
    done, total = m["tasks_completed"], m["tasks_total"]
    span_h = (m["makespan_s"] or hours * 3600.0) / 3600.0
    b = m.get("battery") or {}
    d = m.get("deadlines") or {}
    on_time = d.get("on_time", 0) / d["tasks"] if d.get("tasks") else float("nan")
    lead = d.get("warning_lead_s") or {}
    return (
        f"{name:<11} done {done}/{total}  throughput {done / span_h:6.1f}/h  "
        f"ran_flat {b.get('ran_flat', '-')}  charges {b.get('charges', '-')} "
        f"({b.get('charging_s', 0) / 3600:.1f} h)  min_soc {b.get('min_soc', '-')}  "
        f"on time {d.get('on_time', '-')}/{d.get('tasks', '-')} ({on_time:.1%})  "
        f"max late {d.get('max_lateness_s', '-')} s  warned "
        f"{d.get('warned', '-')}/{d.get('late', '-')} (lead min "
        f"{lead.get('min', '-')} s, median {lead.get('median', '-')} s)  "
        f"RTF {m['real_time_factor']}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--robots", type=int, default=40)
    ap.add_argument("--tasks-per-hour", type=float, default=850.0)
    ap.add_argument(
        "--runs",
        nargs="+",
        default=["operations", "infinite", "blind"],
        choices=["operations", "infinite", "blind"],
    )
    ap.add_argument("--jobs", type=int, default=2, help="runs side by side")
    ap.add_argument("--json", type=Path, help="also write every run's metrics here")
    args = ap.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = {
            name: pool.submit(run, name, args.robots, args.hours, args.tasks_per_hour)
            for name in args.runs
        }
        results = {name: f.result() for name, f in futures.items()}
    print(
        f"{args.hours:g} h shift, {args.robots} robots, "
        f"{args.tasks_per_hour:g} tasks/h posted, 30% with deadlines"
    )
    for name, m in results.items():
        print(line(name, m, args.hours))
    if "operations" in results and "infinite" in results:
        ops, inf = results["operations"], results["infinite"]
        ratio = (ops["tasks_completed"] / (ops["makespan_s"] or 1)) / (
            inf["tasks_completed"] / (inf["makespan_s"] or 1)
        )
        print(f"throughput operations / infinite: {ratio:.3f}x (target >= 0.9)")
    if "operations" in results and "blind" in results:
        share = {
            k: results[k]["deadlines"]["on_time"] / results[k]["deadlines"]["tasks"]
            for k in ("operations", "blind")
        }
        print(
            f"on time: lateness {share['operations']:.1%} vs completion "
            f"{share['blind']:.1%}"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

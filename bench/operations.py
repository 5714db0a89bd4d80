"""Operations benchmark: a shift with batteries, chargers and deadlines.

A generated layout (40 robots by default, cross aisles), chargers for a quarter of
the fleet (``--chargers``) and parking places along the top wall, robots starting at
a random charge between 35% and 100%, tasks posted at random over the whole shift,
30% of them with a deadline. The same shift runs three ways, each as ``dispatcher
simulate`` runs it:

- ``operations``: batteries, battery-feasible allocation, the ``lateness`` objective;
- ``infinite``: the same tasks with no battery model (the thesis' case);
- ``blind``: batteries, but deadline-blind: the ``completion`` objective and no
  urgency by slack.

    python bench/operations.py [--hours H] [--robots N] [--tasks-per-hour K]
                               [--chargers C] [--variant operations infinite blind]
                               [--jobs J] [--results DIR] [--fresh]

Chargers must keep up with what the fleet draws, or the shift is bound by energy
whatever the dispatcher does: with a charger for a tenth of the fleet (4 x 600 W for
40 robots) a busy 8-hour shift drew about 2.6 kW against 2.4 kW of chargers that
also lose time to travel and short top-ups, and ran out after six hours. The bench
prints the balance: the chargers' power beside the fleet's mean draw (estimated
from the ``infinite`` run's travel once it is there).

Variants run one after another (``--jobs`` side by side) and each prints as it ends;
its metrics are saved under ``--results`` (``bench/results/operations/``), and a run
of the same shift later loads them instead of running that variant again, so an
8-hour shift can be measured a variant at a time across sessions.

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
import subprocess
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from allocation import DispatcherParams, Objective  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from sim import Scenario, Warehouse, generate_scenario, parse_scenario  # noqa: E402

VARIANTS = ("operations", "infinite", "blind")
RESULTS = Path(__file__).resolve().parent / "results" / "operations"

BATTERY = {
    "capacity_wh": 400.0,
    "idle_w": 20.0,
    "moving_w": 80.0,
    "carrying_w": 120.0,
    "charge_w": 600.0,
}


def shift(
    robots: int,
    hours: float,
    per_hour: float,
    seed: int = 0,
    battery: bool = True,
    due_share: float = 0.3,
    due_in_s: tuple[float, float] = (120.0, 300.0),
    open_floor: bool = True,
    chargers: int | None = None,
) -> Scenario:
    """The shift's scenario (see the module docstring): ``due_share`` of the tasks
    due ``due_in_s`` after posting; ``open_floor`` False keeps the generator's
    default layout (no cross aisles, team spots close together); ``chargers``
    defaults to a quarter of the fleet."""
    tasks = round(per_hour * hours)
    layout = {"cross_aisle_m": 4.0, "team_spacing_m": 5.0} if open_floor else {}
    base = generate_scenario(
        robots, tasks, 0.05, seed=seed, release_span_s=hours * 3600.0, **layout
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
    n_chargers = max(1, robots // 4) if chargers is None else chargers
    doc["locations"] = row(top - 1.5, n_chargers, "charger") + row(
        top - 4.0, max(1, robots // 4), "parking"
    )
    for t in doc["tasks"]:
        t.pop("pickup_location", None)
        t.pop("dropoff_location", None)
        if rng.random() < due_share:
            due = rng.uniform(*due_in_s)
            t["deadline"] = round(t.get("release_time", 0.0) + due, 1)
    if battery:
        doc["robot_model"]["battery"] = dict(BATTERY)
        for r in doc["robots"]:
            r["battery"] = round(float(rng.uniform(0.35, 1.0)), 3)
    doc["name"] = f"shift-{robots}r-{hours:g}h"
    return parse_scenario(doc, doc["name"])


def run(
    name: str, robots: int, hours: float, per_hour: float, chargers: int
) -> dict[str, Any]:
    """One of the three runs; its simulate metrics."""
    scenario = shift(
        robots, hours, per_hour, battery=name != "infinite", chargers=chargers
    )
    # deadline-blind: the completion objective, and no urgency by slack either
    params = (
        DispatcherParams(
            objective=Objective.COMPLETION, urgent_slack_s=0.0, replan_queued=True
        )
        if name == "blind"
        else DispatcherParams(objective=Objective.LATENESS, replan_queued=True)
    )
    sim = Simulation(scenario, seed=0, dispatcher=params)
    wall0 = time.perf_counter()
    mark = [1800.0]

    def progress(s: Simulation) -> None:
        if s.time >= mark[0]:
            mark[0] += 1800.0
            done = s.ended
            rtf = s.time / max(1e-9, time.perf_counter() - wall0)
            print(f"  {name}: t={s.time / 3600:.1f} h, {done} ended, RTF {rtf:.1f}")

    try:
        res = sim.run(max_time=hours * 3600.0 + 1800.0, on_tick=progress)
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


def _git(*args: str) -> str:
    """What ``git args`` prints in the bench's checkout."""
    return subprocess.run(
        ["git", *args],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parent,
        check=True,
    ).stdout.strip()


def commit() -> str:
    """The commit measured (``+``: with changes not committed)."""
    try:
        head = _git("rev-parse", "--short", "HEAD")
        dirty = _git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+" if dirty else "")


def saved_path(
    folder: Path, name: str, robots: int, hours: float, per_hour: float, chargers: int
) -> Path:
    """Where one variant's metrics for these shift parameters are kept."""
    return folder / f"shift-{robots}r-{hours:g}h-{per_hour:g}ph-{chargers}c-{name}.json"


def energy_balance(robots: int, chargers: int, infinite: dict[str, Any] | None) -> str:
    """The chargers' power beside what the fleet draws: its mean over the
    ``infinite`` run's travel when there is one (half of it carrying), else the
    range from all idle to all carrying."""
    b = BATTERY
    supply = chargers * b["charge_w"] / 1000.0
    head = f"energy: {chargers} chargers x {b['charge_w']:g} W = {supply:.1f} kW"
    if infinite is None or not infinite.get("makespan_s"):
        lo, hi = robots * b["idle_w"] / 1000.0, robots * b["carrying_w"] / 1000.0
        return f"{head}; the fleet draws {lo:.1f} kW idle to {hi:.1f} kW all carrying"
    span = infinite["makespan_s"]
    moving = infinite["sum_travel_s"] / span  # robots on the move, on average
    move_w = (b["moving_w"] + b["carrying_w"]) / 2.0
    draw = (moving * move_w + (robots - moving) * b["idle_w"]) / 1000.0
    return (
        f"{head}; the fleet drew about {draw:.1f} kW in the infinite run "
        f"({moving:.1f} of {robots} robots moving on average): "
        f"{supply / draw:.2f}x"
    )


def load_saved(path: Path) -> dict[str, Any] | None:
    """A variant's saved metrics, or None if absent or unreadable (run it again)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and "tasks_completed" in doc else None


def save(path: Path, metrics: dict[str, Any]) -> None:
    """Write ``metrics`` whole or not at all (a killed run leaves no half file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(metrics, indent=1))
    tmp.replace(path)


def compare(results: dict[str, dict[str, Any]]) -> list[str]:
    """The lines comparing the variants that are there."""
    out = []
    if "operations" in results and "infinite" in results:
        ops, inf = results["operations"], results["infinite"]
        ratio = (ops["tasks_completed"] / (ops["makespan_s"] or 1)) / (
            inf["tasks_completed"] / (inf["makespan_s"] or 1)
        )
        out.append(f"throughput operations / infinite: {ratio:.3f}x (target >= 0.9)")
    if "operations" in results and "blind" in results:
        share = {
            k: results[k]["deadlines"]["on_time"] / results[k]["deadlines"]["tasks"]
            for k in ("operations", "blind")
        }
        out.append(
            f"on time: lateness {share['operations']:.1%} vs completion "
            f"{share['blind']:.1%} (target: lateness higher)"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--robots", type=int, default=40)
    ap.add_argument("--tasks-per-hour", type=float, default=850.0)
    ap.add_argument(
        "--chargers", type=int, help="how many chargers (default: robots // 4)"
    )
    ap.add_argument(
        "--variant",
        "--runs",
        dest="variants",
        nargs="+",
        default=list(VARIANTS),
        choices=VARIANTS,
        help="which variants to run, one after another (default all three)",
    )
    ap.add_argument("--jobs", type=int, default=1, help="variants side by side")
    ap.add_argument(
        "--results",
        type=Path,
        default=RESULTS,
        help="folder of saved results: a variant saved there for the same shift is "
        "not run again, a finished one is saved as it ends (default %(default)s)",
    )
    ap.add_argument("--fresh", action="store_true", help="ignore saved results")
    ap.add_argument("--json", type=Path, help="also write every run's metrics here")
    args = ap.parse_args()
    print(
        f"{args.hours:g} h shift, {args.robots} robots, "
        f"{args.tasks_per_hour:g} tasks/h posted, 30% with deadlines",
        flush=True,
    )
    chargers = max(1, args.robots // 4) if args.chargers is None else args.chargers
    if chargers < 1:
        ap.error("--chargers: needs at least one charger")
    shape = (args.robots, args.hours, args.tasks_per_hour, chargers)
    print(energy_balance(args.robots, chargers, None), flush=True)
    results: dict[str, dict[str, Any]] = {}
    for name in VARIANTS:
        saved = (
            None if args.fresh else load_saved(saved_path(args.results, name, *shape))
        )
        if saved is not None:
            results[name] = saved
            at = saved.get("commit", "?")
            print(line(name, saved, args.hours) + f"  (saved, at {at})", flush=True)
    todo = [n for n in args.variants if n not in results]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        futures = {pool.submit(run, name, *shape): name for name in todo}
        for f in as_completed(futures):
            name = futures[f]
            results[name] = f.result() | {"commit": commit()}
            save(saved_path(args.results, name, *shape), results[name])
            print(line(name, results[name], args.hours), flush=True)
    if "infinite" in results:
        print(energy_balance(args.robots, chargers, results["infinite"]))
    for text in compare(results):
        print(text)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

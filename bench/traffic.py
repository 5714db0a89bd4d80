"""Traffic benchmark: the figures of the planned-traffic issue, measured by running
dense generated warehouses as ``dispatcher simulate`` runs them.

For each case it prints, beside the allocator's own free-flow plan for the same
tasks (``dispatcher allocate``, no traffic): tasks done, collisions, failures caused by
traffic (blocked, stalled, could not form), the makespan and its ratio to the plan's,
robot-seconds on tasks against the planned travel, the mean absolute estimate error,
deadlock episodes, the share of wall time spent planning, and tasks per robot-hour
against the free-flow bound. First, for each traffic mode, one robot of quick-20
alone on the floor for six trips: its mean |estimate error| (the issue's goal: within
5% under PIBT, as the reactive rules keep it).

    python bench/traffic.py [--quick] [--cases NAME ...] [--max-time S]
                            [--traffic reactive|planned|pibt|all]
                            [--replan-queued off|on|auto ...] [--time-budget S]

``--replan-queued`` runs each case with the dispatcher's setting (default ``auto``,
as ``simulate`` runs; ``off auto`` prints the old behaviour beside it).
``--time-budget 0`` gives the batch allocator no search time, which makes runs
repeatable on a loaded machine (the default, 0.2 s, is wall-clock time).

The issue's targets: every task done, 0 collisions, 0 traffic failures, makespan at
most 1.3x the plan, robot-seconds at most 1.25x planned travel, mean |estimate
error| at most 15%, no deadlock episode, planning at most 15% of wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocation import DispatcherParams, allocate  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from app.world import build_world  # noqa: E402
from sim import Scenario, generate_scenario, parse_scenario  # noqa: E402
from sim.executor import ExecutorParams  # noqa: E402

TRAFFIC_FAILURES = ("blocked", "stalled", "could not form")


@dataclass(frozen=True)
class Case:
    """One generated warehouse: ``release_span_s`` 0 posts every task at t=0."""

    name: str
    robots: int
    tasks: int
    rows: int | None = None
    blocks: int = 2
    cross_aisle_m: float = 3.5
    release_span_s: float = 0.0

    def scenario(self) -> Scenario:
        """The case's scenario (seed 0, 10% team tasks, team spots 5 m apart)."""
        return generate_scenario(
            self.robots,
            self.tasks,
            0.1,
            seed=0,
            release_span_s=self.release_span_s,
            cross_aisle_m=self.cross_aisle_m,
            team_spacing_m=5.0,
            rows=self.rows,
            blocks=self.blocks,
            name=self.name,
        )


CASES = {
    "dense-40": Case("dense-40", 40, 160, rows=8, blocks=2),
    "dense-80": Case("dense-80", 80, 320, rows=10, blocks=3),
    "default-50": Case("default-50", 50, 200, cross_aisle_m=0.0),
    "flow-50": Case("flow-50", 50, 200, release_span_s=540.0),
    "flow-100": Case("flow-100", 100, 400, release_span_s=540.0),
    "flow-200": Case("flow-200", 200, 800, release_span_s=540.0),
}
QUICK = {"quick-20": Case("quick-20", 20, 80, rows=5, blocks=2)}


REPLAN: dict[str, bool | Literal["auto"]] = {"off": False, "on": True, "auto": "auto"}


def measure(
    case: Case,
    max_time: float,
    traffic: str,
    replan: str = "auto",
    budget_s: float = 0.2,
) -> dict[str, Any]:
    """Run ``case`` with ``traffic`` and its free-flow plan; the figures as a dict."""
    sc = case.scenario()
    plan = allocate(build_world(sc).problem(), "auto", "completion", 1.0, 0)
    t0 = time.perf_counter()
    params = ExecutorParams(traffic=traffic)
    sim = Simulation(
        sc,
        seed=0,
        executor=params,
        dispatcher=DispatcherParams(
            replan_queued=REPLAN[replan], time_budget_s=budget_s
        ),
    )
    m = sim.run(max_time).metrics
    wall = time.perf_counter() - t0
    spent = sum(sim.executor.timers.values()) + sim.timers["allocation"]
    failures = m["failures"].values()
    makespan = m["makespan_s"]
    free = plan.objectives.makespan_s
    hours = case.robots * (m["sim_time_s"] / 3600.0)
    return {
        "case": f"{case.name} [{traffic}, replan queued {replan}]",
        "done": f"{m['tasks_completed']}/{m['tasks_total']}",
        "collisions": sum(m["collisions"].values()),
        "traffic_failures": sum(
            any(w in f for w in TRAFFIC_FAILURES) for f in failures
        ),
        "makespan_s": makespan,
        "free_flow_makespan_s": round(free, 1),
        "makespan_ratio": round(makespan / free, 2) if makespan and free else None,
        "robot_s_on_tasks": m["sum_travel_s"],
        "planned_travel_s": round(plan.objectives.travel_s, 1),
        "travel_ratio": round(m["sum_travel_s"] / plan.objectives.travel_s, 2)
        if plan.objectives.travel_s
        else None,
        "mean_abs_estimate_error": m["estimates"]["mean_abs_relative_error"],
        "deadlocks": m["deadlocks"]["detected"],
        "rescues": m["traffic"]["rescues"],
        "planning_share": m["time_share"]["planning"],
        "tasks_per_robot_hour": round(m["tasks_completed"] / hours, 1)
        if hours
        else None,
        "free_flow_per_robot_hour": round(
            m["tasks_total"] / (case.robots * free / 3600.0), 1
        )
        if free
        else None,
        "waiting_s": m["traffic"]["waiting_s"],
        "lost_per_robot_s": {
            k: round(v / case.robots, 1)
            for k, v in m["traffic"]["lost_robot_s"].items()
        },
        "replans": m["traffic"]["replans"],
        "pibt_step_ms": m["traffic"]["pibt_step_ms"],
        "planning_s": round(m["time_share"]["planning"] * spent, 2),
        "sim_time_s": m["sim_time_s"],
        "wall_s": round(wall, 1),
    }


def alone(mode: str, trips: int = 6) -> tuple[float, float]:
    """One robot of quick-20 on its first ``trips`` tasks, nobody else on the floor:
    the mean |estimate error| of its trips and the makespan (the traffic layer's
    cost to a robot driving alone)."""
    doc = QUICK["quick-20"].scenario().model_dump(mode="json", exclude_none=True)
    doc["robots"] = doc["robots"][:1]
    doc["tasks"] = [t for t in doc["tasks"] if t.get("robots_required", 1) == 1]
    doc["tasks"] = doc["tasks"][:trips]
    sim = Simulation(
        parse_scenario(doc, "alone"), seed=0, executor=ExecutorParams(traffic=mode)
    )
    res = sim.run(max_time=4000.0)
    errors = [
        abs(r.actual_s - r.estimated_s) / r.estimated_s
        for r in res.tasks.values()
        if r.actual_s and r.estimated_s
    ]
    return float(np.mean(errors)), float(res.metrics["makespan_s"] or 0.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one 20-robot case only")
    ap.add_argument("--cases", nargs="*", choices=sorted(CASES), help="which cases")
    ap.add_argument("--max-time", type=float, default=4000.0, metavar="S")
    ap.add_argument(
        "--traffic",
        choices=("reactive", "planned", "pibt", "all"),
        default="all",
        help="which traffic layer to run (default all three, side by side)",
    )
    ap.add_argument(
        "--replan-queued",
        nargs="+",
        choices=sorted(REPLAN),
        default=["auto"],
        help="the dispatcher's replan_queued, one run each (default auto)",
    )
    ap.add_argument(
        "--time-budget",
        type=float,
        default=0.2,
        metavar="S",
        help="the batch allocator's search budget (default 0.2; 0: repeatable runs)",
    )
    args = ap.parse_args()
    cases = (
        list(QUICK.values())
        if args.quick
        else [CASES[n] for n in (args.cases or CASES)]
    )
    every = ("reactive", "planned", "pibt")
    for mode in every if args.traffic == "all" else (args.traffic,):
        err, span = alone(mode)
        print(
            f"alone [{mode}]: one robot, six trips: mean |estimate error| {err:.1%} "
            f"(<= 5%), makespan {span} s"
        )
    modes = every if args.traffic == "all" else (args.traffic,)
    runs = ((c, m, q) for c in cases for m in modes for q in args.replan_queued)
    for case, mode, replan in runs:
        r = measure(case, args.max_time, mode, replan, args.time_budget)
        print(
            f"{r['case']}: {r['done']} done, {r['collisions']} collisions, "
            f"{r['traffic_failures']} traffic failures, {r['deadlocks']} deadlock "
            f"episodes, {r['rescues']} watchdog rescues, {r['waiting_s']} robot-s "
            "waiting on the way"
        )
        print(
            f"  makespan {r['makespan_s']} s vs free-flow plan "
            f"{r['free_flow_makespan_s']} s: {r['makespan_ratio']}x (target <= 1.3); "
            f"robot-seconds {r['robot_s_on_tasks']} vs planned {r['planned_travel_s']}:"
            f" {r['travel_ratio']}x (<= 1.25)"
        )
        err = r["mean_abs_estimate_error"]
        print(
            f"  mean |estimate error| "
            f"{'-' if err is None else f'{err:.0%}'} (<= 15%); planning "
            f"{r['planning_share']:.0%} of wall time (<= 15%); "
            f"{r['tasks_per_robot_hour']} tasks per robot-hour (free-flow bound "
            f"{r['free_flow_per_robot_hour']}); {r['sim_time_s']} s simulated in "
            f"{r['wall_s']} s"
        )
        lost = r["lost_per_robot_s"]
        over = (
            round(r["makespan_s"] - r["free_flow_makespan_s"], 1)
            if r["makespan_s"]
            else None
        )
        print(
            f"  makespan lost over the plan: {over} s; per robot: travel slower than "
            f"planned {lost['travel_slower_than_planned']} s, waiting in traffic "
            f"{lost['waiting_in_traffic']} s, team members waiting "
            f"{lost['team_members_waiting']} s, idle while work waits "
            f"{lost['idle_while_work_waits']} s"
        )
        per = r["planning_s"] / max(r["replans"], 1) * 1e3
        print(
            f"  planning {r['planning_s']} s over {r['replans']} plans: "
            f"{per:.1f} ms per plan and its execution"
            + (
                f"; one PIBT step of the fleet {r['pibt_step_ms']} ms "
                f"(<= 1 ms at 80 robots, 5 ms at 500)"
                if r["pibt_step_ms"] is not None
                else ""
            )
        )
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

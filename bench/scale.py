"""Scale benchmark: the figures of the 500-robot issue, this tree beside a baseline
(the round-2 start, 9b4657d, by default), measured in the same run, one process each,
one at a time.

For 50, 100, 200 and 500 robots on generated layouts with cross aisles (a block of
racks per 125 robots, at least two; made by this tree's generator and given to every
tree as the same scenario file), under guided PIBT where the tree has it (``--traffic``;
9b4657d has only the reactive rules), it runs ``dispatcher simulate`` as the product
runs it (the Simulation, its metrics JSON) for a stretch of simulated time and prints
the real-time factor (simulated over wall seconds, to three places),
the executor tick (median, p99) and the time shares (control, planning, allocation,
world). Two workloads: ``flow`` (4 tasks a robot, posted over 540 s, as a WMS
would) and ``busy`` (every task posted at t=0, so every robot works). Then the tick
median of thesis-sim1 and thesis-sim2 as their simulate JSON reports it.

    python bench/scale.py [--sizes 50 100 200 500] [--base REF] [--quick]
                          [--traffic pibt|planned|reactive] [--time-budget S]

``--base`` is a git ref checked out into a temporary worktree (default 9b4657d);
``--base none`` skips it. The issue's targets: RTF >= 40 at 50 robots, >= 10 at 200,
>= 2 at 500; tick median <= 0.3 ms in thesis-sim1 and <= 0.6 ms in thesis-sim2, on a
machine where 9b4657d made RTF 8 / 1.4 / 0.3 and ticks 0.84 / 0.98 ms; elsewhere
as ratios to 9b4657d in the same run (printed): RTF at least 5x, 7x and 6.7x, ticks
at most 0.36x and 0.61x.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BASE = "9b4657d"
# simulated seconds measured: flow long enough for its robots to be busy
SIM_S = {
    "flow": {50: 300.0, 100: 240.0, 200: 180.0, 500: 90.0},
    "busy": {50: 120.0, 100: 90.0, 200: 60.0, 500: 30.0},
}
TARGET_RTF = {50: 40.0, 200: 10.0, 500: 2.0}
TARGET_TICK = {"thesis-sim1": 0.3, "thesis-sim2": 0.6}
RATIO_RTF = {50: 5.0, 200: 7.0, 500: 6.7}  # this / 9b4657d, at least
RATIO_TICK = {"thesis-sim1": 0.36, "thesis-sim2": 0.61}  # this / 9b4657d, at most

WORKER = r"""
import inspect, json, sys, time
from app.simulation import Simulation
from sim import load_scenario
import sim.executor as executor
import scenarios
kind, arg, sim_s, mode = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
budget = float(sys.argv[5]) if sys.argv[5] != "default" else None
if kind == "thesis":
    sim = Simulation(load_scenario(scenarios.path(arg)))
    traffic = "default"
else:
    # the layout comes from this tree's generator, as a scenario file every tree reads
    params = {}
    if "traffic" in inspect.signature(executor.ExecutorParams).parameters:
        params["traffic"] = mode
    traffic = params.get("traffic", "reactive (the tree has no other traffic)")
    from allocation import DispatcherParams
    dispatcher = None if budget is None else DispatcherParams(time_budget_s=budget)
    sim = Simulation(
        load_scenario(arg), seed=0, executor=executor.ExecutorParams(**params),
        dispatcher=dispatcher,
    )
m = sim.run(sim_s).metrics
out = {k: m[k] for k in ("real_time_factor", "controller", "time_share",
       "tasks_completed", "tasks_total", "sim_time_s", "wall_time_s",
       "collisions", "formation")}
out["traffic"] = traffic
print(json.dumps(out))
"""

GENERATE = r"""
import json, sys
from sim import generate_scenario
kind, n, path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
span = 540.0 if kind == "flow" else 0.0
sc = generate_scenario(n, 4 * n, 0.1, seed=0, release_span_s=span,
                       cross_aisle_m=3.5, team_spacing_m=5.0,
                       blocks=max(2, -(-n // 125)))
data = sc.model_dump(mode="json", by_alias=True, exclude_defaults=True)
with open(path, "w") as f:
    json.dump(data, f)
"""


def generate(kind: str, n: int, folder: Path) -> Path:
    """The workload's scenario file, made by this tree's generator."""
    path = folder / f"{kind}-{n}.json"
    subprocess.run(
        [sys.executable, "-c", GENERATE, kind, str(n), str(path)],
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        check=True,
    )
    return path


def run(
    tree: Path,
    kind: str,
    arg: str,
    sim_s: float,
    traffic: str = "pibt",
    budget: float | None = None,
) -> dict[str, Any]:
    """One measurement in a fresh process importing from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    spend = "default" if budget is None else str(budget)
    out = subprocess.run(
        [sys.executable, "-c", WORKER, kind, arg, str(sim_s), traffic, spend],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1:]}
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    if result.get("wall_time_s"):  # the JSON rounds it to a tenth: below 1 too coarse
        result["real_time_factor"] = round(
            result["sim_time_s"] / result["wall_time_s"], 3
        )
    return result


def _carry_mm(m: dict[str, Any]) -> str:
    errs = [f["carry_max_interdistance_error_m"] for f in m.get("formation", [])]
    errs = [e for e in errs if e is not None]
    return f"{max(errs) * 1e3:.3f}" if errs else "-"


def _line(label: str, m: dict[str, Any]) -> str:
    if "error" in m:
        return f"  {label:<6} failed: {m['error']}"
    c, s = m["controller"], m["time_share"]
    return (
        f"  {label:<6} RTF {m['real_time_factor']:>6}  tick median "
        f"{c['tick_median_ms']:>8} ms p99 {c['tick_p99_ms']:>8} ms  control "
        f"{s['control']:.2f} planning {s['planning']:.2f} allocation "
        f"{s['allocation']:.2f} world {s['world']:.2f}  done "
        f"{m['tasks_completed']}/{m['tasks_total']} in {m['sim_time_s']} s  "
        f"collisions {sum(m['collisions'].values())}  carry max {_carry_mm(m)} mm"
        f"  traffic {m.get('traffic', '?')}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 500])
    ap.add_argument("--workloads", nargs="+", default=["flow", "busy"])
    ap.add_argument("--base", default=BASE, help="git ref, or 'none'")
    ap.add_argument("--quick", action="store_true", help="a third of the time")
    ap.add_argument(
        "--traffic",
        default="pibt",
        help="traffic of the generated runs where a tree has it (pibt, planned, "
        "reactive)",
    )
    ap.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="S",
        help="the batch search's wall-clock budget in the generated runs (default: "
        "the dispatcher's, 0.2 s per 5 s batch, which alone caps the real-time "
        "factor at 25; 0 gives every tree CNP's plans)",
    )
    args = ap.parse_args()
    trees: list[tuple[str, Path]] = [("this", ROOT)]
    tmp = None
    if args.base != "none":
        tmp = tempfile.mkdtemp(prefix="scale-base-")
        subprocess.run(
            ["git", "worktree", "add", "--detach", "-f", tmp, args.base],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        trees.append(("base", Path(tmp)))
    scale = 3.0 if args.quick else 1.0
    files = tempfile.mkdtemp(prefix="scale-scenarios-")
    try:
        print("== thesis scenarios: executor tick median (simulate JSON) ==")
        for name, target in TARGET_TICK.items():
            ticks = []
            for label, tree in trees:
                m = run(tree, "thesis", name, 600.0)
                tick = m.get("controller", {}).get("tick_median_ms")
                ticks.append(tick)
                print(
                    f"  {name} {label:<14} tick median {tick} ms (target <= "
                    f"{target} ms)  carry max {_carry_mm(m)} mm"
                )
            if len(ticks) == 2 and all(ticks):
                print(
                    f"  {name} this / base: {ticks[0] / ticks[1]:.2f}x "
                    f"(goal <= {RATIO_TICK[name]}x of 9b4657d)"
                )
        for work in args.workloads:
            for n in args.sizes:
                sim_s = SIM_S[work].get(n, 60.0) / scale
                goal = TARGET_RTF.get(n)
                print(
                    f"== {n} robots, {work}, {sim_s:g} s simulated"
                    + (f" (target RTF >= {goal:g})" if goal else "")
                    + " =="
                )
                path = generate(work, n, Path(files))
                rtf = []
                for label, tree in trees:
                    m = run(
                        tree, work, str(path), sim_s, args.traffic, args.time_budget
                    )
                    rtf.append(m.get("real_time_factor"))
                    print(_line(label[:6], m), flush=True)
                if len(rtf) == 2 and all(rtf):
                    goal_x = RATIO_RTF.get(n)
                    print(
                        f"  RTF this / base: {rtf[0] / rtf[1]:.2f}x"
                        + (f" (goal >= {goal_x}x of 9b4657d)" if goal_x else "")
                    )
    finally:
        shutil.rmtree(files, ignore_errors=True)
        if tmp is not None:
            subprocess.run(
                ["git", "worktree", "remove", "--force", tmp],
                cwd=ROOT,
                check=False,
                capture_output=True,
            )


if __name__ == "__main__":
    main()

"""Scale benchmark: the figures of the 500-robot issue, this tree beside a baseline
(today's main by default), measured in the same run, one process each, one at a time.

For 50, 100, 200 and 500 robots on generated layouts with cross aisles (a block of
racks per 125 robots, at least two), planned traffic on, it runs ``dispatcher
simulate`` as the product runs it (the Simulation, its metrics JSON) for a stretch
of simulated time and prints the real-time factor,
the executor tick (median, p99) and the time shares (control, planning, allocation,
world). Two workloads: ``flow`` (4 tasks a robot, posted over 540 s, as a WMS
would) and ``busy`` (every task posted at t=0, so every robot works). Then the tick
median of thesis-sim1 and thesis-sim2 as their simulate JSON reports it.

    python bench/scale.py [--sizes 50 100 200 500] [--base REF] [--quick]

``--base`` is a git ref checked out into a temporary worktree (default ``main``'s
state before the scale work, 5899fab); ``--base none`` skips it.
The issue's targets: RTF >= 40 at 50 robots, >= 10 at 200, >= 2 at 500; tick median
<= 0.3 ms in thesis-sim1 and <= 0.6 ms in thesis-sim2.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BASE = "5899fab"
# simulated seconds measured: flow long enough for its robots to be busy
SIM_S = {
    "flow": {50: 300.0, 100: 240.0, 200: 180.0, 500: 90.0},
    "busy": {50: 120.0, 100: 90.0, 200: 60.0, 500: 30.0},
}
TARGET_RTF = {50: 40.0, 200: 10.0, 500: 2.0}
TARGET_TICK = {"thesis-sim1": 0.3, "thesis-sim2": 0.6}

WORKER = r"""
import json, sys, time
from app.simulation import Simulation
from sim import generate_scenario, load_scenario
from sim.executor import ExecutorParams
import scenarios
kind, arg, sim_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
if kind == "thesis":
    sim = Simulation(load_scenario(scenarios.path(arg)))
else:
    n = int(arg)
    span = 540.0 if kind == "flow" else 0.0
    sc = generate_scenario(n, 4 * n, 0.1, seed=0, release_span_s=span,
                           cross_aisle_m=3.5, team_spacing_m=5.0,
                           blocks=max(2, -(-n // 125)))
    sim = Simulation(sc, seed=0, executor=ExecutorParams(traffic="planned"))
m = sim.run(sim_s).metrics
print(json.dumps({k: m[k] for k in ("real_time_factor", "controller", "time_share",
                  "tasks_completed", "tasks_total", "sim_time_s", "wall_time_s",
                  "collisions", "formation")}))
"""


def run(tree: Path, kind: str, arg: str, sim_s: float) -> dict[str, Any]:
    """One measurement in a fresh process importing from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run(
        [sys.executable, "-c", WORKER, kind, arg, str(sim_s)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1:]}
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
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
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 500])
    ap.add_argument("--workloads", nargs="+", default=["flow", "busy"])
    ap.add_argument("--base", default=BASE, help="git ref, or 'none'")
    ap.add_argument("--quick", action="store_true", help="a third of the time")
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
        trees.append(("main", Path(tmp)))
    scale = 3.0 if args.quick else 1.0
    try:
        print("== thesis scenarios: executor tick median (simulate JSON) ==")
        for name, target in TARGET_TICK.items():
            for label, tree in trees:
                m = run(tree, "thesis", name, 600.0)
                tick = m.get("controller", {}).get("tick_median_ms")
                print(
                    f"  {name} {label:<14} tick median {tick} ms (target <= "
                    f"{target} ms)  carry max {_carry_mm(m)} mm"
                )
        for work in args.workloads:
            for n in args.sizes:
                sim_s = SIM_S[work].get(n, 60.0) / scale
                goal = TARGET_RTF.get(n)
                print(
                    f"== {n} robots, {work}, planned traffic, {sim_s:g} s simulated"
                    + (f" (target RTF >= {goal:g})" if goal else "")
                    + " =="
                )
                for label, tree in trees:
                    print(_line(label[:6], run(tree, work, str(n), sim_s)), flush=True)
    finally:
        if tmp is not None:
            subprocess.run(
                ["git", "worktree", "remove", "--force", tmp],
                cwd=ROOT,
                check=False,
                capture_output=True,
            )


if __name__ == "__main__":
    main()

"""Simulation benchmark: the figures of issue 4, measured by running the scenarios.

- thesis-sim1 / thesis-sim2: carry max inter-distance error, final heading error,
  S1 convergence after the team assembles (noise off);
- the same with localisation noise 1 cm and actuation noise 5%, over several seeds;
- warehouse-demo: tasks completed, collisions, real-time factor (one process, one core);
- a generated warehouse of 50 robots and 200 tasks (10% teams), posted over ten
  minutes as a WMS would, in a layout with cross aisles: completion,
  collisions, real-time factor, and the share of time in control, planning,
  allocation and the world step;
- estimated against actual task durations (mean and worst relative error).

    python bench/simulate.py [--quick] [--seeds N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import scenarios  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from sim import Noise, generate_scenario, load_scenario  # noqa: E402

CARRY_TARGET = {"thesis-sim1": 0.001, "thesis-sim2": 0.002}  # m
THESIS = {"thesis-sim1": "7.5 mm", "thesis-sim2": "18 mm"}


def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


def _team(metrics: dict[str, Any]) -> dict[str, Any]:
    return metrics["formation"][0]


def thesis(seeds: int) -> None:
    print("== thesis scenarios (noise off) ==")
    for name, target in CARRY_TARGET.items():
        m = Simulation(load_scenario(scenarios.path(name))).run(600).metrics
        f = _team(m)
        err, head, s1 = (
            f["carry_max_interdistance_error_m"],
            f["final_heading_error_rad"],
            f["s1_converged_s"],
        )
        print(
            f"{name}: completed {m['tasks_completed']}/{m['tasks_total']}, carry max "
            f"error {err * 1e3:.3f} mm (target <= {target * 1e3:g} mm, thesis "
            f"{THESIS[name]}) {_ok(err <= target)}; final heading error {head:.5f} rad "
            f"(< 0.01) {_ok(head < 0.01)}; S1 {s1:.2f} s after assembling (< 10 s) "
            f"{_ok(s1 < 10)}; makespan {m['makespan_s']:.1f} s; collisions "
            f"{sum(m['collisions'].values())}"
        )
    print("== with noise: localisation sigma 1 cm, actuation 5% ==")
    for name in CARRY_TARGET:
        errs = []
        for seed in range(seeds):
            sim = Simulation(
                load_scenario(scenarios.path(name)), seed=seed, noise=Noise(0.01, 0.05)
            )
            m = sim.run(600).metrics
            errs.append(_team(m)["carry_max_interdistance_error_m"])
            done = m["tasks_completed"] == m["tasks_total"]
            if not done:
                print(f"  {name} seed {seed}: NOT completed")
        worst = max(errs)
        print(
            f"{name}: carry max error over {seeds} seeds "
            f"{', '.join(f'{e * 1e3:.1f}' for e in errs)} mm; worst {worst * 1e3:.1f} "
            f"mm (target < 30 mm, thesis real robots 60 mm) {_ok(worst < 0.03)}"
        )


def _run_line(label: str, m: dict[str, Any]) -> None:
    shares = ", ".join(f"{k} {v:.0%}" for k, v in m["time_share"].items())
    print(
        f"{label}: {m['tasks_completed']}/{m['tasks_total']} completed, "
        f"{m['tasks_failed']} failed; collisions {m['collisions']}; deadlocks "
        f"{m['deadlocks']['detected']} (resolved {m['deadlocks']['resolved']}); "
        f"replans {m['replans']}"
    )
    print(
        f"  {m['sim_time_s']:.0f} s simulated in {m['wall_time_s']:.1f} s wall: "
        f"{m['real_time_factor']}x real time; tick median "
        f"{m['controller']['tick_median_ms']} ms, p99 {m['controller']['tick_p99_ms']}"
        f" ms; time in {shares}"
    )
    e = m["estimates"]
    print(
        f"  estimated vs actual task durations over {e['tasks']} tasks: mean "
        f"{e['mean_relative_error']:+.1%} (mean |error| "
        f"{e['mean_abs_relative_error']:.1%}), worst {e['worst_relative_error']:+.1%}"
    )


def fleets(quick: bool) -> None:
    print("== warehouse-demo ==")
    m = Simulation(load_scenario(scenarios.path("warehouse-demo"))).run(3600).metrics
    _run_line("warehouse-demo", m)
    print(
        f"  all 30 done {_ok(m['tasks_completed'] == 30)}; zero collisions "
        f"{_ok(sum(m['collisions'].values()) == 0)}; >= 20x real time "
        f"{_ok(m['real_time_factor'] >= 20)}"
    )
    if quick:
        return
    print(
        "== generated: 50 robots, 200 tasks (10% teams) posted over 10 minutes; racks "
        "split by 3.5 m cross aisles, team loads 5 m apart =="
    )
    sc = generate_scenario(
        50, 200, 0.1, seed=0, release_span_s=600, cross_aisle_m=3.5, team_spacing_m=5.0
    )
    m = Simulation(sc).run(7200).metrics
    _run_line(sc.name, m)
    print(
        f"  all done {_ok(m['tasks_completed'] == 200)}; zero collisions "
        f"{_ok(sum(m['collisions'].values()) == 0)}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the 50-robot run")
    parser.add_argument("--seeds", type=int, default=3, help="noise seeds per scenario")
    args = parser.parse_args()
    thesis(args.seeds)
    fleets(args.quick)


if __name__ == "__main__":
    main()

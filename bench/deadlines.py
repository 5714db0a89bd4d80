"""Deadlines by default: a busy shift run with the old defaults beside ``auto``.

20 robots, 420 tasks posted over 40 minutes, half of them due 150-400 s after
posting, batteries, the generator's default layout. The same shift runs, as
``dispatcher simulate`` runs it, with:

- ``blind``: the old defaults, ``--objective completion --replan-queued off``;
- ``auto``: today's defaults (lateness and replanning once deadlines are in play).

    python bench/deadlines.py [--robots N] [--tasks K] [--minutes M] [--seed S]

It prints, per run: tasks done, on-time share, the largest lateness, the lowest
charge (the reserve is 10%), the late tasks warned first, and the real-time factor.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocation import DispatcherParams  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from bench.operations import shift  # noqa: E402

RUNS = {
    "blind": DispatcherParams(objective="completion", replan_queued=False),
    "auto": DispatcherParams(),
}


def run(name: str, args: argparse.Namespace) -> dict[str, Any]:
    """One run's simulate metrics."""
    hours = args.minutes / 60.0
    scenario = shift(
        args.robots,
        hours,
        args.tasks / hours,
        seed=args.seed,
        due_share=0.5,
        due_in_s=(150.0, 400.0),
        open_floor=False,
        chargers=max(1, args.robots // 10),  # as the shift had them
    )
    sim = Simulation(scenario, seed=args.seed, dispatcher=RUNS[name])
    return sim.run(max_time=args.minutes * 60.0 + 1800.0).metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--tasks", type=int, default=420)
    ap.add_argument("--minutes", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(
        f"{args.robots} robots, {args.tasks} tasks over {args.minutes:g} min, "
        "half due 150-400 s after posting",
        flush=True,
    )
    for name in RUNS:
        m = run(name, args)
        d, b = m["deadlines"], m["battery"]
        print(
            f"{name:<6} done {m['tasks_completed']}/{m['tasks_total']}  on time "
            f"{d['on_time']}/{d['tasks']} ({d['on_time'] / max(1, d['tasks']):.1%})  "
            f"max late {d['max_lateness_s']} s  warned {d['warned']}/{d['late']}  "
            f"min_soc {b['min_soc']}  RTF {m['real_time_factor']}",
            flush=True,
        )


if __name__ == "__main__":
    main()

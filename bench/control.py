"""Controller benchmark: tick time of the S2 (carry) controller.

A tick builds every task (formation, navigation, wheel and obstacle limits) and solves
every HQP level. Printed for n = 3, 4, 6, 10 robots with 0, 3 and 10 obstacle points
sensed, median and p99 over a carried run, with OSQP workspaces kept across ticks and,
in the same run, set up afresh every level. Each figure is the best of five runs;
``cpu`` is the process's CPU time per tick, which leaves out what the host takes.

    python bench/control.py [--ticks N]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from control import (  # noqa: E402
    DiffDrive,
    Formation,
    FormationController,
    HQPSolver,
    integrate,
    offset_points,
)

TARGETS = {4: 0.5, 10: 1.5}  # median ms


def measure(
    n: int, n_obstacles: int, ticks: int, reuse: bool, repeats: int = 5
) -> tuple[float, float, float, str]:
    """Wall-clock median and p99 and CPU-time median of a tick (ms), each the best of
    ``repeats`` runs (this VM's wall time wanders by tens of percent between identical
    runs), and the stages seen."""
    runs = [_measure_once(n, n_obstacles, ticks, reuse) for _ in range(repeats)]
    return (
        min(r[0] for r in runs),
        min(r[1] for r in runs),
        min(r[2] for r in runs),
        runs[0][3],
    )


def _measure_once(
    n: int, n_obstacles: int, ticks: int, reuse: bool
) -> tuple[float, float, float, str]:
    model = DiffDrive()
    f = Formation.polygon(n, 2.0)
    ctl = FormationController(f, model, solver=HQPSolver(reuse=reuse))
    poses = np.column_stack([f.offsets, np.zeros(n)])
    ctl.set_goal(40.0, 5.0, 0.3)
    radius = float(np.hypot(*f.offsets.T).max()) + 1.6
    angles = np.linspace(0, 2 * np.pi, n_obstacles, endpoint=False) + 0.3
    ring = radius * np.column_stack([np.cos(angles), np.sin(angles)])
    times, cpu, stages = [], [], set()
    for k in range(ticks + 20):
        pts = offset_points(poses, model.offset)
        centre = pts.mean(axis=0)
        # each obstacle point is sensed by one member and shared with the team
        seen = [np.zeros((0, 2)) for _ in range(n)]
        for q, point in enumerate(ring + centre):
            seen[q % n] = np.vstack([seen[q % n], point[None]])
        c0, t0 = time.process_time(), time.perf_counter()
        commands, report = ctl.step(poses, 0.05, seen)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if k >= 20:
            times.append(dt)
            cpu.append(dc)
            stages.add(report.stage.value)
        poses = integrate(poses, commands, 0.05)
    times.sort()
    p99 = times[min(len(times) - 1, int(0.99 * len(times)))]
    return (
        statistics.median(times) * 1e3,
        p99 * 1e3,
        statistics.median(cpu) * 1e3,
        "/".join(sorted(stages)),
    )


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=400)
    args = ap.parse_args()
    print("tick = build tasks + solve every HQP level (S2: formation, then navigation)")
    print(
        f"{'robots':>6} {'obst':>4} | {'kept median':>11} {'p99':>7} {'cpu':>6} | "
        f"{'fresh median':>12} {'p99':>7} | {'speed-up':>8} | stage  target"
    )
    sizes = [(n, k) for n in (3, 4, 6, 10) for k in (0, 3, 10)]
    # all kept-workspace runs first, then all fresh ones: interleaving them let the
    # fresh runs' thousands of discarded OSQP objects slow the kept runs that followed
    kept = {}
    for n, obstacles in sizes:
        gc.collect()
        kept[(n, obstacles)] = measure(n, obstacles, args.ticks, True)
    for n, obstacles in sizes:
        gc.collect()
        fm, fp, _, _ = measure(n, obstacles, args.ticks, False)
        km, kp, kc, stages = kept[(n, obstacles)]
        target = f"median < {TARGETS[n]} ms" if n in TARGETS else ""
        print(
            f"{n:>6} {obstacles:>4} | {km:>8.3f} ms {kp:>7.3f} {kc:>6.3f} | "
            f"{fm:>9.3f} ms {fp:>7.3f} | {fm / km:>7.1f}x | {stages:<6} {target}"
        )


if __name__ == "__main__":
    main()

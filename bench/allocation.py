"""Allocation benchmark: CNP, local search and Tabu on generated warehouses.

Prints, for the thesis grid (robots {2, 5, 10} x tasks {5, 10, 20, 40}) and for 20 x 200
and 50 x 1000: each method's objective and compute time, Tabu's gain over CNP, what
``auto`` chooses beside the thesis' Fig. 3.16, the speed targets, and the quality of
Tabu against the assignment lower bound on single-robot instances.

    python bench/allocation.py            # everything (about two minutes)
    python bench/allocation.py --quick    # small sizes only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

# run as a script, this file's folder comes first on sys.path and its name would shadow
# the allocation package; the project root takes its place
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocation import (  # noqa: E402
    FirstOf,
    MaxRuntime,
    NoImprovement,
    Objective,
    Problem,
    Schedule,
    allocate,
    assignment_bound,
    contract_net,
    default_stop,
    local_search,
    tabu_search,
)
from app.world import build_world  # noqa: E402
from sim import generate_scenario  # noqa: E402

# thesis ch. 3 figures (5 robots unless stated): compute s and travel s
THESIS = {
    (5, 5): "CNP 5.13 s, TS-10 91.26 s compute; TS-10 travel 1.9% below CNP",
    (5, 40): "CNP 67.78 s, TS-10 8777.51 s compute; TS-10 travel 38% below CNP",
    (2, 10): "CNP 4.89 s, TS-10 58.78 s compute; travel CNP 891.99 s, TS-10 596.68 s",
    (
        10,
        10,
    ): "CNP 24.28 s, TS-10 767.12 s compute; travel CNP 628.81 s, TS-10 565.54 s",
}
FIG_3_16 = {
    (2, 5): "TS-1",
    (2, 10): "TS-4",
    (2, 20): "TS-1",
    (2, 40): "TS-4",
    (5, 5): "CNP",
    (5, 10): "TS-1",
    (5, 20): "CNP",
    (5, 40): "CNP",
    (10, 5): "CNP",
    (10, 10): "CNP",
    (10, 20): "CNP",
    (10, 40): "CNP",
}


def problem_of(
    n: int, m: int, seed: int, team_share: float = 0.1
) -> tuple[Problem, float]:
    """A generated warehouse problem and the seconds its cost matrix took."""
    world = build_world(generate_scenario(n, m, team_share=team_share, seed=seed))
    t0 = time.perf_counter()
    p = world.problem()
    return p, time.perf_counter() - t0


def grid(sizes: list[tuple[int, int]], objective: Objective, seed: int) -> None:
    """One line per size: CNP, LS, Tabu (stopping rule), auto, thesis beside."""
    print(
        f"\n== Thesis grid and large sizes, objective {objective.value}, "
        f"generated warehouses (seed {seed}, 10% team tasks) =="
    )
    print(
        f"{'robots x tasks':>14} {'matrix':>8} | {'CNP s':>9} {'ms':>7} | {'LS s':>9} "
        f"{'ms':>7} | {'Tabu s':>9} {'ms':>8} {'iter':>5} {'gain':>6} | "
        f"{'auto':>5} {'Fig3.16':>7}"
    )
    for n, m in sizes:
        p, matrix_s = problem_of(n, m, seed)
        cnp = contract_net(p, objective)
        ls = local_search(p, objective, cnp.schedule.queues)
        budget = 2.0
        tabu = tabu_search(p, objective, cnp.schedule.queues, stop=default_stop(budget))
        auto = allocate(p, "auto", objective, time_budget_s=budget)
        c, lv, tv = (
            x.of(objective) for x in (cnp.objectives, ls.objectives, tabu.objectives)
        )
        print(
            f"{n:>6} x {m:<6} {matrix_s:>7.2f}s | {c:>9.1f} {cnp.compute_s * 1e3:>7.2f}"
            f" | {lv:>9.1f} {ls.compute_s * 1e3:>7.2f} | {tv:>9.1f} "
            f"{tabu.compute_s * 1e3:>8.1f} {tabu.iterations:>5} "
            f"{100 * (1 - tv / c):>5.1f}%"
            f" | {auto.method:>5} {FIG_3_16.get((n, m), '-'):>7}"
        )
        if (n, m) in THESIS:
            print(f"{'':>16}thesis {n} x {m}: {THESIS[(n, m)]}")


def _median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def targets(seeds: list[int], quick: bool) -> None:
    """The speed targets of the allocation issue, measured here."""
    print("\n== Speed targets ==")
    for objective in (Objective.TRAVEL, Objective.COMPLETION):
        cnp_ms, tabu_ms, gains = [], [], []
        for seed in seeds:
            p, _ = problem_of(10, 40, seed)
            cnp_ms.append(_median_ms(lambda p=p, o=objective: contract_net(p, o), 7))
            res = tabu_search(p, objective, stop=default_stop(2.0))
            tabu_ms.append(res.compute_s * 1e3)
            gains.append(
                1 - res.objectives.of(objective) / res.seed_objectives.of(objective)
            )
        print(
            f"10 x 40 {objective.value:>10}: CNP median "
            f"{statistics.median(cnp_ms):.2f} ms "
            f"(target < 5 ms); Tabu to its stopping rule: median "
            f"{statistics.median(tabu_ms):.1f} ms, worst {max(tabu_ms):.1f} ms "
            f"(target < 100 ms), {100 * statistics.mean(gains):.1f}% below CNP "
            f"(seeds {seeds})"
        )
    if quick:
        return
    p, matrix_s = problem_of(50, 1000, seeds[0])
    for objective in (Objective.TRAVEL, Objective.COMPLETION):
        cnp = contract_net(p, objective)
        res = tabu_search(
            p,
            objective,
            cnp.schedule.queues,
            stop=FirstOf(MaxRuntime(2.0), NoImprovement(10**9)),
        )
        c, t = cnp.objectives.of(objective), res.objectives.of(objective)
        print(
            f"50 x 1000 {objective.value:>8}: CNP {cnp.compute_s:.3f} s "
            "(target < 0.5 s); "
            f"Tabu in a 2 s budget ({res.compute_s:.2f} s, "
            f"{res.iterations} iterations): "
            f"{c:.0f} -> {t:.0f} s, {100 * (1 - t / c):.2f}% better than CNP "
            f"(target > 0); cost matrix {matrix_s:.1f} s"
        )


def quality(sizes: list[tuple[int, int, float]], seeds: list[int], grid_sizes) -> None:
    """Tabu objective over the assignment bound, single-robot instances, travel."""
    print(
        "\n== Quality against the assignment lower bound "
        "(travel, single-robot tasks) =="
    )
    for n, m in grid_sizes:
        ratios = []
        for seed in seeds:
            p, _ = problem_of(n, m, seed, team_share=0.0)
            res = tabu_search(p, Objective.TRAVEL, stop=default_stop(2.0))
            ratios.append(res.objectives.travel_s / assignment_bound(p))
        print(
            f"{n:>4} x {m:<5} stopping rule: Tabu/bound "
            + " ".join(f"{r:.4f}" for r in ratios)
        )
    for n, m, budget in sizes:
        goal = {(10, 40): 1.03, (20, 200): 1.02, (50, 1000): 1.05}[(n, m)]
        for seed in seeds:
            p, _ = problem_of(n, m, seed, team_share=0.0)
            bound = assignment_bound(p)
            cnp = contract_net(p, Objective.TRAVEL)
            res = tabu_search(
                p,
                Objective.TRAVEL,
                cnp.schedule.queues,
                stop=FirstOf(MaxRuntime(budget), NoImprovement(10**9)),
            )
            spent = cnp.compute_s + res.compute_s
            print(
                f"{n:>4} x {m:<5} seed {seed}: "
                f"CNP/bound {cnp.objectives.travel_s / bound:.4f}"
                f", Tabu/bound {res.objectives.travel_s / bound:.4f} in {spent:.2f} s "
                f"(goal <= {goal} within {budget:g} s)"
            )
    print("-- with 10% team tasks (the bound ignores waiting) --")
    for n, m, budget in sizes:
        p, _ = problem_of(n, m, seeds[0], team_share=0.1)
        bound = assignment_bound(p)
        res = tabu_search(
            p, Objective.TRAVEL, stop=FirstOf(MaxRuntime(budget), NoImprovement(10**9))
        )
        sched = Schedule(p, res.schedule.queues)
        print(
            f"{n:>4} x {m:<5}: Tabu/bound {res.objectives.travel_s / bound:.4f}, "
            f"waiting {100 * sched.waiting() / sched.travel:.1f}% of travel"
        )


def main() -> None:
    """Run every section; --quick skips the large sizes."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    thesis = [(n, m) for n in (2, 5, 10) for m in (5, 10, 20, 40)]
    big = [] if args.quick else [(20, 200), (50, 1000)]
    t0 = time.perf_counter()
    grid(thesis + big, Objective.TRAVEL, seeds[0])
    grid([(10, 40), *big], Objective.COMPLETION, seeds[0])
    targets(seeds, args.quick)
    goal_sizes = [(10, 40, 0.1)] + (
        [] if args.quick else [(20, 200, 1.0), (50, 1000, 10.0)]
    )
    quality(goal_sizes, seeds, [(5, 10), (10, 20), (5, 40)])
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

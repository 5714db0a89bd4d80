"""Allocation benchmark: CNP, local search and Tabu on generated warehouses.

Prints, for the thesis grid (robots {2, 5, 10} x tasks {5, 10, 20, 40}) and for 20 x 200
and 50 x 1000: each method's objective and compute time, Tabu's gain over CNP, what
``auto`` chooses beside the thesis' Fig. 3.16, the speed targets, the quality of Tabu
against the assignment lower bound on single-robot instances, and on team instances (a
fifth of the tasks need 2-4 robots) the search beside the search without its
ruin-and-recreate step, an exact synchronised CP-SAT model given 10 s, and the lower
bound (the team section needs ``pip install '.[bench]'``).

    python bench/allocation.py            # everything (about six minutes)
    python bench/allocation.py --quick    # small sizes only
    python bench/allocation.py --teams    # the team instances only
"""

from __future__ import annotations

import argparse
import importlib.util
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
    TabuParams,
    allocate,
    assignment_bound,
    contract_net,
    default_stop,
    local_search,
    lower_bound,
    queues_of,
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


def _cpsat():
    """bench/cpsat_reference.py, loaded beside this file."""
    path = Path(__file__).with_name("cpsat_reference.py")
    spec = importlib.util.spec_from_file_location("cpsat_reference", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


_POLISH_MAX_TASKS = 60  # above this CP-SAT cannot even load a plan in 10 s here


def teams(sizes: list[tuple[int, int, float]], seeds: list[int], ref_s: float) -> None:
    """Team instances: objective of the search without and with ruin and recreate,
    and ``auto``, over a CP-SAT reference given ``ref_s`` and over the lower bound."""
    ref = _cpsat()
    print(
        "\n== Team instances (20% team tasks of 2-4 robots): search over an exact "
        f"synchronised CP-SAT model given {ref_s:g} s, and over the lower bound =="
    )
    print(
        f"{'size':>12} {'seed':>4} {'objective':>10} | {'no R&R':>8} {'tabu':>8} "
        f"{'ms':>6} {'auto':>8} | {'CP-SAT':>8} {'status':>8} | {'bound':>8} | "
        f"{'tabu/ref':>8} {'old/ref':>8} {'tabu/bnd':>8} {'room':>7}"
    )
    print(
        "(room: how much better CP-SAT makes the tabu plan in the same time, started "
        "from it)"
    )
    worst: dict[tuple[int, int], float] = {}
    for n, m, budget in sizes:
        for seed in seeds:
            p, _ = problem_of(n, m, seed, team_share=0.2)
            for objective in (Objective.TRAVEL, Objective.COMPLETION):
                # first, before numpy's thread pools are awake to compete with it
                r = ref.cpsat_reference(p, objective, ref_s)
                cnp = contract_net(p, objective)
                old = tabu_search(
                    p,
                    objective,
                    cnp.schedule.queues,
                    params=TabuParams(ruin_size=0),
                    stop=default_stop(max(0.0, budget - cnp.compute_s)),
                )
                new = allocate(p, "tabu", objective, time_budget_s=budget)
                auto = allocate(p, "auto", objective, time_budget_s=budget)
                bound = lower_bound(p, objective)
                o, v = old.objectives.of(objective), new.objectives.of(objective)
                # how much CP-SAT, started from our plan, still finds in the same time
                room = "-"
                if m <= _POLISH_MAX_TASKS:
                    polish = ref.cpsat_reference(
                        p, objective, ref_s, hint=queues_of(p, new.plan)
                    )
                    if polish.objectives is not None:
                        room = f"{100 * (1 - polish.objectives.of(objective) / v):.1f}%"

                rv = None if r.objectives is None else r.objectives.of(objective)
                ratio = "-" if rv is None else f"{v / rv:.4f}"
                old_ratio = "-" if rv is None else f"{o / rv:.4f}"
                if rv is not None:
                    key = (n, m)
                    worst[key] = max(worst.get(key, 0.0), v / rv)
                print(
                    f"{n:>5} x {m:<4} {seed:>4} {objective.value:>10} | {o:>8.1f} "
                    f"{v:>8.1f} {new.compute_s * 1e3:>6.0f} "
                    f"{auto.objectives.of(objective):>8.1f} | "
                    f"{'-' if rv is None else f'{rv:.1f}':>8} {r.status:>8} | "
                    f"{bound:>8.1f} | {ratio:>8} {old_ratio:>8} {v / bound:>8.4f} "
                    f"{room:>7}",
                    flush=True,
                )
    for (n, m), w in worst.items():
        budget = next(b for nn, mm, b in sizes if (nn, mm) == (n, m))
        print(
            f"{n} x {m}: worst tabu/CP-SAT {w:.4f} within {budget:g} s (goal <= 1.00)"
        )


def main() -> None:
    """Run every section; --quick skips the large sizes."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--teams", action="store_true", help="only the team instances")
    ap.add_argument("--reference-s", type=float, default=10.0)
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    team_sizes = [(5, 40, 0.2), (10, 40, 0.2)]
    if not args.quick:
        team_sizes.append((20, 200, 2.0))
    if args.teams:
        t0 = time.perf_counter()
        teams(team_sizes, seeds, args.reference_s)
        print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")
        return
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
    teams(team_sizes, seeds, args.reference_s)
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

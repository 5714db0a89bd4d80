"""Cost matrices from a travel-time oracle (thesis Eq. 3.9, the pre-estimated matrix).

The library never sees a map: it is handed an oracle that answers travel times between
points in bulk, and asks it once per problem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from allocation.energy import EnergyBudget
from allocation.errors import InfeasibleTask, InvalidInput
from allocation.oracle import TravelTimeOracle, pairwise_times
from allocation.problem import Robot, Task

__all__ = ["CostMatrix", "Problem", "QueueCosts"]


@dataclass(frozen=True, eq=False)
class CostMatrix:
    """Travel times between a problem's places, in seconds (Eq. 3.9).

    ``carry[j]``: pickup j to dropoff j (t_jj). ``trans[i, j]``: dropoff i to pickup j
    (t_ij). ``start[r, j]``: robot r's position to pickup j. ``from_node`` stacks
    ``trans`` over ``start`` and adds a zero column, shape ``(m + n, m + 1)``: row u is
    where node u ends (task u's dropoff, or robot u - m's position); column m is
    "nowhere".
    """

    carry: np.ndarray
    trans: np.ndarray
    start: np.ndarray
    from_node: np.ndarray

    @cached_property
    def from_node_rows(self) -> list[list[float]]:
        """``from_node`` as nested lists, for the scalar loops of plan evaluation."""
        return self.from_node.tolist()

    @classmethod
    def build(
        cls, robots: Sequence[Robot], tasks: Sequence[Task], oracle: TravelTimeOracle
    ) -> CostMatrix:
        """Ask ``oracle`` for every time a plan over these robots and tasks can need."""
        m, n = len(tasks), len(robots)
        pick = [t.pickup for t in tasks]
        drop = [t.dropoff for t in tasks]
        if m:
            carry = pairwise_times(oracle, pick, drop)
            trans = np.asarray(oracle.times(drop, pick), dtype=float).reshape(m, m)
            start = np.asarray(
                oracle.times([r.position for r in robots], pick), dtype=float
            ).reshape(n, m)
        else:
            carry, trans, start = np.zeros(0), np.zeros((0, 0)), np.zeros((n, 0))
        return cls.from_arrays(carry, trans, start, [t.id for t in tasks])

    @classmethod
    def from_arrays(
        cls,
        carry: np.ndarray,
        trans: np.ndarray,
        start: np.ndarray,
        task_ids: Sequence[str] | None = None,
    ) -> CostMatrix:
        """Wrap given arrays; checks shapes and that every dropoff can be reached."""
        carry = np.asarray(carry, dtype=float)
        trans = np.asarray(trans, dtype=float)
        start = np.asarray(start, dtype=float)
        m = carry.shape[0]
        if trans.shape != (m, m) or start.ndim != 2 or start.shape[1] != m:
            raise InvalidInput("cost matrix: shapes of carry, trans and start disagree")
        ids = list(task_ids) if task_ids is not None else [str(j) for j in range(m)]
        for j in range(m):
            if not math.isfinite(carry[j]) or carry[j] < 0:
                raise InfeasibleTask(
                    ids[j], "its dropoff cannot be reached from its pickup"
                )
        fn = np.zeros((m + start.shape[0], m + 1))
        fn[:m, :m] = trans
        fn[m:, :m] = start
        for a in (carry, trans, start, fn):
            a.setflags(write=False)
        return cls(carry, trans, start, fn)


@dataclass(frozen=True, eq=False)
class QueueCosts(CostMatrix):
    """Only the travel times of fixed queues: each robot to its first task, each
    task's dropoff to the next task's pickup in a queue, and every carry. A
    :class:`~allocation.schedule.Schedule` of exactly those queues reads nothing else,
    so timing queues of m tasks costs O(m) oracle entries instead of the full
    ``m x m`` matrix. ``trans``, ``start`` and ``from_node`` are empty: code that
    needs any pair must build a :class:`CostMatrix`."""

    rows: tuple[dict[int, float], ...] = ()

    @cached_property
    def from_node_rows(self) -> list[dict[int, float]]:  # type: ignore[override]
        """Row u holds the times from node u to the tasks queued after it."""
        return list(self.rows)

    @classmethod
    def along(
        cls,
        robots: Sequence[Robot],
        tasks: Sequence[Task],
        queues: Sequence[Sequence[int]],
        oracle: TravelTimeOracle,
        memo: dict[tuple[float, float, float, float], float] | None = None,
    ) -> QueueCosts:
        """The times ``queues`` (task indices per robot) need, from ``oracle``.
        ``memo`` keeps point-to-point times between calls: a dispatcher re-times the
        same queued legs at every batch."""
        m = len(tasks)
        memo = {} if memo is None else memo
        legs = [(t.pickup, t.dropoff) for t in tasks]
        for r, q in enumerate(queues):
            if q:
                start = [robots[r].position, *(tasks[a].dropoff for a in q[:-1])]
                legs.extend((h, tasks[b].pickup) for h, b in zip(start, q, strict=True))
        _time_legs(oracle, legs, memo)

        def time(a: Sequence[float], b: Sequence[float]) -> float:
            return memo[(a[0], a[1], b[0], b[1])]

        carry = np.array([time(t.pickup, t.dropoff) for t in tasks], dtype=float)
        for j, c in enumerate(carry):
            if not math.isfinite(c) or c < 0:
                raise InfeasibleTask(
                    tasks[j].id, "its dropoff cannot be reached from its pickup"
                )
        rows: list[dict[int, float]] = [{} for _ in range(m + len(robots))]
        for r, q in enumerate(queues):
            if not q:
                continue
            prev = [robots[r].position, *(tasks[a].dropoff for a in q[:-1])]
            for u, here, b in zip([m + r, *q[:-1]], prev, q, strict=True):
                rows[u][b] = time(here, tasks[b].pickup)
        empty = np.zeros((0, 0))
        carry.setflags(write=False)
        return cls(carry, empty, empty, empty, tuple(rows))


def _time_legs(
    oracle: TravelTimeOracle,
    legs: Sequence[tuple[Sequence[float], Sequence[float]]],
    memo: dict[tuple[float, float, float, float], float],
) -> None:
    """Put the time of every leg ``(a, b)`` not yet in ``memo`` into it, in one
    pairwise oracle call (a call per leg paid the oracle's fixed cost hundreds of
    times a batch: every robot's way to its next pickup is new each batch)."""
    todo = list(
        dict.fromkeys(
            key for a, b in legs if (key := (a[0], a[1], b[0], b[1])) not in memo
        )
    )
    if not todo:
        return
    times = pairwise_times(oracle, [k[:2] for k in todo], [k[2:] for k in todo])
    for key, t in zip(todo, times.tolist(), strict=True):
        memo[key] = t


@dataclass(frozen=True, eq=False)
class Problem:
    """Robots, tasks and the cost matrix between them: the input of every allocator.
    ``energy``: what each robot may spend (None: batteries never run down)."""

    robots: tuple[Robot, ...]
    tasks: tuple[Task, ...]
    costs: CostMatrix
    energy: EnergyBudget | None = None

    @classmethod
    def build(
        cls,
        robots: Sequence[Robot],
        tasks: Sequence[Task],
        oracle: TravelTimeOracle,
        energy: EnergyBudget | None = None,
    ) -> Problem:
        """Validate ids and team sizes, then build the cost matrix from ``oracle``."""
        robots, tasks = tuple(robots), tuple(tasks)
        cls._validate(robots, tasks)
        if energy is not None and (
            len(energy.budget_wh) != len(robots)
            or len(energy.to_charger_s) != len(tasks)
        ):
            raise InvalidInput("energy: sizes do not match the robots and tasks")
        return cls(robots, tasks, CostMatrix.build(robots, tasks, oracle), energy)

    @classmethod
    def from_costs(
        cls, robots: Sequence[Robot], tasks: Sequence[Task], costs: CostMatrix
    ) -> Problem:
        """A problem over a cost matrix computed elsewhere."""
        robots, tasks = tuple(robots), tuple(tasks)
        cls._validate(robots, tasks)
        if costs.start.shape != (len(robots), len(tasks)):
            raise InvalidInput("costs: shape does not match the robots and tasks")
        return cls(robots, tasks, costs)

    @staticmethod
    def _validate(robots: tuple[Robot, ...], tasks: tuple[Task, ...]) -> None:
        if len({r.id for r in robots}) != len(robots):
            raise InvalidInput("robots: ids must be unique")
        if len({t.id for t in tasks}) != len(tasks):
            raise InvalidInput("tasks: ids must be unique")
        joiners = sum(r.teams for r in robots)
        for t in tasks:
            if t.robots_required > len(robots):
                raise InfeasibleTask(
                    t.id,
                    f"needs {t.robots_required} robots but the fleet has {len(robots)}",
                )
            if t.robots_required > 1 and t.robots_required > joiners:
                alone = ", ".join(r.id for r in robots if not r.teams)
                raise InfeasibleTask(
                    t.id,
                    f"needs {t.robots_required} robots in a team but only {joiners} "
                    f"can join one ({alone} work alone)",
                )
        for r in robots:
            if not math.isfinite(r.available_at):
                raise InvalidInput(f"robot {r.id}.available_at: must be finite")

    @property
    def weights(self) -> np.ndarray:
        """Completion-objective weight of every task, shape ``(m,)``."""
        return np.array([t.weight for t in self.tasks])

    @property
    def required(self) -> np.ndarray:
        """L_j of every task, shape ``(m,)``."""
        return np.array([t.robots_required for t in self.tasks], dtype=np.int64)

    @property
    def deadlines(self) -> np.ndarray:
        """Each task's deadline, ``inf`` where it has none, shape ``(m,)``."""
        return np.array(
            [math.inf if t.deadline is None else t.deadline for t in self.tasks]
        )

    @cached_property
    def solo(self) -> np.ndarray:
        """Which robots work alone only (never in a team), shape ``(n,)``."""
        return np.array([not r.teams for r in self.robots], dtype=bool)

    @property
    def available(self) -> np.ndarray:
        """When each robot is free, shape ``(n,)``."""
        return np.array([r.available_at for r in self.robots])

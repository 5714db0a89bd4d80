"""A whole scenario run: tasks released over time, the two-level dispatcher, the
executor, faults from the scenario's events, and the metrics of scenario-format.md.

This is where allocation meets motion: the dispatcher decides who does what, the
executor makes it happen and reports back (done, failed, handed back with the load
somewhere new), and the dispatcher's view is kept true from those reports.
"""

from __future__ import annotations

import csv
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from allocation import Decision, Dispatcher, DispatcherParams, Task
from app.world import World as Fleet
from app.world import build_world
from sim import Noise, Scenario
from sim.executor import ExecEvent, Executor, ExecutorParams, Job
from sim.world import World

__all__ = ["Simulation", "SimulationResult", "TaskRecord"]


@dataclass
class TaskRecord:
    """One task's life in a run."""

    id: str
    status: str = "pending"
    robots: tuple[str, ...] = ()
    started_at: float | None = None
    ended_at: float | None = None
    estimated_s: float | None = None
    reason: str = ""
    attempts: int = 0
    phases: list[tuple[float, str]] = field(default_factory=list)

    @property
    def actual_s(self) -> float | None:
        """Seconds from the start of its last attempt to its end."""
        if self.started_at is None or self.ended_at is None:
            return None
        return self.ended_at - self.started_at


@dataclass
class SimulationResult:
    """What a run measured: ``metrics`` is what ``simulate --json`` prints."""

    metrics: dict[str, Any]
    tasks: dict[str, TaskRecord]


class Simulation:
    """A scenario, its fleet and dispatcher, and the executor that moves the robots."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        noise: Noise | None = None,
        dt: float = 0.05,
        dispatcher: DispatcherParams | None = None,
        executor: ExecutorParams | None = None,
    ) -> None:
        self.scenario = scenario
        self.fleet: Fleet = build_world(scenario)
        noise = noise or Noise()
        self.world = World(scenario, dt, noise, seed)
        self.executor = Executor(self.world, executor, noise.localisation_m)
        params = dispatcher or DispatcherParams(seed=seed)
        self.dispatcher = Dispatcher(self.fleet.robots, self.fleet.oracle, params)
        self.specs = {t.id: t for t in scenario.tasks}
        self.records = {t.id: TaskRecord(t.id) for t in scenario.tasks}
        self._tasks = {t.id: t for t in self.fleet.tasks}
        self._releases = sorted(self.fleet.tasks, key=lambda t: (t.release_time, t.id))
        self._events = sorted(scenario.events, key=lambda e: e.time)
        self.decisions: list[Decision] = []
        self.timers = {"allocation": 0.0}
        self._done: set[str] = set()
        self.log: list[ExecEvent] = []
        self._pickup_heading: dict[str, float | None] = {}

    # -- the loop ----------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated seconds."""
        return self.world.time

    def finished(self) -> bool:
        """Every task has ended (completed or failed)."""
        return len(self._done) == len(self.records)

    def run(
        self,
        max_time: float = 3600.0,
        trace: IO[str] | None = None,
        on_tick: Callable[[Simulation], None] | None = None,
    ) -> SimulationResult:
        """Step until every task has ended or ``max_time`` simulated seconds."""
        writer = csv.writer(trace) if trace is not None else None
        if writer is not None:
            writer.writerow(
                ["time", "robot", "x", "y", "theta", "v", "omega", "stage", "task"]
            )
        wall0 = time.perf_counter()
        while not self.finished() and self.time < max_time - 1e-9:
            self.tick()
            if writer is not None:
                self._trace(writer)
            if on_tick is not None:
                on_tick(self)
        wall = time.perf_counter() - wall0
        if not self.finished():
            for rec in self.records.values():
                if rec.status not in ("completed", "failed"):
                    rec.status = "unfinished"
                    rec.reason = f"still {rec.status} at the time limit"
        return SimulationResult(self.metrics(wall), self.records)

    def tick(self) -> None:
        """One control tick: releases, faults, allocation, starts, motion, reports."""
        now = self.time
        while self._releases and self._releases[0].release_time <= now + 1e-9:
            self._submit(self._releases.pop(0), now)
        while self._events and self._events[0].time <= now + 1e-9:
            fault = self._events.pop(0)
            self._fault(fault.robot, fault.type, now)
        t0 = time.perf_counter()
        decision = self.dispatcher.tick(now)
        self.timers["allocation"] += time.perf_counter() - t0
        if decision is not None:
            self._decided(decision)
        self._start_ready(now)
        for ev in self.executor.step():
            self._report(ev)
        self._fail_hopeless()

    def _submit(self, task: Task, now: float) -> None:
        rec = self.records[task.id]
        rec.status = "queued"
        t0 = time.perf_counter()
        decision = self.dispatcher.submit(task, now)
        self.timers["allocation"] += time.perf_counter() - t0
        if decision is not None:
            self._decided(decision)

    def _decided(self, decision: Decision) -> None:
        self.decisions.append(decision)
        for tid, robots in decision.assignments.items():
            rec = self.records[tid]
            rec.status = "assigned"
            rec.robots = tuple(robots)

    def _fault(self, robot: str, kind: str, now: float) -> None:
        if kind == "offline":
            for ev in self.executor.set_offline(robot):
                self._report(ev)
            pos = self.executor.position(robot)
            t0 = time.perf_counter()
            self.dispatcher.set_offline(robot, now, pos)
            self.timers["allocation"] += time.perf_counter() - t0
            for tid, rec in self.records.items():
                if rec.status == "assigned" and not self.dispatcher.robots_of(tid):
                    rec.status = "queued"
        else:
            self.executor.set_online(robot)
            self.dispatcher.set_online(robot, now, self.executor.position(robot))

    def _start_ready(self, now: float) -> None:
        """Start every task whose robots are all free and have it next."""
        seen: set[str] = set()
        for rid in self.dispatcher.online():
            tid = self.dispatcher.next_task(rid)
            if tid is None or tid in seen:
                continue
            seen.add(tid)
            holders = self.dispatcher.robots_of(tid)
            if not all(
                self.dispatcher.next_task(h) == tid and self.executor.is_free(h)
                for h in holders
            ):
                continue
            positions = {h: self.executor.position(h) for h in holders}
            task = self.dispatcher.task(tid)
            self.dispatcher.start(tid, now, positions)
            spec = self.specs[tid]
            rec = self.records[tid]
            rec.status = "in_progress"
            rec.robots = tuple(holders)
            rec.started_at = now
            rec.attempts += 1
            rec.estimated_s = self._estimate(task, positions)
            formation = spec.formation
            offsets = None
            if formation is not None and formation.offsets is not None:
                offsets = tuple((float(x), float(y)) for x, y in formation.offsets)
            heading = self._pickup_heading.get(tid)
            events = self.executor.assign(
                Job(
                    tid,
                    tuple(holders),
                    task.pickup,
                    task.dropoff,
                    spec.dropoff_heading,
                    formation.spacing
                    if formation is not None and formation.spacing
                    else 2.0,
                    offsets,
                    formation.graph
                    if formation is not None and formation.graph
                    else "minimal",
                    heading,
                )
            )
            for ev in events:
                self._report(ev)

    def _estimate(self, task: Task, positions: dict[str, tuple[float, float]]) -> float:
        """What the oracle says the task takes from here: the last member's arrival
        at the pickup, then the carry."""
        oracle = self.fleet.oracle
        reach = oracle.times(list(positions.values()), [task.pickup])[:, 0]
        return float(reach.max() + oracle.time(task.pickup, task.dropoff))

    def _report(self, ev: ExecEvent) -> None:
        self.log.append(ev)
        if ev.task is None:
            return
        rec = self.records[ev.task]
        now = ev.time
        if ev.kind == "phase":
            rec.phases.append((now, ev.detail))
        elif ev.kind == "completed":
            rec.status = "completed"
            rec.ended_at = now
            self._done.add(ev.task)
            self.dispatcher.finish(ev.task, now)
        elif ev.kind == "failed":
            rec.status = "failed"
            rec.ended_at = now
            rec.reason = ev.detail
            self._done.add(ev.task)
            self.dispatcher.abort(ev.task, now, self._positions(ev.robots))
        elif ev.kind == "released":
            rec.status = "queued"
            rec.reason = ev.detail
            rec.started_at = None
            self._pickup_heading[ev.task] = ev.pickup_heading
            t0 = time.perf_counter()
            decision = self.dispatcher.requeue(
                ev.task, now, self._positions(ev.robots), ev.pickup
            )
            self.timers["allocation"] += time.perf_counter() - t0
            if decision is not None:
                self._decided(decision)

    def _positions(self, robots: tuple[str, ...]) -> dict[str, tuple[float, float]]:
        return {r: self.executor.position(r) for r in robots}

    def _fail_hopeless(self) -> None:
        """Tasks no online fleet can serve fail once no robot is due back."""
        if any(e.type == "online" for e in self._events):
            return
        online = len(self.dispatcher.online())
        for tid in self.dispatcher.pool:
            need = self._tasks[tid].robots_required
            if need > online:
                rec = self.records[tid]
                rec.status = "failed"
                rec.ended_at = self.time
                rec.reason = (
                    f"needs {need} robots but only {online} are online and none "
                    f"is due back"
                )
                self._done.add(tid)
                self.dispatcher.abort(tid, self.time)

    # -- output ------------------------------------------------------------------

    def _trace(self, writer: Any) -> None:
        poses = self.world.poses
        u = self.executor._last_command
        t = round(self.time, 4)
        for k, rid in enumerate(self.world.ids):
            writer.writerow(
                [
                    t,
                    rid,
                    f"{poses[k, 0]:.4f}",
                    f"{poses[k, 1]:.4f}",
                    f"{poses[k, 2]:.4f}",
                    f"{u[k, 0]:.4f}",
                    f"{u[k, 1]:.4f}",
                    self.executor.stage_of(rid),
                    self.executor.task_of(rid) or "",
                ]
            )

    def metrics(self, wall_s: float) -> dict[str, Any]:
        """The keys of scenario-format.md, and more."""
        recs = self.records.values()
        completed = [r for r in recs if r.status == "completed"]
        failed = [r for r in recs if r.status == "failed"]
        ends = [r.ended_at for r in completed if r.ended_at is not None]
        travel = sum(
            (r.actual_s or 0.0) * len(r.robots) for r in completed if r.actual_s
        )
        methods = Counter(d.method for d in self.decisions)
        level2 = [d.method for d in self.decisions if d.level == 2]
        compute = sum(d.compute_s for d in self.decisions)
        ticks = np.array(self.executor.tick_s) * 1e3
        errors = [
            (r.actual_s - r.estimated_s) / r.estimated_s
            for r in completed
            if r.actual_s is not None and r.estimated_s
        ]
        ex = self.executor
        spent = {
            "control": ex.timers["control"],
            "planning": ex.timers["planning"],
            "allocation": self.timers["allocation"],
            "world": ex.timers["world"],
        }
        total = sum(spent.values()) or 1.0
        return {
            "scenario": self.scenario.name,
            "tasks_total": len(self.records),
            "tasks_completed": len(completed),
            "tasks_failed": len(failed),
            "tasks_unfinished": len(self.records) - len(completed) - len(failed),
            "makespan_s": round(max(ends), 2) if ends else None,
            "sum_travel_s": round(travel, 2),
            "allocation": {
                "method": (Counter(level2) or methods).most_common(1)[0][0]
                if self.decisions
                else None,
                "compute_s": round(compute, 4),
                "decisions": len(self.decisions),
                "methods": dict(methods),
            },
            "collisions": self.world.collisions.as_dict(),
            "formation": [r.as_dict() for r in ex.records],
            "controller": {
                "ticks": len(ticks),
                "tick_median_ms": round(float(np.median(ticks)), 3)
                if len(ticks)
                else None,
                "tick_p99_ms": round(float(np.percentile(ticks, 99)), 3)
                if len(ticks)
                else None,
            },
            "deadlocks": {"detected": ex.deadlocks, "resolved": ex.deadlocks_resolved},
            "replans": ex.replans,
            "estimates": {
                "tasks": len(errors),
                "mean_relative_error": round(float(np.mean(errors)), 4)
                if errors
                else None,
                "mean_abs_relative_error": round(float(np.mean(np.abs(errors))), 4)
                if errors
                else None,
                "worst_relative_error": round(float(max(errors, key=abs)), 4)
                if errors
                else None,
            },
            "failures": {r.id: r.reason for r in failed},
            "time_share": {k: round(v / total, 3) for k, v in spent.items()},
            "sim_time_s": round(self.time, 2),
            "wall_time_s": round(wall_s, 3),
            "real_time_factor": round(self.time / wall_s, 1) if wall_s > 0 else None,
        }


def run_file(path: str | Path, **kwargs: Any) -> SimulationResult:
    """Load and run a scenario file (a convenience for scripts)."""
    from sim import load_scenario

    max_time = kwargs.pop("max_time", 3600.0)
    return Simulation(load_scenario(path), **kwargs).run(max_time)

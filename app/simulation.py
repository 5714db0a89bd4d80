"""A whole scenario run: tasks released over time, the two-level dispatcher, the
executor, faults from the scenario's events, and the metrics of scenario-format.md.

This is where allocation meets motion: the dispatcher decides who does what, the
executor makes it happen and reports back (done, failed, handed back with the load
somewhere new), and the dispatcher's view is kept true from those reports.
"""

from __future__ import annotations

import csv
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import IO, Any

import numpy as np

from allocation import Decision, Dispatcher, DispatcherParams, InvalidInput, Task
from allocation.energy import EnergyModel
from app import run_metrics
from app.charging import ChargePolicy, Charging
from app.records import FINAL, OPEN, Pace, TaskRecord, TaskStatus
from app.world import World as Fleet
from app.world import build_world, task_of
from control import nominal_carry_s
from sim import Noise, Scenario, TaskSpec
from sim.executor import ExecEvent, Executor, ExecutorParams, Job
from sim.world import World

__all__ = ["FINAL", "Simulation", "SimulationResult", "TaskRecord", "TaskStatus"]

WATCH_PERIOD_S = 1.0  # deadline watch and charge reports, in simulated seconds
AT_RISK_SHARE = 0.1  # of the time still to go: how far short an estimate may be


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
        retry_budget: int = 0,
        poses: Mapping[str, tuple[float, float, float]] | None = None,
        charge: Mapping[str, float] | None = None,
        charging: ChargePolicy | None = None,
    ) -> None:
        if poses or charge:
            poses, charge = poses or {}, charge or {}
            robots = []
            for r in scenario.robots:
                update: dict[str, Any] = {}
                if r.id in poses:
                    update["pose"] = list(poses[r.id])
                if r.id in charge:
                    update["battery"] = charge[r.id]
                robots.append(r.model_copy(update=update) if update else r)
            scenario = scenario.model_copy(update={"robots": robots})
        self.scenario = scenario
        self.retry_budget = retry_budget
        self.listener: Callable[[TaskRecord, str, str], None] | None = None
        # a driver that must stop a real vehicle before its task is canceled:
        # True when it took the cancel (and calls cancel again when stopped)
        self.on_cancel: Callable[[str, str], bool] | None = None
        self.fleet: Fleet = build_world(scenario)
        noise = noise or Noise()
        self.world = World(scenario, dt, noise, seed)
        self.executor = Executor(self.world, executor, noise.localisation_m)
        params = dispatcher or DispatcherParams(seed=seed)
        battery = scenario.robot_model.battery
        policy = charging or ChargePolicy()
        places = [loc for loc in scenario.locations if loc.kind == "charger"]
        energy = None
        self.charging: Charging | None = None
        if battery is not None:
            energy = EnergyModel(
                battery.capacity_wh,
                battery.idle_w,
                battery.moving_w,
                battery.carrying_w,
                policy.reserve,
                policy.longest_wait_s(battery.capacity_wh, battery.charge_w),
            )
            self.charging = Charging(
                tuple(loc.name for loc in places),
                np.array([loc.point for loc in places]),
                energy,
                self.fleet.oracle,
                policy,
                self.fleet.oracle.speed,
            )
        self.dispatcher = Dispatcher(
            self.fleet.robots,
            self.fleet.oracle,
            params,
            energy,
            [loc.point for loc in places],
        )
        self.specs = {t.id: t for t in scenario.tasks}
        self.records = {
            t.id: TaskRecord(t.id, deadline=t.deadline) for t in scenario.tasks
        }
        self._tasks = {t.id: t for t in self.fleet.tasks}
        self._releases = sorted(self.fleet.tasks, key=lambda t: (t.release_time, t.id))
        self._events = sorted(scenario.events, key=lambda e: e.time)
        self.decisions: list[Decision] = []
        self.timers = {"allocation": 0.0}
        self._open = 0  # tasks released and waiting to start (queued or assigned)
        self.idle_with_work_s = 0.0  # robot-seconds idle while some task waits
        self._done: set[str] = set()
        # learned apart: a team's carry is slower than a robot's, whatever traffic
        self.pace = Pace()  # single-robot tasks (the dispatcher plans with it)
        self.team_pace = Pace()
        # the newest executor events (a service runs for weeks: keep a window)
        self.log: deque[ExecEvent] = deque(maxlen=10_000)
        self._pickup_heading: dict[str, float | None] = {}
        self._next_watch = 0.0  # when charges and deadlines are looked at next
        self._carry: dict[tuple[float, ...], float] = {}
        self._max_need = 1  # the most robots any task handed over needs

    # -- the loop ----------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated seconds."""
        return self.world.time

    @property
    def ended(self) -> int:
        """How many tasks have ended (completed, failed or canceled)."""
        return len(self._done)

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
                if rec.status not in FINAL:
                    rec.reason = f"still {rec.status} at the time limit"
                    rec.status = TaskStatus.UNFINISHED
        return SimulationResult(self.metrics(wall), self.records)

    # -- what the service asks ---------------------------------------------------

    def validate(self, spec: TaskSpec) -> Task:
        """The task as the allocator takes it, or :class:`MapError` /
        :class:`InfeasibleTask` naming what is wrong (nothing is booked)."""
        return task_of(self.fleet, spec)

    def add_task(
        self, spec: TaskSpec, assign_to: Sequence[str] | None = None
    ) -> TaskRecord:
        """Take a task now (its release time is ignored): urgent ones are auctioned
        at once, others wait for the batch; ``assign_to`` books named robots."""
        if spec.id in self.records:
            raise InvalidInput(f"task {spec.id!r}: already submitted")
        task = replace(self.validate(spec), release_time=self.time)
        self._max_need = max(self._max_need, task.robots_required)
        self.specs[spec.id] = spec
        self._tasks[spec.id] = task
        rec = self.records[spec.id] = TaskRecord(spec.id, deadline=spec.deadline)
        if assign_to:
            self._set(rec, TaskStatus.QUEUED, "")
            decision = self.dispatcher.assign(task, self.time, tuple(assign_to))
            self._decided(decision)
        else:
            self._submit(task, self.time)
        return rec

    def cancel(
        self, task_id: str, reason: str = "canceled", confirmed: bool = False
    ) -> TaskRecord:
        """Stop a task in whatever state it is; a carrying team sets its load down.
        A driver's ``on_cancel`` may hold it until its vehicle stopped (it then
        cancels ``confirmed``). Raises :class:`InvalidInput` for an unknown or
        finished task."""
        rec = self.records.get(task_id)
        if rec is None:
            raise InvalidInput(f"task {task_id!r}: unknown")
        if rec.status in FINAL:
            raise InvalidInput(f"task {task_id!r}: already {rec.status}")
        if (
            not confirmed
            and self.on_cancel is not None
            and self.on_cancel(task_id, reason)
        ):
            return rec  # its driver stops the vehicle first, then cancels it
        ev = self.executor.abort(task_id, reason)
        robots = ev.robots if ev is not None else rec.robots
        self.dispatcher.abort(task_id, self.time, self._positions(robots))
        rec.ended_at = self.time
        rec.reason = reason
        self._done.add(task_id)
        self._set(rec, TaskStatus.CANCELED, reason)
        return rec

    def set_online(
        self, robot_id: str, online: bool, reason: str | None = None
    ) -> None:
        """Maintenance: take a robot out of service (what it held is reallocated;
        ``reason`` says why) or return it."""
        self._fault(robot_id, "online" if online else "offline", self.time, reason)

    def quote(self, spec: TaskSpec) -> dict[str, Any]:
        """What the task would cost and when it would finish, booking nothing."""
        task = replace(self.validate(spec), release_time=self.time)
        q = self.dispatcher.quote(task, self.time)
        return {
            "robots": list(q.robots),
            "start_s": q.start,
            "finish_s": q.finish,
            "duration_s": q.finish - self.time,
            "travel_s": q.travel,
        }

    def task(self, task_id: str) -> Task | None:
        """The allocation view of a task this run knows (its pickup is where its
        load lies now), None once forgotten."""
        return self._tasks.get(task_id)

    def forget(self, task_id: str) -> None:
        """Drop a finished task's record (the service keeps its history in the DB)."""
        rec = self.records.get(task_id)
        if rec is not None and rec.status in FINAL:
            del self.records[task_id]
            self._done.discard(task_id)
            self.specs.pop(task_id, None)
            self._tasks.pop(task_id, None)
            self._pickup_heading.pop(task_id, None)
            self.dispatcher.forget(task_id)
            self.executor.forget(task_id)

    def _set(self, rec: TaskRecord, status: TaskStatus, detail: str) -> None:
        self._open += (status in OPEN) - (rec.status in OPEN)
        rec.status = status
        if self.listener is not None:
            self.listener(rec, status, detail)

    def tick(self) -> None:
        """One control tick: releases, faults, allocation, starts, motion, reports."""
        now = self.time
        while self._releases and self._releases[0].release_time <= now + 1e-9:
            self._submit(self._releases.pop(0), now)
        while self._events and self._events[0].time <= now + 1e-9:
            fault = self._events.pop(0)
            if fault.charger is not None:
                self.set_charger(fault.charger, fault.type == "charger_online")
            elif fault.robot is not None:
                self._fault(fault.robot, fault.type, now)
        watch = now >= self._next_watch
        if watch:
            self._next_watch = now + WATCH_PERIOD_S
            self._report_charge()
        t0 = time.perf_counter()
        if watch or self.dispatcher.batch_due(now):
            self._locate_free()
        decision = self.dispatcher.tick(now)
        self.timers["allocation"] += time.perf_counter() - t0
        if decision is not None:
            self._decided(decision)
        self._start_ready(now)
        if self.charging is not None:
            self.charging.step(now, self.executor, self.dispatcher)
        if watch:
            self._watch_deadlines(now)
        if self._open > 0:
            self.idle_with_work_s += self.executor.idle_count() * self.world.dt
        for ev in self.executor.step():
            if ev.kind == "flat":  # the executor stops it; the dispatcher hears first
                self._robot_gone(ev.robots[0], now, ev.detail)
            else:
                self._report(ev)
        self._fail_hopeless()

    def set_charger(self, name: str, on: bool) -> None:
        """Take the charger called ``name`` out of service (its robot goes to
        another) or put it back; :class:`InvalidInput` if there is none."""
        if self.charging is None or name not in self.charging.names:
            raise InvalidInput(f"charger: no charger {name!r}")
        self.charging.set_in_service(name, on, self.executor)
        self.dispatcher.set_chargers(self.charging.in_service_points())

    def _report_charge(self) -> None:
        """The dispatcher hears every online robot's state of charge."""
        if self.executor.batteries is None:
            return
        soc = self.executor.batteries.soc
        for k, rid in enumerate(self.world.ids):
            self.dispatcher.set_charge(rid, float(soc[k]))

    def _watch_deadlines(self, now: float) -> None:
        """``at_risk`` when an open task's estimated end comes within a margin of its
        deadline, once until the estimate is back clear of it. The estimate: the
        dispatcher's free-flow finish, scaled by the learned pace; for a pooled
        task, now plus its carry at that pace. The margin (two watch periods plus
        ``AT_RISK_SHARE`` of the time still to go) makes the warning come before
        the deadline even when the estimate is a little short or the task slips
        between two watches (with one period, a warning could land on the
        deadline itself)."""
        due = [
            r
            for r in self.records.values()
            if r.deadline is not None
            and r.status not in FINAL
            and r.status is not TaskStatus.PENDING
        ]
        if not due:
            return
        finish = self.dispatcher.finish_estimates(now)
        pace = self.pace.factor
        for rec in due:
            assert rec.deadline is not None
            end = finish.get(rec.id)
            if end is None:
                end = now + self._carry_s(self._tasks[rec.id])
            eta = now + max(0.0, end - now) * pace
            if rec.status is TaskStatus.IN_PROGRESS and rec.started_at is not None:
                eta = max(eta, rec.started_at + (rec.estimated_s or 0.0))
            margin = 2.0 * WATCH_PERIOD_S + AT_RISK_SHARE * max(0.0, eta - now)
            if eta > rec.deadline - margin and rec.at_risk_since is None:
                rec.at_risk_since = now
                if rec.at_risk_first is None:
                    rec.at_risk_first = now
                if self.listener is not None:
                    self.listener(
                        rec,
                        "at_risk",
                        f"estimated to end at {eta:.0f} s, after its deadline "
                        f"{rec.deadline:.0f} s",
                    )
            elif eta <= rec.deadline - 2.0 * margin and rec.at_risk_since is not None:
                rec.at_risk_since = None

    def _carry_s(self, task: Task) -> float:
        """Free-flow seconds from the task's pickup to its dropoff, kept per pair:
        the deadline watch asks for every pooled task once a second. A team's is
        at its speed, and at its own pace over the robots' (the watch scales it
        by theirs)."""
        key = (*task.pickup, *task.dropoff)
        t = self._carry.get(key)
        if t is None:
            if len(self._carry) > 100_000:  # loads set down on the way add pairs
                self._carry.clear()
            t = self._carry[key] = self.fleet.oracle.time(task.pickup, task.dropoff)
        if task.robots_required > 1:
            return self._team_carry_s(t) * self.team_pace.factor / self.pace.factor
        return t

    def _submit(self, task: Task, now: float) -> None:
        self._max_need = max(self._max_need, task.robots_required)
        rec = self.records[task.id]
        self._set(rec, TaskStatus.QUEUED, "")
        t0 = time.perf_counter()
        decision = self.dispatcher.submit(task, now)
        self.timers["allocation"] += time.perf_counter() - t0
        if decision is not None:
            self._decided(decision)

    def _decided(self, decision: Decision) -> None:
        self.decisions.append(decision)
        for tid, robots in decision.assignments.items():
            rec = self.records[tid]
            rec.robots = tuple(robots)
            self._set(rec, TaskStatus.ASSIGNED, decision.reason)

    def _fault(
        self, robot: str, kind: str, now: float, reason: str | None = None
    ) -> None:
        if kind == "offline":
            for ev in self.executor.set_offline(robot, reason):
                self._report(ev)
            self._robot_gone(robot, now, reason or f"robot {robot} went offline")
        else:
            self.executor.set_online(robot)
            self.dispatcher.set_online(robot, now, self.executor.position(robot))

    def _robot_gone(self, robot: str, now: float, why: str) -> None:
        """The dispatcher loses ``robot``: what was allocated to it goes back."""
        pos = self.executor.position(robot)
        t0 = time.perf_counter()
        self.dispatcher.set_offline(robot, now, pos)
        self.timers["allocation"] += time.perf_counter() - t0
        for tid, rec in self.records.items():
            if rec.status == TaskStatus.ASSIGNED and not self.dispatcher.robots_of(tid):
                self._set(rec, TaskStatus.QUEUED, why)

    def _locate_free(self) -> None:
        """Tell the dispatcher where the free robots stand: they move aside and
        park between tasks, away from the dropoff it last knew."""
        ex = self.executor
        self.dispatcher.locate(
            {
                rid: ex.position(rid)
                for rid in self.dispatcher.online()
                if ex.is_free(rid)
            }
        )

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
            task = self.dispatcher.task(tid)
            job = self._job(tid, tuple(holders), task)
            if not self.executor.spot_free(job):
                continue  # another team's load is on the spot, or bound for its drop
            positions = {h: self.executor.position(h) for h in holders}
            self.dispatcher.start(tid, now, positions)
            rec = self.records[tid]
            rec.robots = tuple(holders)
            rec.started_at = now
            rec.attempts += 1
            rec.free_flow_s = self._estimate(task, positions)
            rec.estimated_s = rec.free_flow_s * self._pace_of(rec).factor
            self._set(rec, TaskStatus.IN_PROGRESS, "")
            events = self.executor.assign(job)
            for ev in events:
                self._report(ev)

    def _job(self, tid: str, holders: tuple[str, ...], task: Task) -> Job:
        """What the executor needs to run ``tid`` with ``holders``."""
        spec = self.specs[tid]
        formation = spec.formation
        offsets = None
        if formation is not None and formation.offsets is not None:
            offsets = tuple((float(x), float(y)) for x, y in formation.offsets)
        return Job(
            tid,
            holders,
            task.pickup,
            task.dropoff,
            spec.dropoff_heading,
            formation.spacing if formation is not None and formation.spacing else 2.0,
            offsets,
            formation.graph if formation is not None and formation.graph else "minimal",
            self._pickup_heading.get(tid),
        )

    def _estimate(self, task: Task, positions: dict[str, tuple[float, float]]) -> float:
        """What the oracle says the task takes from here: the last member's arrival
        at the pickup, then the carry (a team's at its formation's pace)."""
        oracle = self.fleet.oracle
        reach = oracle.times(list(positions.values()), [task.pickup])[:, 0]
        carry = oracle.time(task.pickup, task.dropoff)
        if task.robots_required > 1:
            carry = self._team_carry_s(carry)
        return float(reach.max() + carry)

    def _team_carry_s(self, robot_carry_s: float) -> float:
        """A team's free-flow carry, from a robot's (the oracle's seconds): the same
        distance at the formation's own speed and final approach
        (:func:`control.nominal_carry_s`)."""
        p = self.executor.params
        metres = robot_carry_s * self.fleet.oracle.speed
        return nominal_carry_s(metres, p.controller, p.drop_m)

    def _pace_of(self, rec: TaskRecord) -> Pace:
        """The learned pace for the record's kind of task."""
        return self.team_pace if len(rec.robots) > 1 else self.pace

    def _report(self, ev: ExecEvent) -> None:
        self.log.append(ev)
        if ev.task is None:
            return
        rec = self.records[ev.task]
        now = ev.time
        if ev.kind == "phase":
            rec.phases.append((now, ev.detail))
            rec.phase = ev.detail
            if self.listener is not None:
                self.listener(rec, "phase", ev.detail)
        elif ev.kind == "completed":
            rec.ended_at = now
            rec.phase = None
            if rec.actual_s is not None and rec.free_flow_s:
                self._pace_of(rec).learn(rec.actual_s, rec.free_flow_s)
                self.dispatcher.set_pace(self.pace.factor)
            self._done.add(ev.task)
            self.dispatcher.finish(ev.task, now)
            late = rec.lateness_s
            if late and self.listener is not None:
                self.listener(rec, "late", f"ended {late:.0f} s after its deadline")
            self._set(rec, TaskStatus.COMPLETED, "")
            if self.dispatcher.pool:
                self._batch_now(now)  # the freed robots take pooled work at once
        elif ev.kind == "failed" and ev.retry and rec.attempts <= self.retry_budget:
            rec.reason = ev.detail
            rec.started_at = None
            rec.phase = None
            self._pickup_heading[ev.task] = ev.pickup_heading
            decision = self.dispatcher.requeue(
                ev.task, now, self._positions(ev.robots), ev.pickup
            )
            self._set(rec, TaskStatus.QUEUED, f"retrying: {ev.detail}")
            if decision is not None:
                self._decided(decision)
        elif ev.kind == "failed":
            rec.ended_at = now
            rec.reason = ev.detail
            rec.phase = None
            self._done.add(ev.task)
            self.dispatcher.abort(ev.task, now, self._positions(ev.robots))
            self._set(rec, TaskStatus.FAILED, ev.detail)
        elif ev.kind == "released":
            rec.reason = ev.detail
            rec.started_at = None
            rec.phase = None
            self._pickup_heading[ev.task] = ev.pickup_heading
            t0 = time.perf_counter()
            decision = self.dispatcher.requeue(
                ev.task, now, self._positions(ev.robots), ev.pickup
            )
            self.timers["allocation"] += time.perf_counter() - t0
            self._set(rec, TaskStatus.QUEUED, ev.detail)
            if decision is not None:
                self._decided(decision)

    def _batch_now(self, now: float) -> None:
        t0 = time.perf_counter()
        decision = self.dispatcher.batch(now)
        self.timers["allocation"] += time.perf_counter() - t0
        if decision is not None:
            self._decided(decision)

    def _positions(self, robots: tuple[str, ...]) -> dict[str, tuple[float, float]]:
        return {r: self.executor.position(r) for r in robots}

    def _fail_hopeless(self) -> None:
        """Tasks no online fleet can serve fail once no robot is due back."""
        online = len(self.dispatcher.online())
        if online >= self._max_need:  # each tick: no loop over a long pool
            return
        if any(e.type == "online" for e in self._events):
            return
        for tid in self.dispatcher.pool:
            need = self._tasks[tid].robots_required
            if need > online:
                rec = self.records[tid]
                rec.ended_at = self.time
                rec.reason = (
                    f"needs {need} robots but only {online} are online and none "
                    f"is due back"
                )
                self._done.add(tid)
                self.dispatcher.abort(tid, self.time)
                self._set(rec, TaskStatus.FAILED, rec.reason)

    # -- output ------------------------------------------------------------------

    def _trace(self, writer: Any) -> None:
        poses = self.world.poses
        u = self.executor.last_command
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
        """The keys of scenario-format.md, and more (:mod:`app.run_metrics`)."""
        recs = list(self.records.values())
        completed = [r for r in recs if r.status is TaskStatus.COMPLETED]
        failed = [r for r in recs if r.status is TaskStatus.FAILED]
        ends = [r.ended_at for r in completed if r.ended_at is not None]
        travel = sum(
            (r.actual_s or 0.0) * len(r.robots) for r in completed if r.actual_s
        )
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
            "allocation": run_metrics.allocation(self.decisions),
            "collisions": self.world.collisions.as_dict(),
            "formation": [r.as_dict() for r in ex.records],
            "controller": run_metrics.controller(ex.tick_s),
            **(
                {"battery": ex.batteries.report.as_dict()}
                if ex.batteries is not None
                else {}
            ),
            **run_metrics.deadlines(recs),
            "traffic": run_metrics.traffic(ex, completed, self.idle_with_work_s),
            "deadlocks": {"detected": ex.deadlocks, "resolved": ex.deadlocks_resolved},
            "replans": ex.replans,
            "estimates": run_metrics.estimates(completed),
            "failures": {r.id: r.reason for r in failed},
            "time_share": {k: round(v / total, 3) for k, v in spent.items()},
            "sim_time_s": round(self.time, 2),
            "wall_time_s": round(wall_s, 3),
            "real_time_factor": round(self.time / wall_s, 1) if wall_s > 0 else None,
        }

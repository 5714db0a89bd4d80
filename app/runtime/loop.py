"""The runtime's loop: one thread owns the world, the dispatcher and the executor.

Handlers never touch them: they post commands (callables run in the runtime thread
between ticks) and read the latest :class:`~app.runtime.snapshot.Snapshot`. Each
tick's changes (task statuses and phases, robot states, allocation decisions) go to
the :class:`~app.runtime.outbox.Outbox`, written after it in short transactions. In
deterministic mode there is no thread: ``advance`` runs ticks in the caller's thread,
and commands run at once, for tests.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import AbstractContextManager
from datetime import UTC, datetime
from typing import Any, Protocol, TypeVar

from sqlalchemy import delete, func, select
from sqlalchemy.engine import Engine

from allocation import DispatcherParams, InfeasibleTask, InvalidInput
from app.db import (
    AttemptRow,
    CommandRow,
    DeliveryRow,
    EventRow,
    RobotRow,
    TaskRow,
    session_factory,
    write_lock,
)
from app.lease import Fence, Fenced, NotLeader
from app.metrics import ServiceMetrics
from app.migrate import reclaim
from app.runtime.outbox import (
    EventRecord,
    Outbox,
    Record,
    RobotPoses,
    TaskChange,
    TaskForgotten,
)
from app.runtime.snapshot import Snapshot, SnapshotBuilder
from app.simulation import FINAL, Simulation, TaskRecord, TaskStatus
from app.webhooks import ENDED_DELIVERY, Subscriptions, WebhookEvent
from sim import Scenario, SimError, TaskSpec
from sim.executor import ExecutorParams

__all__ = ["Drivers", "Runtime", "spec_of_row"]

log = logging.getLogger("dispatcher.runtime")
PRUNE_EVERY_S = 60.0  # simulated seconds between prunes of the event log
# a hitch (a tick of many robots starting at once) is made up afterwards; behind by
# more than this (wall s: the machine cannot keep the speed) the clock lets it go
MAX_LAG_S = 5.0
T = TypeVar("T")


def sim_deadline(
    due: datetime | None, now: datetime, sim_now: float, speed: float
) -> float | None:
    """A wall-clock deadline on the simulation's clock, which runs ``speed`` times
    faster; one already past falls due at once."""
    if due is None:
        return None
    ahead = (due - now).total_seconds() * max(speed, 1e-9)
    return sim_now + max(ahead, 1e-3)


def spec_of_row(
    row: TaskRow, sim_now: float = 0.0, speed: float = 1.0, now: datetime | None = None
) -> TaskSpec:
    """The scenario-format task of a stored row (where its load now lies); its
    deadline on the simulation's clock, from ``sim_now`` at ``speed``."""
    pickup = (
        (row.load_x, row.load_y)
        if row.load_x is not None and row.load_y is not None
        else (row.pickup_x, row.pickup_y)
    )
    due = sim_deadline(row.deadline_at, now or datetime.now(UTC), sim_now, speed)
    return TaskSpec.model_validate(
        {
            "id": row.id,
            "pickup": list(pickup),
            "dropoff": [row.dropoff_x, row.dropoff_y],
            "dropoff_heading": row.dropoff_heading,
            "robots_required": row.robots_required,
            "priority": row.priority,
            "formation": row.formation,
            "deadline": due,
        }
    )


class Drivers(Protocol):
    """Drivers of real vehicles: they mark their robots on each simulation the
    runtime builds, and act after each of its ticks (in the runtime's thread)."""

    def prepare(self, sim: Simulation, snapshots: SnapshotBuilder) -> None:
        """Mark the driven robots on a newly built simulation."""
        ...

    def pause(self, robot_id: str, on: bool) -> None:
        """Pause or resume a driven robot (RuntimeError: it cannot be reached)."""
        ...

    def tick(self, sim: Simulation, started: float) -> None:
        """After a tick (begun at ``started``, ``time.perf_counter``): orders out
        for what changed."""
        ...


class Runtime:
    """Owns a :class:`Simulation` and keeps the database in step with it."""

    def __init__(
        self,
        scenario: Scenario,
        engine: Engine,
        params: DispatcherParams | None = None,
        control_rate_hz: float = 20.0,
        speed: float = 1.0,
        retry_budget: int = 2,
        threaded: bool = True,
        event_retention: int = 100_000,
        on_tick: Callable[[Snapshot], None] | None = None,
        metrics: ServiceMetrics | None = None,
        lock: AbstractContextManager[Any] | None = None,
        subscriptions: Subscriptions | None = None,
        executor: ExecutorParams | None = None,
        fence: Fence | None = None,
        active: bool = True,
        snapshot_rate_hz: float | None = None,
    ) -> None:
        self.engine = engine
        self.write_lock = lock if lock is not None else write_lock(engine)
        self.metrics = metrics
        self.sessions = session_factory(engine)
        self.speed = float(speed)
        self.dt = 1.0 / control_rate_hz
        # wall seconds between snapshots (None: one every tick); advance and the
        # commands a caller waits on build one whenever the last is older
        self.snapshot_period_s = 1.0 / snapshot_rate_hz if snapshot_rate_hz else 0.0
        # nor more often than the rate in simulated time: a runtime behind the
        # clock would otherwise spend more of each tick on views the more it lags
        self._snapshot_ticks = max(1, round(self.snapshot_period_s / self.dt))
        self._snapshot_at = -math.inf
        self.threaded = threaded
        self.event_retention = event_retention
        self.on_tick = on_tick
        # the service takes its tasks from the API, not from the scenario file
        self.scenario = scenario.model_copy(update={"tasks": [], "events": []})
        self._sim_args: dict[str, Any] = {
            "dt": self.dt,
            "dispatcher": params,
            "retry_budget": retry_budget,
            "executor": executor,
        }
        self.fence = fence if fence is not None else Fence()
        self.on_fenced: Callable[[], None] | None = None
        self.outbox = Outbox(
            engine, self.write_lock, metrics, subscriptions, self.fence
        )
        self._open_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wanted = False  # start() was called: tick while active
        self._lock = threading.Lock()
        self.tick_s: list[float] = []
        self.ticks = 0
        self.paused = False
        self.active = False
        self.stored_open = 0  # a standby's view of the leader's open tasks
        self.drivers: Drivers | None = None  # real vehicles' drivers (VDA 5050)
        self._build()
        self.snapshot = self._snapshots.build(self.ticks)
        if active:
            self.activate()

    def _build(self) -> None:
        """A simulation of the floor as the database last stored it: robots at
        their poses, charge and service state; no tasks yet."""
        poses, offline, charge = self._stored_robots()
        sim = Simulation(self.scenario, poses=poses, charge=charge, **self._sim_args)
        self._commands: queue.Queue[
            tuple[Callable[[Simulation], Any], Future[Any], bool]
        ] = queue.Queue()
        self.outbox.discard()
        self._open = 0  # tasks stored and not ended: what admission bounds
        self._seen: set[str] = set()  # tasks handed to this simulation
        self._decisions_seen = 0
        self._robot_states: dict[str, tuple[str, str | None]] = {}
        self._last_pose_save = -math.inf
        self._last_prune = 0.0
        self._snapshots = SnapshotBuilder(sim)
        self._fresh = True  # nothing has run on it yet
        self.sim = sim
        sim.listener = self._changed
        for rid in offline:
            sim.set_online(rid, False)
        if self.drivers is not None:
            self.drivers.prepare(sim, self._snapshots)

    def attach(self, drivers: Drivers) -> None:
        """Drive some robots through ``drivers`` from now on (and after every
        rebuild)."""
        with self._lock:
            self.drivers = drivers
            drivers.prepare(self.sim, self._snapshots)
            self.snapshot = self._snapshots.build(self.ticks)

    def activate(self) -> None:
        """Run the floor: rebuilt from the database as after a restart (robots at
        their stored poses, every task that had not ended requeued), then ticking
        if :meth:`start` was called."""
        with self._lock:
            if self.active:
                return
            if not self._fresh:  # a standby taking over: what it built is stale
                self._build()
            self._fresh = False
            self._recover()
            self.active = True
            self.snapshot = self._snapshots.build(self.ticks)
            self._flush()
        if self._wanted:
            self._spawn()

    def deactivate(self) -> None:
        """Stop running the floor without writing (another instance leads now);
        the simulation is kept only to validate requests."""
        self.active = False
        self._halt()
        with self._lock:
            self.outbox.discard()

    # -- start-up ----------------------------------------------------------------

    def _stored_robots(
        self,
    ) -> tuple[dict[str, tuple[float, float, float]], list[str], dict[str, float]]:
        with self.sessions() as s:
            rows = s.scalars(select(RobotRow)).all()
        poses = {r.id: (r.x, r.y, r.theta) for r in rows}
        offline = [r.id for r in rows if not r.online]
        charge = {r.id: r.soc for r in rows if r.soc is not None}
        return poses, offline, charge

    def _recover(self) -> None:
        """Every accepted task that had not ended is requeued, in arrival order."""
        with self.sessions() as s:
            rows = s.scalars(
                select(TaskRow)
                .where(TaskRow.status.not_in(FINAL))
                .order_by(TaskRow.seq)
            ).all()
        for row in rows:
            spec = spec_of_row(row, self.sim.time, self.speed)
            try:
                self.sim.add_task(spec, row.assign_to or None)
            except Exception as exc:  # the fleet changed under it: fail, say why
                self.fail_stored(row.id, str(exc))
                continue
            self._open += 1
            self._seen.add(row.id)
            why = "service restarted"
            self.outbox.add(
                TaskChange(
                    row.id, TaskStatus.QUEUED, None, {"phase": None, "robots": []}
                ),
                self._record(
                    "requeued",
                    row.id,
                    None,
                    {"reason": why},
                    _task_hook("task.requeued", row.id, TaskStatus.QUEUED, why),
                ),
            )

    def fail_stored(self, task_id: str, detail: str) -> None:
        """A stored task the simulation could not take fails, saying why."""
        self.outbox.add(
            TaskChange(task_id, TaskStatus.FAILED, None, {"reason": detail}),
            self._record(
                TaskStatus.FAILED,
                task_id,
                None,
                {"detail": detail, "status": TaskStatus.FAILED},
                _task_hook("task.failed", task_id, TaskStatus.FAILED, detail),
            ),
        )

    def admit(
        self,
        spec: TaskSpec,
        assign: tuple[str, ...] | None = None,
        reserved: bool = False,
    ) -> None:
        """Hand a stored task to the simulation, once however often it comes: from
        this instance's own request (``reserved``: already counted open) or from
        a stored command. Runs in the runtime; the simulation's errors are
        raised."""
        if spec.id in self._seen:
            if reserved:
                self.release()
            return
        self._seen.add(spec.id)  # once, even when it fails: its failure is stored
        self.sim.add_task(spec, assign)
        if not reserved:
            with self._open_lock:
                self._open += 1

    def admit_rows(self, rows: list[TaskRow]) -> None:
        """Admit stored tasks another instance accepted (runs in the runtime); one
        the fleet cannot take fails, saying why."""
        for row in rows:
            if row.id in self._seen or row.status in FINAL:
                continue
            spec = spec_of_row(row, self.sim.time, self.speed)
            try:
                self.admit(spec, tuple(row.assign_to) if row.assign_to else None)
            except (InvalidInput, SimError, InfeasibleTask) as exc:
                self.fail_stored(row.id, str(exc))

    # -- admission ---------------------------------------------------------------

    @property
    def open_tasks(self) -> int:
        """Tasks stored and not yet ended."""
        return self._open

    def reserve(self, n: int, limit: int) -> bool:
        """Count ``n`` new tasks as open, unless that would pass ``limit``."""
        with self._open_lock:
            held = self._open if self.active else self.stored_open
            if held + n > limit:
                return False
            self._open += n
            return True

    def release(self, n: int = 1) -> None:
        """``n`` open tasks ended (or were never stored)."""
        with self._open_lock:
            self._open -= n

    # -- the thread --------------------------------------------------------------

    def start(self) -> None:
        """Run ticks in a background thread at the control rate times the speed,
        whenever this instance runs the floor."""
        if not self.threaded:
            return
        self._wanted = True
        if self.active:
            self._spawn()

    def _spawn(self) -> None:
        if self._thread is not None:
            return
        # the runtime computes in long stretches (a batch, a tick of 50 robots);
        # handing the interpreter over every 1 ms instead of 5 keeps the request
        # latency tail short while it does
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="runtime", daemon=True)
        self._thread.start()

    def _halt(self, timeout: float = 5.0) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread after its current tick and store the robots' poses (if
        this instance still runs the floor)."""
        self._wanted = False
        self._halt(timeout)
        if not self.active:
            return
        with self._lock:
            try:
                self._save_robots(force=True)
                self._flush()
            except Fenced:
                self.active = False

    def _loop(self) -> None:
        next_at = time.perf_counter()
        while not self._stop.is_set():
            idle = self.paused or self.speed <= 0
            self._run_commands(write=idle)
            if idle:
                self._stop.wait(0.05)
                next_at = time.perf_counter()
                continue
            try:
                self._tick()
            except Fenced as exc:  # another instance leads: change nothing more
                log.warning("runtime stopped: %s", exc)
                self._fenced()
                return
            except Exception:  # keep the service up; the tick is logged and skipped
                log.exception("runtime tick failed")
            next_at += self.dt / self.speed
            delay = next_at - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                # behind schedule (a high speed): still hand the interpreter to the
                # request handlers between ticks, so the API is not starved
                time.sleep(0.001)
                if delay < -MAX_LAG_S:
                    next_at = time.perf_counter()  # do not try to catch up

    def _fenced(self) -> None:
        self.active = False
        self.outbox.discard()
        if self.on_fenced is not None:
            self.on_fenced()

    def _run_commands(self, write: bool = True) -> None:
        """Every queued command, then one write for all they changed: at once where
        a caller waits on one or ``write`` says so, else with the tick that
        follows (one transaction, not two, a tick under a stream of new tasks)."""
        done: list[tuple[Future[Any], Any, BaseException | None]] = []
        waited = False
        with self._lock:
            while True:
                try:
                    fn, fut, wait = self._commands.get_nowait()
                except queue.Empty:
                    break
                if not fut.set_running_or_notify_cancel():
                    continue
                waited = waited or wait
                try:
                    done.append((fut, fn(self.sim), None))
                except Exception as exc:
                    done.append((fut, None, exc))
            if not done:
                return
            if waited or write:
                try:
                    self._flush()
                except Fenced as exc:
                    done = [(f, None, exc) for f, _, _ in done]
                    self._fenced()
            if waited:  # a caller waits: it reads the snapshot next
                self.snapshot = self._snapshots.build(self.ticks)
        for fut, result, error in done:
            if error is None:
                fut.set_result(result)
            else:
                fut.set_exception(error)

    def post(self, fn: Callable[[Simulation], Any]) -> None:
        """Run ``fn(sim)`` in the runtime before its next tick, without waiting (at
        once in deterministic mode). Failures are logged; on an instance that does
        not run the floor nothing runs (the leader takes the stored command)."""
        if not self.active:
            return
        if not self.threaded or self._thread is None:
            try:
                self.call(fn)
            except Exception:
                log.exception("runtime command failed")
            return
        fut: Future[Any] = Future()
        fut.add_done_callback(_log_failure)
        self._commands.put((fn, fut, False))

    def call(
        self, fn: Callable[[Simulation], T], timeout: float = 10.0, write: bool = True
    ) -> T:
        """Run ``fn(sim)`` in the runtime (at once in deterministic mode) and return
        its result; its exceptions are raised here. On an instance that does not
        run the floor only reads (``write`` False) run, on the simulation it keeps
        for checks; a write raises :class:`NotLeader`."""
        if not self.active:
            if write:
                raise NotLeader("this instance does not run the floor")
            with self._lock:
                return fn(self.sim)
        if not self.threaded or self._thread is None:
            with self._lock:
                result = fn(self.sim)
                self._flush()
                self.snapshot = self._snapshots.build(self.ticks)
            return result
        fut: Future[T] = Future()
        self._commands.put((fn, fut, True))
        return fut.result(timeout)

    def advance(self, seconds: float) -> None:
        """Deterministic mode: run ``seconds`` of simulated time now."""
        if not self.active:
            return
        steps = max(1, round(seconds / self.dt))
        try:
            for _ in range(steps):
                self._tick()
        except Fenced as exc:
            log.warning("runtime stopped: %s", exc)
            self._fenced()
            return
        self._fresh_snapshot()

    def _fresh_snapshot(self) -> None:
        """The snapshot of the last tick, where the rate left an older one."""
        with self._lock:
            if self.snapshot.tick != self.ticks:
                self.snapshot = self._snapshots.build(self.ticks)

    def _tick(self) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self.sim.tick()
            if self.drivers is not None:
                self.drivers.tick(self.sim, t0)
            self.ticks += 1
            self._robot_changes()
            self._save_robots()
            self._flush()
            if (
                t0 - self._snapshot_at >= 0.9 * self.snapshot_period_s  # jitter
                and self.ticks - self.snapshot.tick >= self._snapshot_ticks
            ):
                self._snapshot_at = t0
                self.snapshot = self._snapshots.build(self.ticks)
            if self.sim.time - self._last_prune > PRUNE_EVERY_S:
                self._last_prune = self.sim.time
                self.prune()
        spent = time.perf_counter() - t0
        self.tick_s.append(spent)
        if self.metrics is not None:
            self.metrics.tick_duration.observe(spent)
        if len(self.tick_s) > 10_000:
            del self.tick_s[:5_000]
        if self.on_tick is not None:
            try:
                self.on_tick(self.snapshot)
            except Exception:
                log.exception("on_tick hook failed")

    # -- what changed ------------------------------------------------------------

    def _changed(self, rec: TaskRecord, kind: str, detail: str) -> None:
        """The simulation's listener: a task record changed (``kind``: its status)."""
        change = TaskChange.of_record(rec, kind)
        if rec.status in FINAL and rec.actual_s is not None and self.metrics:
            self.metrics.task_duration.labels(status=rec.status).observe(rec.actual_s)
        if kind == "late" and self.metrics:
            self.metrics.tasks_late.inc()
        if kind == TaskStatus.QUEUED:
            with contextlib.suppress(InvalidInput):  # not handed over yet
                change = change.with_load(self.sim.dispatcher.task(rec.id).pickup)
        first = kind == TaskStatus.QUEUED and rec.attempts == 0 and not detail
        hook_type = _TASK_HOOKS.get(kind)
        if kind == TaskStatus.QUEUED and first:
            hook_type = None  # task.created was sent when it was stored
        hook = (
            _task_hook(hook_type, rec.id, rec.status, detail, rec.robots)
            if hook_type
            else None
        )
        event = self._record(
            kind, rec.id, None, {"detail": detail, "status": rec.status}, hook
        )
        group: list[Record] = [] if first else [change]  # (stored as queued)
        group.append(event)
        if rec.status in FINAL:
            group.append(TaskForgotten(rec.id))
            self.release()
        self.outbox.add(*group)

    def _record(
        self,
        kind: str,
        task: str | None,
        robot: str | None,
        data: dict[str, Any],
        hook: WebhookEvent | None = None,
    ) -> EventRecord:
        if hook is not None:
            hook.data["sim_time"] = self.sim.time
        return EventRecord(kind, task, robot, data, self.sim.time, hook)

    def _robot_changes(self) -> None:
        ex = self.sim.executor
        for rid in self.sim.world.ids:
            now = (ex.robot_state(rid).value, ex.task_of(rid))
            before = self._robot_states.get(rid)
            if before != now:
                self._robot_states[rid] = now
                hook = None
                if before is not None and (before[0] == "offline") != (
                    now[0] == "offline"
                ):
                    went = "offline" if now[0] == "offline" else "online"
                    hook = WebhookEvent(f"robot.{went}", {"robot_id": rid})
                self.outbox.add(
                    self._record(
                        "robot", None, rid, {"state": now[0], "task": now[1]}, hook
                    )
                )

    def _save_robots(self, force: bool = False) -> None:
        """Poses go to the database once a simulated second (and on stop)."""
        if not force and self.sim.time - self._last_pose_save < 1.0:
            return
        self._last_pose_save = self.sim.time
        poses = self.sim.world.poses
        ex = self.sim.executor
        rows = []
        for k, rid in enumerate(self.sim.world.ids):
            rows.append(
                {
                    "id": rid,
                    "x": float(poses[k, 0]),
                    "y": float(poses[k, 1]),
                    "theta": float(poses[k, 2]),
                    "state": ex.robot_state(rid).value,
                    "online": ex.robot_state(rid).value != "offline",
                    "task_id": ex.task_of(rid),
                    "soc": ex.charge(rid),
                }
            )
        self.outbox.add(RobotPoses(tuple(rows)))

    def _flush(self) -> None:
        """Write what changed since the last flush; ended tasks are then forgotten."""
        decisions = self.sim.decisions[self._decisions_seen :]
        self._decisions_seen = len(self.sim.decisions)
        if len(self.sim.decisions) > 1000:
            del self.sim.decisions[:500]
            self._decisions_seen = len(self.sim.decisions)
        for tid in self.outbox.flush(decisions):
            self.sim.forget(tid)

    def prune(self) -> None:
        """Keep the newest ``event_retention`` events, and as many applied
        commands and webhook deliveries that have ended (with their attempts); an
        SQLite file gives the freed pages back."""
        with self.outbox.begin() as conn:
            keep = self.event_retention
            top = conn.scalar(select(func.max(CommandRow.id)))
            if top is not None and top > keep:
                conn.execute(
                    delete(CommandRow).where(
                        CommandRow.id <= top - keep, CommandRow.done_at.is_not(None)
                    )
                )
            top = conn.scalar(select(func.max(EventRow.id)))
            if top is not None and top > keep:
                conn.execute(delete(EventRow).where(EventRow.id <= top - keep))
            top = conn.scalar(select(func.max(DeliveryRow.id)))
            if top is not None and top > keep:
                old = (DeliveryRow.id <= top - keep) & DeliveryRow.status.in_(
                    ENDED_DELIVERY
                )
                conn.execute(
                    delete(AttemptRow).where(
                        AttemptRow.delivery_id.in_(select(DeliveryRow.id).where(old))
                    )
                )
                conn.execute(delete(DeliveryRow).where(old))
            reclaim(conn)


_TASK_HOOKS: dict[str, str] = {
    TaskStatus.QUEUED: "task.requeued",
    TaskStatus.ASSIGNED: "task.assigned",
    TaskStatus.IN_PROGRESS: "task.started",
    TaskStatus.COMPLETED: "task.completed",
    TaskStatus.FAILED: "task.failed",
    TaskStatus.CANCELED: "task.canceled",
    "at_risk": "task.at_risk",
    "late": "task.late",
}
"""The webhook event each status change sends (a phase change sends none), and
the deadline warnings."""


def _task_hook(
    kind: str,
    task_id: str,
    status: str,
    detail: str,
    robots: tuple[str, ...] = (),
) -> WebhookEvent:
    return WebhookEvent(
        kind,
        {
            "task_id": task_id,
            "status": str(status),
            "detail": detail,
            "robots": list(robots),
        },
    )


def _log_failure(fut: Future[Any]) -> None:
    exc = fut.exception()
    if exc is not None:
        log.error("runtime command failed: %s", exc)

"""Several ``dispatcher serve`` processes on one PostgreSQL database: exactly one
leader runs the floor, the others stand by and serve the API.

The database coordinates them, as Kubernetes leases and Patroni do, with no
consensus system of our own:

- **A lease** (``leader_lease``): holder, epoch and expiry on the database's clock.
  The leader renews it every ``renew_s``; a standby takes it once it has passed
  ``ttl_s`` with one compare-and-set statement that bumps the epoch. A session
  advisory lock keyed by its epoch, which the leader holds on a connection of
  its own, is a fast path only: a killed leader's connection closes and frees the
  lock at once, and a standby that finds it free takes the lease from that epoch
  before it expires. A hung leader keeps its connection, and so its lock: its
  lease must run out first.
- **Fencing.** Every transaction the runtime writes in starts by reading the lease
  row ``FOR SHARE`` where the epoch is still its own (:class:`Fence`): after a
  takeover it finds none, raises :class:`Fenced` and rolls back, so a leader that
  resumes after its lease passed changes nothing, then steps down.
- **Commands** (``commands``): a write any instance accepts (a task to admit, a
  cancel, a robot or charger out of service) is stored with it; the leader polls
  for them and applies each once (they are idempotent, so a takeover between
  applying and marking one done repeats it harmlessly).
- **A stored snapshot** (``fleet_snapshots``): the leader's latest fleet view,
  twice a second, which standbys serve for robots and fleet, with its age.

SQLite stays single-process: :func:`single_instance_lock` refuses a second
``serve`` on the same file.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from datetime import datetime
from pathlib import Path
from typing import IO, Any

from sqlalchemy import insert, select, text, update
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import OperationalError, SQLAlchemyError

from app.db import CommandRow, EventRow, SnapshotRow, now_utc, table
from app.lease import Fence, Fenced, Lease, LeaseState
from app.metrics import ServiceMetrics
from app.runtime.snapshot import BatteryView, RobotView, Snapshot, TeamView
from app.webhooks import Subscriptions

__all__ = [
    "Node",
    "SecondInstance",
    "add_command",
    "single_instance_lock",
    "snapshot_body",
    "snapshot_of",
]

log = logging.getLogger("dispatcher.ha")

_LEADER_LOCK = 0x64697370  # "disp": with the epoch, the key the leader holds
_PROBE_AFTER_S = 2.0  # a new leader has this long to take its lock


class SecondInstance(Exception):
    """Another ``serve`` already runs on this SQLite file."""


def add_command(conn: Connection, kind: str, payload: dict[str, Any]) -> None:
    """Store a command for the leader in the caller's transaction."""
    conn.execute(
        insert(table(CommandRow)),
        {"kind": kind, "payload": payload, "created_at": now_utc(), "done_at": None},
    )


# -- the stored snapshot ------------------------------------------------------


def snapshot_body(snap: Snapshot, open_tasks: int) -> dict[str, Any]:
    """A snapshot as JSON (and the open-task count admission needs)."""
    return {
        "time": snap.time,
        "tick": snap.tick,
        "robots": [asdict(r) for r in snap.robots],
        "teams": [asdict(t) for t in snap.teams],
        "tasks_by_status": snap.tasks_by_status,
        "pool": snap.pool,
        "paths": {k: [list(p) for p in v] for k, v in snap.paths.items()},
        "open_tasks": [[t[0], t[1], list(t[2]), list(t[3])] for t in snap.open_tasks],
        "sensed_obstacles": sorted(snap.sensed_obstacles),
        "allocation": snap.allocation,
        "open": open_tasks,
    }


def snapshot_of(body: dict[str, Any]) -> Snapshot:
    """The snapshot :func:`snapshot_body` stored."""
    robots = []
    for r in body["robots"]:
        battery = r.get("battery")
        robots.append(
            RobotView(
                **{
                    **r,
                    "queue": tuple(r["queue"]),
                    "battery": BatteryView(**battery) if battery else None,
                }
            )
        )
    teams = [
        TeamView(
            t["task"],
            tuple(t["robots"]),
            tuple((int(a), int(b)) for a, b in t["edges"]),
            t["stage"],
            tuple(t["errors"]),
            t["heading_error"],
        )
        for t in body["teams"]
    ]
    return Snapshot(
        float(body["time"]),
        int(body["tick"]),
        tuple(robots),
        tuple(teams),
        dict(body["tasks_by_status"]),
        int(body["pool"]),
        {
            k: tuple((float(p[0]), float(p[1])) for p in v)
            for k, v in body["paths"].items()
        },
        tuple(
            (
                t[0],
                t[1],
                (float(t[2][0]), float(t[2][1])),
                (float(t[3][0]), float(t[3][1])),
            )
            for t in body["open_tasks"]
        ),
        frozenset(int(i) for i in body["sensed_obstacles"]),
        dict(body["allocation"]),
    )


# -- SQLite: one process ------------------------------------------------------


_held: list[IO[str]] = []


def single_instance_lock(database_url: str) -> None:
    """Hold, for the life of this process, a lock beside an SQLite file;
    :class:`SecondInstance` if another process holds it. Nothing for in-memory or
    other databases."""
    if not database_url.startswith("sqlite") or ":memory:" in database_url:
        return
    import fcntl

    path = database_url.split(":///", 1)[-1]
    lock_path = Path(path).with_name(Path(path).name + ".lock")
    f = open(lock_path, "a+")  # noqa: SIM115 - held until the process ends
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise SecondInstance(
            f"another dispatcher serve already runs on {path}; two instances need "
            "PostgreSQL (DISPATCHER_DATABASE_URL=postgresql://...)"
        ) from None
    _held.append(f)


# -- the coordinator ------------------------------------------------------------


class Node:
    """This process's part in the group: its role, the lease kept or sought, the
    commands applied and the snapshot stored while it leads, the stored snapshot
    read while it stands by.

    With ``lease`` None (SQLite) it simply leads. In deterministic mode
    (:meth:`start` never called) the lease is sought once, at :meth:`join`."""

    def __init__(
        self,
        engine: Engine,
        runtime: Any,
        instance: str,
        lease: Lease | None = None,
        renew_s: float = 1.0,
        metrics: ServiceMetrics | None = None,
        subscriptions: Subscriptions | None = None,
        apply: Callable[[list[CommandRow]], None] | None = None,
    ) -> None:
        self.engine = engine
        self.runtime = runtime
        self.instance = instance
        self.lease = lease
        self.fence: Fence = runtime.fence
        self.renew_s = float(renew_s)
        self.metrics = metrics
        self.subscriptions = subscriptions
        self.apply = apply
        self.epoch: int | None = None
        self.leader: str | None = instance if lease is None else None
        self.snapshot_at: datetime | None = None
        self._valid_until = 0.0  # monotonic: the lease is surely ours until then
        self._locked: int | None = None  # the epoch whose advisory lock we hold
        self._lock_conn: Connection | None = None
        self._stop = threading.Event()
        self._lost = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_snapshot_tick = -1
        self._snapshot_sent = -1e9
        self._last_subs = 0.0
        self._seen_epoch = 0
        runtime.on_fenced = self._on_fenced

    # -- role ------------------------------------------------------------------

    @property
    def is_leader(self) -> bool:
        """Whether this instance runs the floor now: it holds the lease, and its
        last renewal is recent enough that no standby can have taken it."""
        if self.lease is None:
            return True
        if not self._threads:  # deterministic mode: nothing renews, the fence holds
            return self.epoch is not None
        return self.epoch is not None and time.monotonic() < self._valid_until

    @property
    def role(self) -> str:
        """``leader`` or ``standby``."""
        return "leader" if self.is_leader else "standby"

    @property
    def seen_epoch(self) -> int:
        """The newest lease epoch this instance has seen."""
        return self._seen_epoch

    def snapshot_age_s(self) -> float:
        """How old the fleet view this instance serves is (0 on the leader)."""
        if self.is_leader or self.snapshot_at is None:
            return 0.0
        return max(0.0, (now_utc() - self.snapshot_at).total_seconds())

    # -- life ------------------------------------------------------------------

    def join(self) -> None:
        """Take the lead if it is free (always, without a lease); else stand by
        with the stored snapshot."""
        if self.lease is None:
            self.runtime.activate()
            self._set_metrics()
            return
        self._try_lead()
        if not self.is_leader:
            self._read_snapshot()

    def start(self) -> None:
        """Keep or seek the lease, apply commands and store snapshots, in threads."""
        if self.lease is None:
            return
        for name, target in (("lease", self._lease_loop), ("inbox", self._inbox_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop the threads (then the runtime stores what it holds, and
        :meth:`release` lets the lease go, so a standby takes over at once)."""
        self._stop.set()
        for t in self._threads:
            t.join(5.0)
        self._threads = []

    def release(self) -> None:
        """Give the lease up (after the runtime stopped and stored its state)."""
        if self.lease is not None and self.epoch is not None:
            try:
                self.lease.release(self.epoch)
            except SQLAlchemyError:
                log.warning("could not release the lease; it expires by itself")
            self.epoch = None
        self._unlock()
        if self._lock_conn is not None:
            self._lock_conn.close()
            self._lock_conn = None

    # -- the lease ----------------------------------------------------------------

    def _on_fenced(self) -> None:
        """The runtime found a write fenced: step down (from the lease thread, or
        at once in deterministic mode)."""
        if self._threads:
            self._lost.set()
        elif self.epoch is not None:
            self._step_down("a write was fenced: another instance leads")

    def _lease_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if self.epoch is not None:
                    self._keep()
                else:
                    self._try_lead()
                    if self.epoch is None:
                        self._read_snapshot()
            except SQLAlchemyError as exc:
                log.warning(
                    "lease: database unavailable (%s)", str(exc).splitlines()[0]
                )
                if self.epoch is not None and time.monotonic() >= self._valid_until:
                    self._step_down("the database did not answer within the lease")
            wait = self.renew_s if self.epoch is not None else self.renew_s / 2
            if self._lost.wait(wait):
                self._lost.clear()
                if self.epoch is not None:
                    self._step_down("a write was fenced: another instance leads")

    def _keep(self) -> None:
        assert self.lease is not None and self.epoch is not None
        sent = time.monotonic()
        if self.lease.renew(self.epoch):
            self._valid_until = sent + self.lease.ttl_s - 0.5
            if self._locked is None:
                self._lock(self.epoch)
        else:
            self._step_down("the lease passed to another instance")

    def _try_lead(self) -> None:
        """Take the lease if it expired, or if its holder is gone: a holder takes
        an advisory lock keyed by its epoch on a connection of its own, which
        the server frees the moment that process dies."""
        assert self.lease is not None
        sent = time.monotonic()
        state = self.lease.current()
        self._saw(state)
        try:
            if state.live:
                if state.held_s < _PROBE_AFTER_S or not self._probe(state.epoch):
                    return
                epoch = self.lease.acquire(seen_epoch=state.epoch)
            else:
                epoch = self.lease.acquire()
        except OperationalError as exc:
            # the old holder, lapsed or gone, holds the lease row from a
            # transaction it never ends: end its sessions, try again next round
            if state.holder and state.holder != self.instance:
                n = self.lease.evict(state.holder)
                log.warning(
                    "lease row held by %s (%s): ended its %d sessions",
                    state.holder,
                    str(exc).splitlines()[0],
                    n,
                )
            return
        if epoch is None:
            self._saw(self.lease.current())
            return
        self._valid_until = sent + self.lease.ttl_s - 0.5
        self._lead(epoch, state.holder)

    def _lead(self, epoch: int, previous: str | None) -> None:
        self.epoch = epoch
        self.fence.epoch = epoch
        self._lock(epoch)
        self.leader = self.instance
        self._seen_epoch = epoch
        t0 = time.perf_counter()
        try:
            self.runtime.activate()
        except Exception:
            log.exception("taking over failed; standing by again")
            self._step_down("taking over failed")
            return
        log.warning(
            "%s leads (epoch %d, after %s), runtime rebuilt in %.2f s",
            self.instance,
            epoch,
            previous or "nobody",
            time.perf_counter() - t0,
        )
        try:
            with self.engine.begin() as conn:
                self.fence.check(conn)
                conn.execute(
                    insert(table(EventRow)),
                    {
                        "at": now_utc(),
                        "sim_time": self.runtime.snapshot.time,
                        "kind": "leader.changed",
                        "task_id": None,
                        "robot_id": None,
                        "data": {
                            "leader": self.instance,
                            "epoch": epoch,
                            "previous": previous,
                        },
                    },
                )
        except Fenced:
            self._lost.set()
        if self.metrics is not None:
            self.metrics.leader_changes.inc()
        self._set_metrics()

    def _step_down(self, why: str) -> None:
        log.warning("%s stands by: %s", self.instance, why)
        self.epoch = None
        self.fence.epoch = None
        self._valid_until = 0.0
        self.runtime.deactivate()
        self._unlock()
        self._set_metrics()

    def _saw(self, state: LeaseState) -> None:
        self.leader = state.holder if state.live else None
        if state.epoch > self._seen_epoch:
            if self._seen_epoch and self.metrics is not None:
                self.metrics.leader_changes.inc()
            self._seen_epoch = state.epoch

    def _set_metrics(self) -> None:
        if self.metrics is not None:
            self.metrics.leader.set(
                1.0 if self.epoch is not None or not self.lease else 0.0
            )

    def _conn(self) -> Connection:
        if self._lock_conn is None:
            self._lock_conn = self.engine.connect().execution_options(
                isolation_level="AUTOCOMMIT"
            )
        return self._lock_conn

    def _advisory(self, fn: str, epoch: int) -> bool:
        try:
            got = (
                self._conn()
                .execute(text(f"SELECT {fn}({_LEADER_LOCK}, :epoch)"), {"epoch": epoch})
                .scalar()
            )
        except SQLAlchemyError:
            if self._lock_conn is not None:
                self._lock_conn.invalidate()
                self._lock_conn = None
            self._locked = None  # the server freed what that connection held
            return False
        return bool(got)

    def _lock(self, epoch: int) -> None:
        """Hold the lock that tells standbys the holder of ``epoch`` lives."""
        if self._advisory("pg_try_advisory_lock", epoch):
            self._locked = epoch

    def _unlock(self) -> None:
        if self._locked is not None:
            self._advisory("pg_advisory_unlock", self._locked)
            self._locked = None

    def _probe(self, epoch: int) -> bool:
        """Whether the holder of ``epoch`` is gone: its lock is free."""
        if not self._advisory("pg_try_advisory_lock", epoch):
            return False
        self._advisory("pg_advisory_unlock", epoch)
        return True

    # -- commands, snapshots, subscriptions -------------------------------------

    def _inbox_loop(self) -> None:
        while not self._stop.wait(0.2):
            try:
                self.tick()
            except Fenced:
                self._lost.set()
            except SQLAlchemyError as exc:
                log.warning("inbox: %s", str(exc).splitlines()[0])
            except Exception:
                log.exception("inbox round failed")

    def tick(self) -> None:
        """One round: subscriptions re-read each second; the leader applies
        pending commands and stores its snapshot when it changed."""
        now = time.monotonic()
        if self.subscriptions is not None and now - self._last_subs >= 1.0:
            self._last_subs = now
            self.subscriptions.load(self.engine)
        if not self.is_leader or not self.runtime.active:
            return
        self.run_commands()
        self.store_snapshot()

    def run_commands(self, limit: int = 200) -> int:
        """Apply the oldest pending commands and mark them done; how many."""
        with self.engine.connect() as conn:
            rows = list(
                conn.execute(
                    select(table(CommandRow))
                    .where(table(CommandRow).c.done_at.is_(None))
                    .order_by(table(CommandRow).c.id)
                    .limit(limit)
                ).all()
            )
        if not rows:
            return 0
        if self.apply is not None:
            self.apply([CommandRow(**r._mapping) for r in rows])
        with self.engine.begin() as conn:
            self.fence.check(conn)
            conn.execute(
                update(table(CommandRow))
                .where(table(CommandRow).c.id.in_([r.id for r in rows]))
                .values(done_at=now_utc())
            )
        return len(rows)

    def store_snapshot(self, every_s: float = 0.5) -> None:
        """Store the runtime's snapshot for standbys, if it changed and ``every_s``
        passed since the last one."""
        snap = self.runtime.snapshot
        now = time.monotonic()
        if snap.tick == self._last_snapshot_tick or now - self._snapshot_sent < every_s:
            return
        self._snapshot_sent = now
        body = snapshot_body(snap, self.runtime.open_tasks)
        at = now_utc()
        values = {"holder": self.instance, "epoch": self.epoch, "at": at, "body": body}
        with self.engine.begin() as conn:
            self.fence.check(conn)
            done = conn.execute(
                update(table(SnapshotRow))
                .where(table(SnapshotRow).c.name == "fleet")
                .values(values)
            ).rowcount
            if not done:
                conn.execute(insert(table(SnapshotRow)), {"name": "fleet", **values})
        self._last_snapshot_tick = snap.tick

    def _read_snapshot(self) -> None:
        """A standby serves the leader's last stored snapshot (read only when the
        leader has stored a new one)."""
        with self.engine.connect() as conn:
            at = conn.scalar(select(SnapshotRow.at).where(SnapshotRow.name == "fleet"))
            if at is None or at == self.snapshot_at or self.runtime.active:
                return
            body = conn.scalar(
                select(SnapshotRow.body).where(
                    SnapshotRow.name == "fleet", SnapshotRow.at == at
                )
            )
        if body is None:  # replaced between the two reads: the next round has it
            return
        self.runtime.snapshot = snapshot_of(body)
        self.runtime.stored_open = int(body.get("open", 0))
        self.snapshot_at = at

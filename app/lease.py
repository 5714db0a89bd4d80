"""The leader's lease and the fence on the runtime's writes (see :mod:`app.ha`).

A lease row in ``leader_lease`` names its holder and an epoch that rises with every
new holder; its expiry is on the database's clock. A transaction that writes for
the runtime first reads the row ``FOR SHARE`` where the epoch is still its own: a
takeover's update waits for it, and after one it finds nothing and raises
:class:`Fenced`.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from sqlalchemy import text
from sqlalchemy.engine import Connection, Engine

__all__ = [
    "Fence",
    "Fenced",
    "Lease",
    "LeaseState",
    "NotLeader",
    "fenced_begin",
    "instance_name",
]

LEASE = "runtime"


class Fenced(Exception):
    """This instance's lease passed to another: what it was writing is not kept."""


class NotLeader(Exception):
    """A write for the runtime reached an instance that does not run it."""


def instance_name() -> str:
    """This process's name in the lease: host, pid and a random tail (stable for
    the process, new for each start)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


@dataclass(frozen=True)
class LeaseState:
    """The lease as the database has it: its holder, epoch, whether it is live
    (not expired), the seconds left and the seconds since it was taken."""

    holder: str | None
    epoch: int
    live: bool
    left_s: float
    held_s: float = 0.0


class Lease:
    """The leader's lease in ``leader_lease``, every time on the database's clock."""

    def __init__(self, engine: Engine, instance: str, ttl_s: float = 5.0) -> None:
        self.engine = engine
        self.instance = instance
        self.ttl_s = float(ttl_s)

    def acquire(self, seen_epoch: int | None = None) -> int | None:
        """Take the lease if it is free or has expired, or if its epoch is still
        ``seen_epoch`` (a holder known dead): one statement that bumps the epoch.
        The new epoch, or None."""
        sql = text(
            "INSERT INTO leader_lease (name, holder, epoch, expires_at, acquired_at) "
            "VALUES (:name, :me, 1, now() + make_interval(secs => :ttl), now()) "
            "ON CONFLICT (name) DO UPDATE SET holder = excluded.holder, "
            "epoch = leader_lease.epoch + 1, expires_at = excluded.expires_at, "
            "acquired_at = excluded.acquired_at "
            "WHERE leader_lease.expires_at < now() OR leader_lease.epoch = :seen "
            "RETURNING epoch"
        )
        with self.engine.begin() as conn:
            # an old leader's transaction mid-write holds the row: do not hang on it
            conn.execute(text("SET LOCAL lock_timeout = 1000"))
            epoch = conn.execute(
                sql,
                {
                    "name": LEASE,
                    "me": self.instance,
                    "ttl": self.ttl_s,
                    "seen": -1 if seen_epoch is None else seen_epoch,
                },
            ).scalar()
        return int(epoch) if epoch is not None else None

    def renew(self, epoch: int) -> bool:
        """Extend the lease by ``ttl_s`` from now, if it is still ours."""
        with self.engine.begin() as conn:
            conn.execute(text("SET LOCAL lock_timeout = 1000"))
            got = conn.execute(
                text(
                    "UPDATE leader_lease SET expires_at = now() + "
                    "make_interval(secs => :ttl) WHERE name = :name AND holder = :me "
                    "AND epoch = :epoch RETURNING epoch"
                ),
                {"name": LEASE, "me": self.instance, "ttl": self.ttl_s, "epoch": epoch},
            ).scalar()
        return got is not None

    def release(self, epoch: int) -> None:
        """Let the lease go at once (a clean stop): a standby need not wait."""
        with self.engine.begin() as conn:
            conn.execute(
                text(
                    "UPDATE leader_lease SET expires_at = now() - interval '1 second' "
                    "WHERE name = :name AND holder = :me AND epoch = :epoch"
                ),
                {"name": LEASE, "me": self.instance, "epoch": epoch},
            )

    def evict(self, holder: str) -> int:
        """End every database session of ``holder`` (a holder whose lease lapsed,
        hung with a transaction open, blocks the takeover with its row lock: the
        server's idle-in-transaction timeout does not end a session stuck mid
        message). How many were ended."""
        with self.engine.connect() as conn:
            ended = conn.execute(
                text(
                    "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                    "WHERE application_name = :holder AND pid <> pg_backend_pid()"
                ),
                {"holder": holder[:63]},
            ).scalar()
            conn.commit()
        return int(ended or 0)

    def current(self) -> LeaseState:
        """Who holds the lease now."""
        with self.engine.connect() as conn:
            row = conn.execute(
                text(
                    "SELECT holder, epoch, expires_at > now(), "
                    "extract(epoch from expires_at - now()), "
                    "extract(epoch from now() - acquired_at) "
                    "FROM leader_lease WHERE name = :name"
                ),
                {"name": LEASE},
            ).first()
        if row is None:
            return LeaseState(None, 0, False, 0.0)
        return LeaseState(
            row[0], int(row[1]), bool(row[2]), float(row[3]), float(row[4])
        )

    def check(self, conn: Connection, epoch: int) -> None:
        """Raise :class:`Fenced` unless ``epoch`` is still the lease's, and hold the
        row shared until ``conn``'s transaction ends, so no takeover commits
        between this check and the writes after it."""
        got = conn.execute(
            text(
                "SELECT epoch FROM leader_lease WHERE name = :name AND holder = :me "
                "AND epoch = :epoch FOR SHARE"
            ),
            {"name": LEASE, "me": self.instance, "epoch": epoch},
        ).scalar()
        if got is None:
            raise Fenced(f"lease epoch {epoch} of {self.instance} is no longer current")


class Fence:
    """What the runtime's writes are conditional on. Without a lease (SQLite, one
    process) it lets everything through; with one, only the epoch held now."""

    def __init__(self, lease: Lease | None = None) -> None:
        self.lease = lease
        self.epoch: int | None = None

    def check(self, conn: Connection) -> None:
        """Raise :class:`Fenced` unless this instance may write as the leader."""
        if self.lease is None:
            return
        if self.epoch is None:
            raise Fenced(f"{self.lease.instance} does not hold the lease")
        self.lease.check(conn, self.epoch)


@contextmanager
def fenced_begin(engine: Engine, lock: Any, fence: Fence) -> Iterator[Connection]:
    """A write transaction of the leader's: the writers' lock, then the fence."""
    with lock, engine.begin() as conn:
        fence.check(conn)
        yield conn

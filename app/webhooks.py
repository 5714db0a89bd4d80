"""Webhooks: signed event deliveries, at least once, from a durable outbox.

A change the service reports (a task created, assigned, started, completed, failed,
canceled or requeued; a robot going offline or online) becomes one
:class:`WebhookEvent`. For every subscription that wants its type, a row goes into
``webhook_deliveries`` in the same transaction as the change itself, so a crash
can lose neither. The :class:`DeliveryWorker` POSTs each row, oldest first per
subscription, and retries timeouts, connection errors, 408, 429 and 5xx with
exponential backoff and jitter, up to ``webhook_max_attempts``; any other answer
ends the delivery. A delivery is repeated when the service dies between sending
it and storing the answer: receivers de-duplicate by ``Dispatcher-Event-Id``.

Each delivery is ``{"id", "type", "created_at", "data"}`` with the header
``Dispatcher-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256 of "<t>.<body>">``
keyed by the subscription's secret (:func:`verify` checks one).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import random
import re
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx
from sqlalchemy import func, insert, select, update
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from app.db import AttemptRow, DeliveryRow, WebhookRow, now_utc, table
from app.lease import Fence, Fenced, fenced_begin

__all__ = [
    "ENDED_DELIVERY",
    "EVENT_TYPES",
    "DeliveryPolicy",
    "DeliveryWorker",
    "Destinations",
    "EventType",
    "Subscriptions",
    "WebhookEvent",
    "delivery_rows",
    "sign",
    "url_problem",
    "verify",
    "write_deliveries",
]

log = logging.getLogger("dispatcher.webhooks")

EventType = Literal[
    "task.created",
    "task.assigned",
    "task.started",
    "task.completed",
    "task.failed",
    "task.canceled",
    "task.requeued",
    "task.at_risk",
    "task.late",
    "robot.offline",
    "robot.online",
]

EVENT_TYPES: dict[str, str] = {
    "task.created": "a task was accepted and stored",
    "task.assigned": "a task was allocated to its robots",
    "task.started": "its robots started on it",
    "task.completed": "its load was set down at the dropoff",
    "task.failed": "it ended without being done (data.detail says why)",
    "task.canceled": "it was canceled by request",
    "task.requeued": "it went back to the queue (a robot went offline, a retry)",
    "task.at_risk": "its estimated end passed its deadline (once until it recovers)",
    "task.late": "it was completed after its deadline (data.detail says by how much)",
    "robot.offline": "a robot was taken out of service",
    "robot.online": "a robot was returned to service",
}
"""Every event type a subscription may ask for, and when it is sent."""

PENDING, DELIVERED, FAILED, CANCELED = "pending", "delivered", "failed", "canceled"
ENDED_DELIVERY = (DELIVERED, FAILED, CANCELED)
"""Statuses a delivery never leaves."""

_RETRY_STATUS = {408, 429}


@dataclass(frozen=True)
class WebhookEvent:
    """One event as subscribers receive it: ``type`` (a key of
    :data:`EVENT_TYPES`) and its ``data``."""

    type: str
    data: dict[str, Any]


def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The ``Dispatcher-Signature`` header: ``t=<timestamp>,v1=<hex HMAC-SHA256>``
    of ``"<timestamp>.<body>"`` keyed by ``secret``."""
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256)
    return f"t={timestamp},v1={mac.hexdigest()}"


def verify(
    secret: str,
    header: str,
    body: bytes,
    tolerance_s: float = 300.0,
    now: float | None = None,
) -> bool:
    """Whether ``header`` signs ``body`` with ``secret``, made within
    ``tolerance_s`` of ``now`` (what a receiver checks; constant time)."""
    parts = dict(p.split("=", 1) for p in header.split(",") if "=" in p)
    try:
        t = int(parts["t"])
    except (KeyError, ValueError):
        return False
    if abs((time.time() if now is None else now) - t) > tolerance_s:
        return False
    expected = sign(secret, t, body).split("v1=", 1)[1]
    return hmac.compare_digest(expected, parts.get("v1", ""))


def _private(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    return not ip.is_global or ip.is_multicast


_HOST = re.compile(r"^(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.?)+$", re.I)
_HOW = (
    "list it in DISPATCHER_WEBHOOK_ALLOWED_NETWORKS, or set "
    "DISPATCHER_WEBHOOK_ALLOW_PRIVATE=true to allow every private address"
)


@dataclass(frozen=True)
class Destinations:
    """Which private webhook destinations are allowed: all of them
    (``allow_private``), or those in ``networks`` and those the URL names by one of
    ``hosts``; every other private, loopback, link-local or reserved one is refused."""

    allow_private: bool = False
    networks: tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...] = ()
    hosts: frozenset[str] = frozenset()

    @classmethod
    def parse(cls, entries: Sequence[str], allow_private: bool = False) -> Destinations:
        """From CIDRs (``10.20.0.0/16``), addresses and host names; ValueError
        naming an entry that is none of them."""
        networks, hosts = [], set()
        for raw in entries:
            entry = raw.strip()
            try:
                networks.append(ipaddress.ip_network(entry, strict=False))
                continue
            except ValueError:
                pass
            if "/" in entry or not _HOST.match(entry):
                raise ValueError(
                    f"{raw!r} is not a network (CIDR such as 10.20.0.0/16), an "
                    "address or a host name"
                )
            hosts.add(entry.lower().rstrip("."))
        return cls(allow_private, tuple(networks), frozenset(hosts))

    def named(self, host: str) -> bool:
        """Whether ``host`` is one of the allowed host names."""
        return host.lower().rstrip(".") in self.hosts

    def allows(self, host: str, address: str) -> bool:
        """Whether a URL naming ``host`` may be delivered to ``address``."""
        if self.allow_private or not _private(address) or self.named(host):
            return True
        ip = ipaddress.ip_address(address)
        return any(ip in net for net in self.networks if net.version == ip.version)


def url_problem(url: str, allowed: Destinations | bool = False) -> str | None:
    """Why ``url`` cannot be a webhook target, or None. Only ``http(s)`` with a host
    and no credentials; a host that is a private, loopback, link-local or reserved
    address (or ``localhost``) only where ``allowed`` allows it (True: all). Host
    names are resolved, and checked again, at each delivery."""
    if isinstance(allowed, bool):
        allowed = Destinations(allowed)
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        return f"not a valid URL: {exc}"
    if parts.scheme not in ("http", "https"):
        return "only http and https URLs are accepted"
    host = parts.hostname
    if not host:
        return "the URL has no host"
    if parts.username is not None or parts.password is not None:
        return "credentials in the URL are not accepted (they would be shown)"
    if port == 0:
        return "port 0 is not a port"
    if allowed.allow_private or allowed.named(host):
        return None
    if host == "localhost" or host.endswith(".localhost"):
        return f"a loopback host is refused ({_HOW})"
    try:
        if not allowed.allows(host, host):
            return f"{host} is a private or reserved address ({_HOW})"
    except ValueError:
        pass  # a name: resolved when delivering
    return None


def _resolves_private(url: str, allowed: Destinations) -> str | None:
    """At delivery: the private address, not allowed, a host name resolves to."""
    host = urlsplit(url).hostname or ""
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError as exc:
        raise httpx.ConnectError(f"cannot resolve {host}: {exc}") from None
    for info in infos:
        address = str(info[4][0])
        if not allowed.allows(host, address):
            return address
    return None


class Subscriptions:
    """The live subscriptions, kept in memory for the writers (the runtime's outbox
    and task submission) so a change finds its subscribers without a query."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_type: dict[str, tuple[str, ...]] = {}

    def load(self, engine: Engine) -> None:
        """Read every live subscription."""
        with engine.connect() as conn:
            rows = conn.execute(
                select(WebhookRow.id, WebhookRow.events).where(
                    WebhookRow.deleted_at.is_(None)
                )
            ).all()
        with self._lock:
            self._by_type = {}
            for wid, events in rows:
                self._add(wid, events)

    def _add(self, wid: str, events: Iterable[str]) -> None:
        for ev in events:
            self._by_type[ev] = (*self._by_type.get(ev, ()), wid)

    def add(self, wid: str, events: Iterable[str]) -> None:
        """A new subscription."""
        with self._lock:
            self._add(wid, events)

    def remove(self, wid: str) -> None:
        """A deleted one."""
        with self._lock:
            self._by_type = {
                ev: tuple(w for w in ids if w != wid)
                for ev, ids in self._by_type.items()
            }

    def wanting(self, event_type: str) -> tuple[str, ...]:
        """The subscriptions that want ``event_type``."""
        return self._by_type.get(event_type, ())


def delivery_rows(
    subscriptions: Subscriptions, events: Iterable[WebhookEvent], at: datetime
) -> list[dict[str, Any]]:
    """Outbox rows for ``events``: one per subscription that wants each, all
    copies of an event sharing its id."""
    rows = []
    for ev in events:
        targets = subscriptions.wanting(ev.type)
        if not targets:
            continue
        event_id = "evt_" + uuid.uuid4().hex  # random: a restart never reuses one
        body = json.dumps(
            {
                "id": event_id,
                "type": ev.type,
                "created_at": at.isoformat().replace("+00:00", "Z"),
                "data": ev.data,
            },
            separators=(",", ":"),
        )
        for wid in targets:
            rows.append(
                {
                    "webhook_id": wid,
                    "event_id": event_id,
                    "type": ev.type,
                    "body": body,
                    "created_at": at,
                    "status": PENDING,
                    "attempts": 0,
                    "next_attempt_at": at,
                    "delivered_at": None,
                }
            )
    return rows


def write_deliveries(
    conn: Connection,
    subscriptions: Subscriptions | None,
    events: Iterable[WebhookEvent],
    at: datetime,
) -> None:
    """Insert the outbox rows of ``events`` in the caller's transaction."""
    if subscriptions is None:
        return
    rows = delivery_rows(subscriptions, events, at)
    if rows:
        conn.execute(insert(table(DeliveryRow)), rows)


@dataclass(frozen=True)
class DeliveryPolicy:
    """How deliveries are made: the request timeout (s), the most attempts, the
    backoff after the n-th failure (``base_s * 2**(n-1)``, at most ``max_s``, with
    jitter: a random 50-100% of it), and which private destinations are allowed."""

    timeout_s: float = 5.0
    max_attempts: int = 10
    base_s: float = 2.0
    max_s: float = 600.0
    allowed: Destinations = Destinations()

    def backoff(self, attempts: int, rng: random.Random) -> float:
        """Seconds to wait after the ``attempts``-th failed attempt."""
        full = min(self.max_s, self.base_s * 2 ** (attempts - 1))
        return full * rng.uniform(0.5, 1.0)


class DeliveryWorker:
    """Sends what the outbox holds: a thread that polls for each subscription's
    oldest pending delivery whose time has come, and a few senders."""

    def __init__(
        self,
        engine: Engine,
        lock: AbstractContextManager[Any],
        policy: DeliveryPolicy,
        poll_s: float = 0.2,
        senders: int = 4,
        on_result: Callable[[str], None] | None = None,
        fence: Fence | None = None,
        may_send: Callable[[], bool] | None = None,
    ) -> None:
        self.engine = engine
        self.lock = lock
        self.fence = fence if fence is not None else Fence()
        self.may_send = may_send  # only the leader delivers
        self.policy = policy
        self.poll_s = poll_s
        self.on_result = on_result
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool = ThreadPoolExecutor(senders, thread_name_prefix="webhook")
        self._busy: set[str] = set()
        self._busy_lock = threading.Lock()
        self._rng = random.Random()
        self._client = httpx.Client(
            timeout=policy.timeout_s,
            follow_redirects=False,
            headers={"User-Agent": "warehouse-dispatcher-webhooks/0.1"},
        )

    def start(self) -> None:
        """Poll in a background thread."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._loop, name="webhooks", daemon=True
            )
            self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop polling; attempts under way finish (within the request timeout)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._client.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_due()
            except Exception:  # the database may be briefly unavailable: try again
                log.exception("webhook poll failed")
            self._stop.wait(self.poll_s)

    def run_due(self, wait: bool = False) -> int:
        """Start an attempt at each subscription's oldest pending delivery that is
        due (and not already being tried); how many were started. With ``wait``,
        return only once they are done."""
        if self.may_send is not None and not self.may_send():
            return 0
        now = now_utc()
        heads = (
            select(func.min(DeliveryRow.id))
            .where(DeliveryRow.status == PENDING)
            .group_by(DeliveryRow.webhook_id)
        )
        with Session(self.engine) as s:
            due = s.execute(
                select(DeliveryRow, WebhookRow.url, WebhookRow.secret)
                .join(WebhookRow, WebhookRow.id == DeliveryRow.webhook_id)
                .where(
                    DeliveryRow.id.in_(heads),
                    DeliveryRow.next_attempt_at <= now,
                    WebhookRow.deleted_at.is_(None),
                )
            ).all()
        started: list[Future[None]] = []
        for delivery, url, secret in due:
            with self._busy_lock:
                if delivery.webhook_id in self._busy:
                    continue
                self._busy.add(delivery.webhook_id)
            started.append(self._pool.submit(self._attempt, delivery, url, secret))
        if wait:
            for f in started:
                f.result()
        return len(started)

    def _attempt(self, d: DeliveryRow, url: str, secret: str) -> None:
        """Deliver ``d``, then, while they go through, the subscription's next due
        ones at once (a poll apart each, a busy outbox would never drain)."""
        try:
            for _ in range(_RUN):
                if not self._try(d, url, secret) or self._stop.is_set():
                    break
                if self.may_send is not None and not self.may_send():
                    break
                nxt = self._next(d.webhook_id)
                if nxt is None:
                    break
                d = nxt
        except Fenced:  # another instance leads: it delivers this one again
            log.info("delivery %s not recorded: this instance no longer leads", d.id)
        except OperationalError as exc:  # the database went away mid-write
            log.warning("webhook attempt not recorded: %s", str(exc).splitlines()[0])
        except Exception:
            log.exception("webhook attempt failed to record")
        finally:
            with self._busy_lock:
                self._busy.discard(d.webhook_id)

    def _next(self, webhook_id: str) -> DeliveryRow | None:
        """The subscription's oldest pending delivery, if it is due."""
        with Session(self.engine) as s:
            d = s.scalars(
                select(DeliveryRow)
                .where(
                    DeliveryRow.webhook_id == webhook_id,
                    DeliveryRow.status == PENDING,
                )
                .order_by(DeliveryRow.id)
                .limit(1)
            ).first()
        if d is None or d.next_attempt_at > now_utc():
            return None
        return d

    def _try(self, d: DeliveryRow, url: str, secret: str) -> bool:
        """One attempt at ``d``; whether it was delivered."""
        with self.engine.connect() as conn:
            now = conn.execute(
                select(DeliveryRow.status, DeliveryRow.attempts).where(
                    DeliveryRow.id == d.id
                )
            ).one_or_none()
        if now is None or tuple(now) != (PENDING, d.attempts):
            return False  # another round tried it since this one read it
        body = d.body.encode()
        t0 = time.perf_counter()
        code: int | None = None
        error = ""
        retry = False
        try:
            if not self.policy.allowed.allow_private:
                private = _resolves_private(url, self.policy.allowed)
                if private is not None:
                    raise _Refused(f"refused: {url} resolves to {private}, private")
            ts = int(time.time())
            r = self._client.post(
                url,
                content=body,
                headers={
                    "Content-Type": "application/json",
                    "Dispatcher-Signature": sign(secret, ts, body),
                    "Dispatcher-Event-Id": d.event_id,
                    "Dispatcher-Event-Type": d.type,
                },
            )
            code = r.status_code
            if not 200 <= code < 300:
                error = f"HTTP {code}"
                retry = code >= 500 or code in _RETRY_STATUS
        except _Refused as exc:
            error = str(exc)
        except httpx.TimeoutException:
            error, retry = f"timed out after {self.policy.timeout_s:g} s", True
        except httpx.HTTPError as exc:
            error, retry = f"{type(exc).__name__}: {exc}", True
        elapsed = (time.perf_counter() - t0) * 1e3
        attempts = d.attempts + 1
        at = now_utc()
        values: dict[str, Any] = {"attempts": attempts}
        if code is not None and not error:
            values.update(status=DELIVERED, delivered_at=at)
        elif retry and attempts < self.policy.max_attempts:
            wait = self.policy.backoff(attempts, self._rng)
            values["next_attempt_at"] = at + timedelta(seconds=wait)
        else:
            values["status"] = FAILED
        with fenced_begin(self.engine, self.lock, self.fence) as conn:
            conn.execute(
                update(table(DeliveryRow))
                .where(
                    table(DeliveryRow).c.id == d.id,
                    table(DeliveryRow).c.status == PENDING,
                )
                .values(values)
            )
            conn.execute(
                insert(table(AttemptRow)),
                {
                    "delivery_id": d.id,
                    "webhook_id": d.webhook_id,
                    "at": at,
                    "status_code": code,
                    "error": error,
                    "duration_ms": elapsed,
                },
            )
        if self.on_result is not None:
            self.on_result(values.get("status", "retry"))
        return values.get("status") == DELIVERED


_RUN = 500  # deliveries one sender makes in a row before the next poll


class _Refused(Exception):
    pass

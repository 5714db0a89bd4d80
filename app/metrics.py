"""Prometheus metrics of the service: queue depth, allocation latency, task
durations, robot utilisation, webhook attempts, admission refusals (scraped at
``/metrics``)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["ServiceMetrics"]


class ServiceMetrics:
    """One registry per app, so two apps in one process (tests) do not clash."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.allocation_latency = Histogram(
            "dispatcher_allocation_seconds",
            "Compute time of each allocation decision.",
            ["level"],
            buckets=(0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
            registry=self.registry,
        )
        self.task_duration = Histogram(
            "dispatcher_task_duration_seconds",
            "Simulated seconds from a task's start to its end.",
            ["status"],
            buckets=(10, 30, 60, 120, 300, 600, 1200, 3600),
            registry=self.registry,
        )
        self.request_duration = Histogram(
            "dispatcher_http_request_duration_seconds",
            "Time the service took to answer each request (server side), by method, "
            "route template and status class.",
            ["method", "route", "status"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0),
            registry=self.registry,
        )
        self.tasks_created = Counter(
            "dispatcher_tasks_created_total",
            "Tasks accepted by POST /v1/tasks.",
            registry=self.registry,
        )
        self.task_writes = Counter(
            "dispatcher_task_writes_total",
            "Transactions that stored new tasks: requests that arrive together "
            "share one.",
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "dispatcher_queue_depth",
            "Tasks waiting for the next batch.",
            registry=self.registry,
        )
        self.robots = Gauge(
            "dispatcher_robots", "Robots by state.", ["state"], registry=self.registry
        )
        self.utilisation = Gauge(
            "dispatcher_robot_utilisation",
            "Share of online robots that hold a task.",
            registry=self.registry,
        )
        self.tick = Gauge(
            "dispatcher_tick_seconds",
            "Wall time of the last control tick.",
            registry=self.registry,
        )
        self.tick_duration = Histogram(
            "dispatcher_tick_duration_seconds",
            "Wall time of each control tick (at 20 Hz a tick past 0.05 s puts the "
            "simulation behind, made up after).",
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0),
            registry=self.registry,
        )
        self.battery = Gauge(
            "dispatcher_robot_battery",
            "State of charge of each robot, 0 to 1 (with a battery model).",
            ["robot"],
            registry=self.registry,
        )
        self.webhook_attempts = Counter(
            "dispatcher_webhook_attempts_total",
            "Webhook delivery attempts by outcome (delivered, retry, failed).",
            ["result"],
            registry=self.registry,
        )
        self.tasks_late = Counter(
            "dispatcher_tasks_late",
            "Tasks completed after their deadline.",
            registry=self.registry,
        )
        self.admission_refused = Counter(
            "dispatcher_admission_refused_total",
            "Task submissions answered 503 because the backlog was full.",
            registry=self.registry,
        )

        self.leader = Gauge(
            "dispatcher_leader",
            "1 while this instance holds the lease and runs the floor, else 0.",
            registry=self.registry,
        )
        self.leader_changes = Counter(
            "dispatcher_leader_changes",
            "Times this instance saw the lease pass to a new holder.",
            registry=self.registry,
        )
        self.vda5050_messages = Counter(
            "dispatcher_vda5050_messages",
            "VDA 5050 messages received from vehicles, by subtopic.",
            ["subtopic"],
            registry=self.registry,
        )
        self.vda5050_rejected = Counter(
            "dispatcher_vda5050_messages_rejected",
            "VDA 5050 messages from vehicles not taken, by reason (malformed, "
            "schema, unknown_serial, unknown_action, mismatch, topic).",
            ["reason"],
            registry=self.registry,
        )
        self.vda5050_broker = Gauge(
            "dispatcher_vda5050_broker_connected",
            "1 while the MQTT connection to the VDA 5050 broker is up.",
            registry=self.registry,
        )
        self.vda5050_order_latency = Histogram(
            "dispatcher_vda5050_order_latency_seconds",
            "From the tick a task started on a VDA 5050 robot to its order sent.",
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0),
            registry=self.registry,
        )

    def webhook_result(self, result: str) -> None:
        """Count one webhook attempt's outcome."""
        self.webhook_attempts.labels(result=result).inc()

    def bind(
        self,
        queue_depth: Callable[[], float],
        robots: Callable[[], dict[str, int]],
        tick: Callable[[], float],
        charge: Callable[[], dict[str, float]] | None = None,
    ) -> None:
        """Gauges read at scrape time from the runtime's latest snapshot."""
        self.queue_depth.set_function(queue_depth)
        self.tick.set_function(tick)
        self._robots = robots
        self._charge = charge

        def util() -> float:
            counts = robots()
            online = sum(v for k, v in counts.items() if k != "offline")
            return counts.get("busy", 0) / online if online else 0.0

        self.utilisation.set_function(util)

    def refresh(self) -> None:
        """Set the per-state robot gauges (before a scrape)."""
        for state, n in self._robots().items():
            self.robots.labels(state=state).set(n)
        for rid, soc in (self._charge() if self._charge else {}).items():
            self.battery.labels(robot=rid).set(soc)

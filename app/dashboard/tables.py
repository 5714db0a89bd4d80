"""The panels that are text: the fleet summary, the recent tasks (at risk and late
first) and the last allocation decision, each a pure function of what it shows and
a small panel that sends it."""

from __future__ import annotations

import collections
from collections.abc import Iterable, Sequence
from typing import Any

import viser
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db import TaskRow
from app.runtime import Snapshot

__all__ = [
    "AllocationPanel",
    "FleetPanel",
    "TaskTable",
    "allocation_markdown",
    "fleet_markdown",
    "tasks_markdown",
]

LABELS_UP_TO = 20  # robots; larger fleets start with labels off


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def fleet_markdown(snap: Snapshot) -> str:
    """The fleet summary: robots by state, tasks by status, queue depth, clock."""
    states = collections.Counter(r.state for r in snap.robots)
    statuses = dict(sorted(snap.tasks_by_status.items()))
    lines = [
        f"**Robots by state** ({len(snap.robots)}): "
        + ", ".join(f"{k} {v}" for k, v in sorted(states.items())),
        "",
        "**Tasks by status**: "
        + (", ".join(f"{k} {v}" for k, v in statuses.items()) or "none yet"),
        "",
        f"**Queue depth**: {snap.pool} &nbsp; **Teams**: {len(snap.teams)} "
        f"&nbsp; **Sim time**: {snap.time:.1f} s",
    ]
    driven = [r for r in snap.robots if r.driver is not None]
    if driven:
        links = collections.Counter(r.connection or "OFFLINE" for r in driven)
        down = [r.id for r in driven if r.connection != "ONLINE"]
        lines += [
            "",
            f"**VDA 5050 vehicles** ({len(driven)}): "
            + ", ".join(f"{k} {v}" for k, v in sorted(links.items()))
            + (f" &nbsp; **not connected**: {', '.join(down[:8])}" if down else ""),
        ]
    charged = [r for r in snap.robots if r.battery is not None]
    if charged:
        low = min(charged, key=lambda r: r.battery.soc if r.battery else 1.0)
        assert low.battery is not None
        charging = sum(1 for r in charged if r.battery and r.battery.charging)
        lines += [
            "",
            f"**Charging**: {charging} &nbsp; **Lowest charge**: {low.id} "
            f"{low.battery.soc:.0%}",
        ]
    return "\n".join(lines)


def _due(row: TaskRow) -> str:
    """A task's deadline as the table shows it: late by how much, at risk, or the
    time it is due (UTC)."""
    if row.deadline_at is None:
        return ""
    if row.lateness_s:
        return f"**late** {row.lateness_s:.0f} s"
    if row.at_risk:
        return f"**at risk** ({row.deadline_at:%H:%M:%S})"
    return f"{row.deadline_at:%H:%M:%S}"


def tasks_markdown(rows: Sequence[TaskRow]) -> str:
    """Recent tasks, newest first: id, status, phase, priority, robots, and
    deadline (late or at risk in bold). A task at risk or late is listed first."""
    if not rows:
        return "No tasks yet."
    flagged = [r for r in rows if r.at_risk or r.lateness_s]
    rest = [r for r in rows if not (r.at_risk or r.lateness_s)]
    return _table(
        ("task", "status", "phase", "prio", "robots", "due"),
        (
            (
                r.id if len(r.id) <= 12 else r.id[:12] + "…",
                r.status,
                r.phase or "",
                r.priority,
                ", ".join(r.robots or []) or "-",
                _due(r),
            )
            for r in flagged + rest
        ),
    )


def allocation_markdown(alloc: dict[str, Any], by_method: dict[str, int]) -> str:
    """The last allocation decision and how many batches each method won."""
    if not alloc:
        return "No allocation yet."
    level = {0: "direct", 1: "level 1 (urgent, CNP)", 2: "level 2 (batch)"}
    lines = [
        f"**Last**: {alloc.get('method', '?')}, "
        f"{level.get(alloc.get('level', -1), alloc.get('level'))}",
        f"**Compute**: {1000 * float(alloc.get('compute_s') or 0.0):.1f} ms "
        f"&nbsp; **Objective**: {alloc.get('objective', '')} "
        f"{float(alloc.get('objective_s') or 0.0):.1f} s",
        f"**Why**: {alloc.get('reason') or '-'}",
    ]
    if by_method:
        lines.append(
            "**Decisions seen**: "
            + ", ".join(f"{k} {v}" for k, v in sorted(by_method.items()))
        )
    return "\n\n".join(lines)


class FleetPanel:
    """The "Fleet" folder: the summary, and what the scene shows (labels, paths,
    colours by charge)."""

    def __init__(self, gui: viser.GuiApi, snap: Snapshot) -> None:
        with gui.add_folder("Fleet"):
            self.md_fleet = gui.add_markdown(fleet_markdown(snap))
            # a label is one message per move: on by default for small fleets only
            self.cb_labels = gui.add_checkbox(
                "Robot labels", len(snap.robots) <= LABELS_UP_TO
            )
            self.cb_paths = gui.add_checkbox("Planned paths", True)
            self.cb_charge = gui.add_checkbox("Colour by charge", False)

    @property
    def labels(self) -> bool:
        """Whether robots' labels are shown."""
        return bool(self.cb_labels.value)

    @property
    def paths(self) -> bool:
        """Whether planned paths are shown."""
        return bool(self.cb_paths.value)

    @property
    def by_charge(self) -> bool:
        """Whether robots are coloured by charge rather than by stage."""
        return bool(self.cb_charge.value)

    def draw(self, snap: Snapshot, role: str = "") -> None:
        """The summary of ``snap``, under a line on this instance's ``role``."""
        text = fleet_markdown(snap)
        self.md_fleet.content = f"{role}\n\n{text}" if role else text


class TaskTable:
    """The "Recent tasks" folder, read from the database: those at risk first."""

    def __init__(self, gui: viser.GuiApi, sessions: sessionmaker[Session]) -> None:
        self.sessions = sessions
        with gui.add_folder("Recent tasks"):
            self.md_tasks = gui.add_markdown("No tasks yet.")

    def draw(self) -> None:
        """The six newest tasks at risk, then the twelve newest."""
        with self.sessions() as s:
            risky = s.scalars(
                select(TaskRow)
                .where(TaskRow.at_risk.is_(True))
                .order_by(TaskRow.seq.desc())
                .limit(6)
            ).all()
            recent = s.scalars(
                select(TaskRow).order_by(TaskRow.seq.desc()).limit(12)
            ).all()
        shown = {r.id for r in risky}
        self.md_tasks.content = tasks_markdown(
            [*risky, *(r for r in recent if r.id not in shown)]
        )


class AllocationPanel:
    """The "Allocation" folder: the last decision, and the decisions seen by
    method (counted once each, however many frames show it)."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.by_method: collections.Counter[str] = collections.Counter()
        self._last: tuple[Any, ...] | None = None
        with gui.add_folder("Allocation", expand_by_default=False):
            self.md_alloc = gui.add_markdown("No allocation yet.")

    def draw(self, snap: Snapshot) -> None:
        """The last decision ``snap`` holds."""
        alloc = snap.allocation
        key = (alloc.get("method"), alloc.get("compute_s"), alloc.get("reason"))
        if alloc and key != self._last:
            self._last = key
            self.by_method[str(alloc.get("method"))] += 1
        self.md_alloc.content = allocation_markdown(alloc, dict(self.by_method))

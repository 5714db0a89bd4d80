"""The team plot: each team's inter-distance errors per edge and its heading error
over time (thesis Figs. 2.21 and 2.23), kept for the last 20 teams."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from app.runtime import Snapshot, TeamView

__all__ = ["TeamHistory", "TeamPlot"]


@dataclass
class TeamHistory:
    """Inter-distance errors per edge and the heading error of one team over time,
    for the live plot (thesis Figs. 2.21 and 2.23)."""

    edges: tuple[tuple[int, int], ...]
    limit: int = 3000
    time: collections.deque[float] = field(default_factory=collections.deque)
    errors: collections.deque[tuple[float, ...]] = field(
        default_factory=collections.deque
    )
    heading: collections.deque[float] = field(default_factory=collections.deque)
    stage: collections.deque[int] = field(default_factory=collections.deque)
    last_stage: str = ""

    def add(self, t: float, team: TeamView) -> None:
        """One sample, if the team reported errors for all its edges."""
        if len(team.errors) != len(self.edges) or (self.time and t <= self.time[-1]):
            return
        self.time.append(t)
        self.errors.append(team.errors)
        self.heading.append(team.heading_error or 0.0)
        self.stage.append(2 if team.stage == "S2" else 1)
        self.last_stage = team.stage
        if len(self.time) > self.limit:
            for d in (self.time, self.errors, self.heading, self.stage):
                d.popleft()

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(time, error per edge in mm..., heading error in mrad, stage)``."""
        t = np.fromiter(self.time, float, len(self.time))
        err = np.asarray(self.errors, dtype=float).reshape(len(t), len(self.edges))
        cols = [err[:, k] * 1000.0 for k in range(len(self.edges))]
        return (
            t,
            *cols,
            np.fromiter(self.heading, float, len(t)) * 1000.0,
            np.fromiter(self.stage, float, len(t)),
        )


class TeamPlot:
    """The "Team plot" folder: pick a team, see its errors."""

    def __init__(self, gui: viser.GuiApi, keep: int = 20) -> None:
        self.gui = gui
        self.keep = keep
        self.histories: dict[str, TeamHistory] = {}
        self.uplot: Any = None
        self.shown: tuple[str, int] | None = None
        with gui.add_folder("Team plot"):
            self.dd_team = gui.add_dropdown("Team", ["(none yet)"])
            self.md_team = gui.add_markdown(
                "Inter-distance error per edge (mm), "
                "heading error (mrad), stage (1 = S1, 2 = S2)."
            )
            self._plot_folder = gui.add_folder("plot", expand_by_default=True)

    def record(self, snap: Snapshot) -> None:
        """One sample per team of ``snap``; the oldest teams are forgotten."""
        for team in snap.teams:
            hist = self.histories.get(team.task)
            if hist is None:
                hist = self.histories[team.task] = TeamHistory(team.edges)
                while len(self.histories) > self.keep:
                    self.histories.pop(next(iter(self.histories)))
            hist.add(snap.time, team)

    def draw(self) -> None:
        """The chosen team's plot (the newest team unless one still listed was
        chosen), re-made only when the team or its edges change."""
        names = list(self.histories)[::-1]
        if names and tuple(self.dd_team.options) != tuple(names):
            current = self.dd_team.value
            self.dd_team.options = names
            # the newest team unless the operator picked one still listed
            self.dd_team.value = current if current in names else names[0]  # type: ignore[misc]
        tid = str(self.dd_team.value)
        hist = self.histories.get(tid)
        if hist is None or len(hist.time) < 2:
            return
        data = hist.arrays()
        key = (tid, len(hist.edges))
        title = f"{tid}: stage {hist.last_stage}"
        if self.uplot is None or self.shown != key:
            if self.uplot is not None:
                self.uplot.remove()
            palette = ["#e53935", "#1e88e5", "#43a047", "#fb8c00", "#8e24aa", "#00acc1"]
            series: list[Any] = [{"label": "t (s)"}]
            series += [
                {
                    "label": f"e{i}-{j} mm",
                    "stroke": palette[k % len(palette)],
                    "width": 1.5,
                }
                for k, (i, j) in enumerate(hist.edges)
            ]
            series += [
                {
                    "label": "heading mrad",
                    "stroke": "#212121",
                    "width": 1.5,
                    "scale": "h",
                },
                {"label": "stage", "stroke": "#9e9e9e", "width": 1, "scale": "s"},
            ]
            with self._plot_folder:
                self.uplot = self.gui.add_uplot(
                    data,
                    tuple(series),
                    title=title,
                    scales={
                        "x": {"time": False},
                        "y": {},
                        "h": {},
                        "s": {"range": (0, 3)},
                    },
                    axes=(
                        {},
                        {"label": "mm"},
                        {"scale": "h", "side": 1, "label": "mrad"},
                    ),
                    aspect=1.4,
                )
            self.shown = key
        else:
            self.uplot.data = data
            self.uplot.title = title

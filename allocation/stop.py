"""Stopping criteria for the search: small callables, combined with :class:`FirstOf`.

``MaxRuntime`` reads a monotonic performance counter to bound compute time; it is the
only clock in the library, and no result depends on the time of day.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from allocation.errors import InvalidInput

__all__ = [
    "FirstOf",
    "MaxIterations",
    "MaxRuntime",
    "NetGain",
    "NoImprovement",
    "OutOfReach",
    "SearchState",
    "StoppingCriterion",
]


@dataclass(frozen=True)
class SearchState:
    """What a criterion may look at after each iteration."""

    iteration: int
    elapsed_s: float
    best: float
    current: float
    since_improvement: int
    best_history: tuple[
        tuple[float, float], ...
    ] = ()  # (elapsed_s, best) at each new best
    best_iterations: tuple[tuple[int, float], ...] = ()  # (iteration, best) likewise


class StoppingCriterion(Protocol):
    """Returns True when the search should stop."""

    def __call__(self, state: SearchState) -> bool: ...


@dataclass(frozen=True)
class MaxIterations:
    """Stop after ``n`` iterations."""

    n: int

    def __post_init__(self) -> None:
        if self.n < 0:
            raise InvalidInput("MaxIterations.n: must be >= 0")

    def __call__(self, state: SearchState) -> bool:
        return state.iteration >= self.n


@dataclass(frozen=True)
class MaxRuntime:
    """Stop once ``seconds`` of compute time have been spent."""

    seconds: float

    def __post_init__(self) -> None:
        if not (self.seconds >= 0 and math.isfinite(self.seconds)):
            raise InvalidInput("MaxRuntime.seconds: must be finite and >= 0")

    def __call__(self, state: SearchState) -> bool:
        return state.elapsed_s >= self.seconds


@dataclass(frozen=True)
class NoImprovement:
    """Stop after ``n`` iterations without a new best."""

    n: int

    def __post_init__(self) -> None:
        if self.n < 1:
            raise InvalidInput("NoImprovement.n: must be >= 1")

    def __call__(self, state: SearchState) -> bool:
        return state.since_improvement >= self.n


@dataclass(frozen=True)
class NetGain:
    """Stop when searching on no longer pays (thesis Eq. 3.5-3.8).

    Over the last ``window_s`` of compute, the objective must improve by more than
    ``rate`` times the compute time spent; otherwise the next second of search is
    predicted to cost more than it saves.
    """

    window_s: float = 0.05
    rate: float = 1.0

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and self.rate >= 0):
            raise InvalidInput("NetGain: window_s must be > 0 and rate >= 0")

    def __call__(self, state: SearchState) -> bool:
        if state.elapsed_s < self.window_s:
            return False
        cutoff = state.elapsed_s - self.window_s
        before = next((b for t, b in reversed(state.best_history) if t <= cutoff), None)
        if before is None:
            return False
        return (before - state.best) <= self.rate * self.window_s


@dataclass(frozen=True)
class SmallGain:
    """Stop when the last ``window`` iterations improved the best by less than ``rel``
    of its value: the search has reached the point of diminishing returns."""

    window: int = 20
    rel: float = 1e-3

    def __post_init__(self) -> None:
        if self.window < 1 or not (0 <= self.rel < 1):
            raise InvalidInput("SmallGain: window must be >= 1 and rel in [0, 1)")

    def __call__(self, state: SearchState) -> bool:
        if state.iteration < self.window:
            return False
        cutoff = state.iteration - self.window
        before = next(
            (b for i, b in reversed(state.best_iterations) if i <= cutoff), None
        )
        if before is None:
            return False
        return (before - state.best) <= self.rel * abs(before)


@dataclass(frozen=True)
class OutOfReach:
    """Stop when, at the rate it gains now, the search would not improve on
    ``start`` by ``need`` within ``budget_s``: a plan must save that much to be
    used (a re-plan of queued work must beat keeping it), so searching on is waste.
    The rate is that of the later half of the stage where it is lower than the
    average (gains fall off as a search goes on).

    ``spent_s`` and the gain before it belong to an earlier stage of the same search
    (the probe), so the rate holds across both. It judges no rate before
    ``min_iterations``, and once ``need`` is reached it never stops the search; the
    other criteria do.
    """

    start: float
    need: float
    budget_s: float
    spent_s: float = 0.0
    min_iterations: int = 0

    def __post_init__(self) -> None:
        if not (self.need >= 0 and self.budget_s >= 0 and self.spent_s >= 0):
            raise InvalidInput("OutOfReach: need, budget_s and spent_s must be >= 0")
        if self.min_iterations < 0:
            raise InvalidInput("OutOfReach: min_iterations must be >= 0")

    def __call__(self, state: SearchState) -> bool:
        if state.iteration < self.min_iterations:
            return False
        gained = self.start - state.best
        if gained >= self.need:
            return False
        elapsed = self.spent_s + state.elapsed_s
        if elapsed <= 0:
            return False
        # the rate of the later half of this stage: gains fall off as it goes on
        rate = gained / elapsed
        half = state.elapsed_s / 2.0
        before = next((b for t, b in reversed(state.best_history) if t <= half), None)
        if before is not None and half > 0:
            rate = min(rate, (before - state.best) / half)
        return gained + rate * max(0.0, self.budget_s - elapsed) < self.need


@dataclass(frozen=True)
class FirstOf:
    """Stop as soon as any of ``criteria`` says so."""

    criteria: tuple[StoppingCriterion, ...]

    def __init__(self, *criteria: StoppingCriterion) -> None:
        object.__setattr__(self, "criteria", tuple(criteria))

    def __call__(self, state: SearchState) -> bool:
        return any(c(state) for c in self.criteria)

"""Travel times, as the allocator asks for them: the oracle protocol the caller's
map answers (the fleet's grid in the service), and straight lines for tests."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from allocation.errors import InvalidInput

__all__ = ["EuclideanOracle", "TravelTimeOracle", "pairwise_times"]


class TravelTimeOracle(Protocol):
    """Anything that answers travel times in seconds between two lists of points."""

    def times(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Shape ``(len(sources), len(targets))``; ``inf`` where unreachable."""
        ...


_BLOCK = 256  # pairs timed per matrix call where the oracle has no pairwise


def pairwise_times(
    oracle: TravelTimeOracle,
    sources: Sequence[Sequence[float]],
    targets: Sequence[Sequence[float]],
) -> np.ndarray:
    """The time from each source to its own target, shape ``(n,)``, in few oracle
    calls: the oracle's own ``pairwise`` where it has one, else the diagonals of
    blocks of ``times``."""
    if len(sources) != len(targets):
        raise InvalidInput("pairwise times: as many sources as targets")
    own = getattr(oracle, "pairwise", None)
    if own is not None:
        return np.asarray(own(sources, targets), dtype=float).reshape(-1)
    out = np.zeros(len(sources))
    for lo in range(0, len(sources), _BLOCK):
        s, t = sources[lo : lo + _BLOCK], targets[lo : lo + _BLOCK]
        out[lo : lo + len(s)] = np.diagonal(
            np.asarray(oracle.times(s, t), dtype=float).reshape(len(s), len(t))
        )
    return out


class EuclideanOracle:
    """Straight-line travel at ``speed`` m/s: for tests and maps without obstacles."""

    def __init__(self, speed: float = 1.0) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise InvalidInput("speed: must be a positive finite number")
        self.speed = float(speed)

    def times(
        self, sources: Sequence[Sequence[float]], targets: Sequence[Sequence[float]]
    ) -> np.ndarray:
        """Euclidean distance divided by the speed."""
        s = np.asarray(sources, dtype=float).reshape(-1, 2)
        t = np.asarray(targets, dtype=float).reshape(-1, 2)
        return (
            np.hypot(s[:, None, 0] - t[None, :, 0], s[:, None, 1] - t[None, :, 1])
            / self.speed
        )

"""The pricing loop of :meth:`allocation.ruin.Recreate._options`, compiled with numba
where it is installed.

Pricing a task's insertion takes, for each candidate start time, each robot's
cheapest slot it reaches by then: in numpy a (starts x slots) matrix, a quarter of a
million entries per task on a busy fleet's first batch. Here it is one loop that
keeps only the (starts x robots) minima. numba is optional: :mod:`allocation` stays
a numpy and scipy library, and without numba the numpy pass runs (it is also the
reference a test holds this to). :mod:`control.jit` does the same for the tick;
allocation/ may import none of our other packages, so this module compiles its one
kernel itself.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable

import numpy as np

__all__ = ["cheapest", "cheapest_team", "per_robot", "warm"]


def _per_robot(
    starts: np.ndarray,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
    best: np.ndarray,
    arg: np.ndarray,
) -> None:
    """For each start ``k`` and robot ``g`` (its slots ``bounds[g]`` up to the next
    group's), the least ``(starts[k] + base[j]) * coef[j]`` over its slots ``j``
    reached by then (``arrive[j] <= starts[k] + eps``; inf if none) into ``best``,
    and that slot into ``arg`` (the group's first slot if none), as numpy's
    ``minimum.reduceat`` and ``argmin`` give them, NaN included."""
    groups = bounds.shape[0]
    for k in range(starts.shape[0]):
        for g in range(groups):
            best[k, g], arg[k, g], _ = _group(
                starts[k], g, arrive, base, coef, bounds, eps
            )


def _group(
    s: float,
    g: int,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
) -> tuple[float, int, bool]:
    """Robot ``g``'s least price at start ``s``, its slot, and whether a price
    was NaN (then the price is that NaN and the slot the first NaN's)."""
    lo = bounds[g]
    hi = bounds[g + 1] if g + 1 < bounds.shape[0] else arrive.shape[0]
    low, at, nan = math.inf, lo, False
    for j in range(lo, hi):
        v = (s + base[j]) * coef[j] if arrive[j] <= s + eps else math.inf
        if math.isnan(v):
            if not nan:
                low, at, nan = v, j, True
        elif not nan and v < low:
            low, at = v, j
    return low, at, nan


def _cheapest(
    starts: np.ndarray,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
    best: np.ndarray,
    arg: np.ndarray,
) -> None:
    """For a one-robot task: per start ``k``, the cheapest robot's price and slot
    among :func:`_per_robot`'s minima (the first robot of the least price, a robot
    whose price is NaN never chosen; inf and its first slot where none is finite)."""
    for k in range(starts.shape[0]):
        top, top_at = math.inf, -1
        for g in range(bounds.shape[0]):
            low, at, nan = _group(starts[k], g, arrive, base, coef, bounds, eps)
            if not nan and (top_at < 0 or low < top):
                top, top_at = low, at
        best[k] = top
        arg[k] = top_at if top_at >= 0 else bounds[0]


def _team(prices: np.ndarray, size: int, out: np.ndarray) -> None:
    """Per row of ``prices`` ``(K, n)``, the ``size`` cheapest columns into ``out``
    ``(K, size)``, cheapest first, ties to the first column, NaN after every
    number: the first ``size`` of a stable argsort, in one pass per row."""
    n = prices.shape[1]
    vals = np.empty(size)
    for k in range(prices.shape[0]):
        found = 0
        for g in range(n):
            v = prices[k, g]
            # the slot v takes: after every kept one not above it (NaN: the end)
            at = found
            while at > 0 and (
                (math.isnan(vals[at - 1]) and not math.isnan(v)) or v < vals[at - 1]
            ):
                at -= 1
            if at >= size:
                continue
            last = min(found, size - 1)
            for b in range(last, at, -1):
                vals[b], out[k, b] = vals[b - 1], out[k, b - 1]
            vals[at], out[k, at] = v, g
            found = min(found + 1, size)


_PY_GROUP = _group  # the Python form, compiled in its place by _compile
_kernel: Callable[..., None] | None = None
_cheap: Callable[..., None] | None = None
_pick: Callable[..., None] | None = None
_loaded = False


def per_robot(
    starts: np.ndarray,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`_per_robot`'s minima ``(starts, robots)`` and their slots, compiled;
    None where numba is not (the caller's numpy pass runs)."""
    run = _compiled()
    if run is None:
        return None
    best = np.empty((len(starts), len(bounds)))
    arg = np.empty((len(starts), len(bounds)), dtype=np.int64)
    run(*_inputs(starts, arrive, base, coef, bounds, eps), best, arg)
    return best, arg


def cheapest(
    starts: np.ndarray,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`_cheapest`'s prices and slots ``(starts,)``, compiled; None where
    numba is not."""
    if _compiled() is None:
        return None
    assert _cheap is not None
    best = np.empty(len(starts))
    arg = np.empty(len(starts), dtype=np.int64)
    _cheap(*_inputs(starts, arrive, base, coef, bounds, eps), best, arg)
    return best, arg


def cheapest_team(prices: np.ndarray, size: int, reference: bool = False) -> np.ndarray:
    """The ``size`` cheapest robots of each row of ``prices`` ``(K, n)``, cheapest
    first, ties to the first robot (:func:`_team`, compiled; the numpy pass, a
    stable argsort, where numba is not or ``reference`` asks for it)."""
    if reference or _compiled() is None:
        return np.argsort(prices, axis=1, kind="stable")[:, :size]
    assert _pick is not None
    out = np.empty((prices.shape[0], size), dtype=np.int64)
    _pick(np.ascontiguousarray(prices, dtype=float), int(size), out)
    return out


def _inputs(
    starts: np.ndarray,
    arrive: np.ndarray,
    base: np.ndarray,
    coef: np.ndarray,
    bounds: np.ndarray,
    eps: float,
) -> tuple[np.ndarray | float, ...]:
    """The kernels' inputs in the types they were compiled for (another type
    would have numba compile again, inside a batch)."""
    return (
        *(np.ascontiguousarray(a, dtype=float) for a in (starts, arrive, base, coef)),
        np.ascontiguousarray(bounds, dtype=np.int64),
        float(eps),
    )


def warm() -> None:
    """Compile (or load) the pricing now (once per process)."""
    _compiled()


def _compiled() -> Callable[..., None] | None:
    global _kernel, _cheap, _pick, _loaded
    if not _loaded:
        _loaded = True
        got = _compile()
        _kernel, _cheap, _pick = got if got is not None else (None, None, None)
    return _kernel


def _compile() -> tuple[Callable[..., None], ...] | None:
    """Compiled once per machine into numba's cache (else once per process); None
    without numba, with ``DISPATCHER_NO_KERNEL`` set, or where numba fails (then a
    warning says so)."""
    if os.environ.get("DISPATCHER_NO_KERNEL"):
        return None
    try:
        import numba
    except ImportError:
        return None
    why: Exception | None = None
    one, ones, at = np.zeros(1), np.zeros((1, 1)), np.zeros(1, np.int64)
    for cache in (True, False):
        try:
            jit = numba.njit(cache=cache, nogil=True)
            globals()["_group"] = jit(_PY_GROUP)
            run, cheap, pick = jit(_per_robot), jit(_cheapest), jit(_team)
            run(one, one, one, one, at, 0.0, ones, ones.astype(np.int64))
            cheap(one, one, one, one, at, 0.0, one, at.copy())
            pick(ones, 1, ones.astype(np.int64))
            return run, cheap, pick
        except Exception as exc:  # numba could not: the numpy pass runs
            why = exc
    globals()["_group"] = _PY_GROUP
    warnings.warn(
        f"the compiled insertion pricing is off, the numpy pass runs: {why}",
        RuntimeWarning,
        stacklevel=3,
    )
    return None

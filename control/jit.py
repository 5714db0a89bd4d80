"""Compiling a module's kernels with numba where it can, and never failing for it.

numba is optional here (:mod:`control` stays a numpy, scipy and osqp library): where
it is missing, turned off (``DISPATCHER_NO_KERNEL``) or cannot compile, the caller
gets None and runs its Python reference.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["compile_kernels"]


def compile_kernels(
    namespace: dict[str, Any],
    callees: Sequence[str],
    entries: Sequence[str],
    trial: Callable[..., None],
    off: str,
) -> tuple[Callable[..., Any], ...] | None:
    """The compiled forms of the functions ``entries`` of a module (its
    ``globals()``), or None.

    ``callees``: the functions they call, callees first; each compiled form replaces
    the Python one in ``namespace``, so the next finds it by name. ``trial`` runs the
    compiled entries once on small inputs: numba compiles them then, or loads them
    from its cache (beside the source, else in the user's cache directory, else it
    compiles in each process). ``off``: what the warning says runs instead when
    numba cannot compile them.
    """
    if os.environ.get("DISPATCHER_NO_KERNEL"):
        return None
    try:
        import numba
    except ImportError:
        return None
    python = {name: namespace[name] for name in (*callees, *entries)}
    why: Exception | None = None
    for cache in (True, False):  # no writable cache directory: compile each process
        try:
            jit = numba.njit(cache=cache, nogil=True)
            for name in callees:
                namespace[name] = jit(python[name])
            compiled = tuple(jit(python[name]) for name in entries)
            trial(*compiled)
            return compiled
        except Exception as exc:  # numba could not: the caller's Python runs
            why = exc
    namespace.update(python)
    warnings.warn(f"{off}: {why}", RuntimeWarning, stacklevel=3)
    return None

"""The fleet drive (:func:`sim.drive.drive_commands`) compiled with numba: robot by
robot in one loop, where the numpy pass pays a fixed cost per array operation (0.3 ms
a tick at 50 robots, 0.8 ms at 200); and the lookahead point along a path
(:func:`sim.drive.lookahead_point`, 7 us a robot a tick in Python, 1 us compiled).
The Python passes stay the reference; tests hold the two to the same answers.
Without numba, :func:`kernel` and :func:`lookahead` are None and the references
run."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from control.jit import compile_kernels

__all__ = [
    "end_to_end",
    "kernel",
    "lookahead",
    "lookahead_many",
    "remaining",
    "remaining_many",
    "warm",
]

_BEHIND = 0.8 * math.pi  # sim.drive.BEHIND
_ROBOT = 2  # sim.drive.ROBOT
_BODY_REACH = 0.5  # sim.drive.BODY_REACH


def _closest(
    x0: float,
    x1: float,
    ax: np.ndarray,
    ay: np.ndarray,
    b: np.ndarray,
    m: int,
    out: np.ndarray,
) -> bool:
    """The velocity nearest ``(x0, x1)`` meeting rows ``ax v0 + ay v1 >= b`` (the
    first ``m``): as :func:`sim.drive.closest_velocities`, the wanted velocity if
    it is feasible, else the nearest feasible projection onto a violated row, else
    the nearest feasible projection or meeting point of two rows. False: none."""
    feasible = True
    for r in range(m):
        if ax[r] * x0 + ay[r] * x1 < b[r] - 1e-12:
            feasible = False
            break
    if feasible:
        out[0], out[1] = x0, x1
        return True
    # one violated row: its projection, if it meets every row
    best, bx, by = _projection(x0, x1, ax, ay, b, m, True)
    if best < math.inf:
        out[0], out[1] = bx, by
        return True
    # every projection, then every meeting point of two rows
    best, bx, by = _projection(x0, x1, ax, ay, b, m, False)
    for i in range(m):
        for j in range(i + 1, m):
            det = ax[i] * ay[j] - ay[i] * ax[j]
            if not abs(det) > 1e-12:
                continue
            px = (b[i] * ay[j] - b[j] * ay[i]) / det
            py = (ax[i] * b[j] - ax[j] * b[i]) / det
            if _meets(px, py, ax, ay, b, m):
                d = math.hypot(px - x0, py - x1)
                if d < best:
                    best, bx, by = d, px, py
    if best < math.inf:
        out[0], out[1] = bx, by
        return True
    return False


def _projection(
    x0: float,
    x1: float,
    ax: np.ndarray,
    ay: np.ndarray,
    b: np.ndarray,
    m: int,
    violated: bool,
) -> tuple[float, float, float]:
    """Of the projections of ``(x0, x1)`` onto each row (``violated``: only rows it
    violates) that meet every row, the nearest: its distance (inf: none) and point."""
    best = math.inf
    bx = by = 0.0
    for r in range(m):
        n2 = ax[r] * ax[r] + ay[r] * ay[r]
        if n2 <= 0.0:
            continue
        lhs = ax[r] * x0 + ay[r] * x1
        if violated and not lhs < b[r] - 1e-12:
            continue
        step = (b[r] - lhs) / n2
        px, py = x0 + step * ax[r], x1 + step * ay[r]
        if _meets(px, py, ax, ay, b, m):
            d = math.hypot(px - x0, py - x1)
            if d < best:
                best, bx, by = d, px, py
    return best, bx, by


def _meets(
    px: float, py: float, ax: np.ndarray, ay: np.ndarray, b: np.ndarray, m: int
) -> bool:
    """Whether ``(px, py)`` meets the first ``m`` rows (to 1e-9)."""
    for r in range(m):  # noqa: SIM110 - numba compiles no generator for all()
        if not ax[r] * px + ay[r] * py >= b[r] - 1e-9:
            return False
    return True


def _drive(
    poses: np.ndarray,
    targets: np.ndarray,
    final: np.ndarray,
    tab: np.ndarray,
    offset: float,
    half_base: float,
    limit: float,
    owner: np.ndarray,
    pts: np.ndarray,
    kind: np.ndarray,
    turning: np.ndarray,
    has_turning: bool,
) -> np.ndarray:
    """:func:`sim.drive.drive_commands` robot by robot; ``tab`` ``(n, 9)`` each
    robot's row of the parameter table."""
    n = poses.shape[0]
    out = np.zeros((n, 2))
    # each robot's points, in their order in the flat list
    counts = np.zeros(n + 1, np.int64)
    for q in range(owner.shape[0]):
        counts[owner[q] + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    mine = np.empty(owner.shape[0], np.int64)
    for q in range(owner.shape[0]):
        mine[fill[owner[q]]] = q
        fill[owner[q]] += 1
    width = 2 * int(counts.max()) + 4  # point rows, body rows, wheel rows
    ax = np.empty(width)
    ay = np.empty(width)
    b = np.empty(width)
    sol = np.empty(2)
    has = np.empty(n, np.bool_)
    for i in range(n):
        has[i] = not math.isnan(targets[i, 0])
    for i in range(n):
        cruise, turn, stop, avoid, keep = (
            tab[i, 0],
            tab[i, 1],
            tab[i, 2],
            tab[i, 3],
            tab[i, 4],
        )
        theta = poses[i, 2]
        c, s = math.cos(theta), math.sin(theta)
        p0 = poses[i, 0] + offset * c
        p1 = poses[i, 1] + offset * s
        d0 = d1 = 0.0
        if has[i]:
            d0, d1 = targets[i, 0] - p0, targets[i, 1] - p1
        dist = math.hypot(d0, d1)
        alpha = math.atan2(d1, d0) - theta
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        if has_turning and abs(alpha) > _BEHIND and turning[i] * alpha < 0:
            alpha = math.copysign(abs(alpha), turning[i])
        speed = min(cruise, stop * dist) if final[i] else cruise
        v = speed * max(0.0, math.cos(alpha))
        omega = turn * alpha
        w0 = v * c - offset * omega * s
        w1 = v * s + offset * omega * c
        if final[i] and dist < 0.3:
            g = min(1.0, stop)
            w0, w1 = d0 * g, d1 * g
        if not (has[i] and dist > 1e-6):
            w0 = w1 = 0.0
        lo, hi = start[i], start[i + 1]
        if has[i] and keep > 0:
            # traffic rule: pass robots ahead on their left (see drive_command)
            push = 0.0
            for q in range(lo, hi):
                e = mine[q]
                if kind[e] != _ROBOT:
                    continue
                r0, r1 = pts[e, 0] - p0, pts[e, 1] - p1
                ahead = r0 * c + r1 * s
                lateral = r0 * s - r1 * c
                rd = math.hypot(r0, r1)
                if ahead > 0 and abs(lateral) < 1.5 and rd < 3.0:
                    push = max(push, 1.0 - rd / 3.0)
            w0 += keep * push * s
            w1 += keep * push * -c
        m = 0
        for q in range(lo, hi):
            e = mine[q]
            g0, g1 = p0 - pts[e, 0], p1 - pts[e, 1]
            dd = math.hypot(g0, g1)
            scale = max(dd, 1e-9)
            ax[m], ay[m] = g0 / scale, g1 / scale
            b[m] = -avoid * (dd - tab[i, 5 + kind[e]])
            m += 1
        body = tab[i, 8]
        if body > 0:
            # the body's own rows (see sim.drive.body_rows)
            for q in range(lo, hi):
                e = mine[q]
                if kind[e] != _ROBOT:
                    continue
                g0, g1 = poses[i, 0] - pts[e, 0], poses[i, 1] - pts[e, 1]
                dd = math.hypot(g0, g1)
                proj = (g0 * c + g1 * s) / max(dd, 1e-9)
                if dd >= body + _BODY_REACH or abs(proj) < 1e-6:
                    continue
                ax[m], ay[m] = proj * c, proj * s
                b[m] = -avoid * (dd - body)
                m += 1
        k = m
        vr0, vr1 = c, s
        wr0, wr1 = -s / offset, c / offset
        for sign in (1.0, -1.0):
            e0, e1 = vr0 + sign * half_base * wr0, vr1 + sign * half_base * wr1
            ax[m], ay[m], b[m] = -e0, -e1, -limit
            ax[m + 1], ay[m + 1], b[m + 1] = e0, e1, -limit
            m += 2
        if not _closest(w0, w1, ax, ay, b, m, sol):
            # inside some margins already: ask only not to go deeper
            for r in range(k):
                b[r] = min(b[r], 0.0)
            if not _closest(w0, w1, ax, ay, b, m, sol):
                sol[0] = sol[1] = 0.0
        out[i, 0] = c * sol[0] + s * sol[1]
        out[i, 1] = (-s * sol[0] + c * sol[1]) / offset
    return out


def _lookahead(
    path: np.ndarray, px: float, py: float, segment: int, ahead: float
) -> tuple[float, float, int]:
    """:func:`sim.drive.lookahead_point` on a float path ``(n, 2)``, n >= 2: the
    point's coordinates and the segment reached, operation for operation."""
    n = path.shape[0]
    seg = min(segment, n - 2)
    while seg < n - 2:
        if math.hypot(px - path[seg + 1, 0], py - path[seg + 1, 1]) >= ahead:
            break
        seg += 1
    ax, ay = path[seg, 0], path[seg, 1]
    dx, dy = path[seg + 1, 0] - ax, path[seg + 1, 1] - ay
    length2 = dx * dx + dy * dy
    t = 0.0
    if length2 >= 1e-18:
        t = min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    remaining = ahead
    x, y = ax + t * dx, ay + t * dy
    k = seg
    while True:
        ex, ey = path[k + 1, 0], path[k + 1, 1]
        left = math.hypot(ex - x, ey - y)
        if left >= remaining or k + 1 == n - 1:
            if left < 1e-9:
                return ex, ey, seg
            f = min(1.0, remaining / left)
            return x + (ex - x) * f, y + (ey - y) * f, seg
        remaining -= left
        x, y = ex, ey
        k += 1


def _lookahead_many(
    buf: np.ndarray,
    starts: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    segs: np.ndarray,
    ahead: float,
    out: np.ndarray,
) -> None:
    """:func:`_lookahead` for many paths laid end to end in ``buf``, path ``i`` in
    rows ``starts[i]:starts[i + 1]``: each point into ``out[i]``, each segment
    reached into ``segs[i]`` (a one-point path: that point, segment 0)."""
    for i in range(px.shape[0]):
        a, b = starts[i], starts[i + 1]
        if b - a == 1:
            out[i, 0], out[i, 1], segs[i] = buf[a, 0], buf[a, 1], 0
            continue
        x, y, seg = _lookahead(buf[a:b], px[i], py[i], segs[i], ahead)
        out[i, 0], out[i, 1], segs[i] = x, y, seg


def _remaining(path: np.ndarray, seg: int, px: float, py: float) -> float:
    """:func:`sim.executor.routing.remaining`: the length of ``path`` from the
    point ``(px, py)`` on, past segment ``seg`` (to the end if none is left)."""
    n = path.shape[0]
    if seg + 1 >= n:
        return math.hypot(px - path[n - 1, 0], py - path[n - 1, 1])
    x, y = path[seg + 1, 0], path[seg + 1, 1]
    total = math.hypot(px - x, py - y)
    for k in range(seg + 2, n):
        qx, qy = path[k, 0], path[k, 1]
        total += math.hypot(qx - x, qy - y)
        x, y = qx, qy
    return total


def end_to_end(paths: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``paths`` laid end to end as the ``_many`` kernels take them: one float
    buffer ``(sum n_i, 2)`` and the row where each path starts (and the end)."""
    starts = np.zeros(len(paths) + 1, np.int64)
    np.cumsum([len(q) for q in paths], out=starts[1:])
    return np.concatenate(paths).astype(float, copy=False), starts


def _remaining_many(
    buf: np.ndarray,
    starts: np.ndarray,
    segs: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    out: np.ndarray,
) -> None:
    """:func:`_remaining` for many paths laid end to end in ``buf`` (path ``i`` in
    rows ``starts[i]:starts[i + 1]``), into ``out``."""
    for i in range(px.shape[0]):
        out[i] = _remaining(buf[starts[i] : starts[i + 1]], segs[i], px[i], py[i])


_kernel: Callable[..., np.ndarray] | None = None
_look: Callable[..., tuple[float, float, int]] | None = None
_rest: Callable[..., float] | None = None
_many: Callable[..., None] | None = None
_rest_many: Callable[..., None] | None = None
_loaded = False
# the Python functions the drive calls, callees first
_CALLEES = ("_meets", "_projection", "_closest", "_lookahead", "_remaining")


def kernel() -> Callable[..., np.ndarray] | None:
    """The compiled drive, or None without numba, with ``DISPATCHER_NO_KERNEL`` set,
    or where numba cannot compile it (then a warning says so): the numpy reference
    runs instead. Compiled on first use, once per machine: numba keeps it in its
    cache (beside the source, else in the user's cache directory, else not at all),
    and later processes load it in about 0.2 s."""
    global _kernel, _look, _rest, _many, _rest_many, _loaded
    if not _loaded:
        _loaded = True
        got = compile_kernels(
            globals(),
            _CALLEES,
            (
                "_drive",
                "_lookahead",
                "_remaining",
                "_lookahead_many",
                "_remaining_many",
            ),
            _trial,
            "the compiled fleet drive is off, the numpy drive runs",
        )
        _kernel, _look, _rest, _many, _rest_many = (
            got if got is not None else (None,) * 5
        )
    return _kernel


def lookahead() -> Callable[..., tuple[float, float, int]] | None:
    """The compiled :func:`_lookahead`, or None (as :func:`kernel`)."""
    kernel()
    return _look


def lookahead_many() -> Callable[..., None] | None:
    """The compiled :func:`_lookahead_many`, or None (as :func:`kernel`)."""
    kernel()
    return _many


def remaining() -> Callable[..., float] | None:
    """The compiled :func:`_remaining`, or None (as :func:`kernel`)."""
    kernel()
    return _rest


def remaining_many() -> Callable[..., None] | None:
    """The compiled :func:`_remaining_many`, or None (as :func:`kernel`)."""
    kernel()
    return _rest_many


def warm() -> None:
    """Compile (or load) the drive now, so a service's first tick does not wait for
    it (once per process)."""
    kernel()


def _trial(
    run: Callable[..., np.ndarray],
    look: Callable[..., tuple[float, float, int]],
    rest: Callable[..., float],
    many: Callable[..., None],
    rest_many: Callable[..., None],
) -> None:
    """One robot through the compiled drive, lookahead and path length: compiles
    them, or loads them from cache."""
    look(np.zeros((2, 2)), 0.0, 0.0, 0, 1.0)
    rest(np.zeros((2, 2)), 0, 0.0, 0.0)
    many(
        np.zeros((2, 2)),
        np.array([0, 2]),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1, np.int64),
        1.0,
        np.zeros((1, 2)),
    )
    rest_many(
        np.zeros((2, 2)),
        np.array([0, 2]),
        np.zeros(1, np.int64),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1),
    )
    one = np.zeros((1, 2))
    empty = np.zeros(0, np.int64)
    run(
        np.zeros((1, 3)),
        one,
        np.zeros(1, np.bool_),
        np.ones((1, 9)),
        0.1,
        0.2,
        1.0,
        empty,
        np.zeros((0, 2)),
        empty,
        np.zeros(1),
        False,
    )

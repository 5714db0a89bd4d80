"""A formed team's tick when no inequality binds, compiled with numba.

Most ticks of :class:`control.formation.FormationController` are solved in closed
form (see :mod:`control.hqp`): the formation level's least-squares optimum (Eq. 2.41)
and, in S2, navigation's (Eq. 2.47) in the null space of the formation rows, each
checked against every inequality of Eq. 2.48-2.53. In Python those few small matrix
products cost a fixed overhead per numpy call (about half a millisecond a tick for
four robots); here they are one loop nest. When a row would be violated the kernel
says so and the Python levels go to OSQP as before, so the Python controller stays
the reference and the answer of record for every tick that needs a QP.

numba is optional for :mod:`control` (it stays importable with numpy, scipy and
osqp alone): without it :func:`kernel` is None and the Python path runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from control.jit import compile_kernels

__all__ = ["PARAMS", "kernel", "state", "warm"]

# the scalars of the tick, in the order of its ``params`` array
PARAMS = (
    "offset",
    "formation_gain",
    "max_wheel_speed",
    "wheel_radius",
    "half_wheel_base",
    "member_safety",
    "member_gain",
    "member_reach",
    "obstacle_range",
    "obstacle_safety",
    "obstacle_gain",
    "separation_safety",
    "separation_gain",
    "regularization",
    "min_norm_weight",
    "rank_tol",
)


def _cholesky_solve(H: np.ndarray, rhs: np.ndarray, out: np.ndarray) -> bool:
    """``H out = rhs`` for a symmetric positive definite ``H`` (overwritten by its
    Cholesky factor); False where it is not positive definite (as LAPACK's dposv)."""
    n = H.shape[0]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= H[j, k] * H[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        H[j, j] = d
        for i in range(j + 1, n):
            t = H[i, j]
            for k in range(j):
                t -= H[i, k] * H[j, k]
            H[i, j] = t / d
    for i in range(n):  # L z = rhs
        t = rhs[i]
        for k in range(i):
            t -= H[i, k] * out[k]
        out[i] = t / H[i, i]
    for i in range(n - 1, -1, -1):  # L' out = z
        t = out[i]
        for k in range(i + 1, n):
            t -= H[k, i] * out[k]
        out[i] = t / H[i, i]
    return True


def _least_squares(
    A: np.ndarray, b: np.ndarray, weight: float, out: np.ndarray
) -> bool:
    """``min ||A out - b||^2 + weight ||out||^2`` by the normal equations."""
    rows, N = A.shape
    H = np.empty((N, N))
    rhs = np.zeros(N)
    for i in range(N):
        for j in range(i, N):
            s = 0.0
            for r in range(rows):
                s += A[r, i] * A[r, j]
            H[i, j] = s
            H[j, i] = s
        H[i, i] += weight
        for r in range(rows):
            rhs[i] += A[r, i] * b[r]
    return _cholesky_solve(H, rhs, out)


def _residual(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> float:
    """``||A x - b||``."""
    total = 0.0
    for r in range(A.shape[0]):
        s = -b[r]
        for c in range(A.shape[1]):
            s += A[r, c] * x[c]
        total += s * s
    return math.sqrt(total)


def _feasible(
    x: np.ndarray,
    points: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    Jx: np.ndarray,
    params: np.ndarray,
    pool: np.ndarray,
    others: np.ndarray,
    velocities: np.ndarray,
) -> bool:
    """``x`` meets every inequality the Python controller would build at this state:
    wheel limits (Eq. 2.52-2.53), member separation, the shared obstacle points
    (Eq. 2.49-2.51) and the robots outside the team (moving obstacles)."""
    n = points.shape[0]
    offset, top, radius, half = params[0], params[2], params[3], params[4]
    for i in range(n):  # kron(I, G) u <= max_wheel: each wheel, either way
        v, w = x[2 * i], x[2 * i + 1]
        if not (
            (v - half * w) / radius <= top
            and (v + half * w) / radius <= top
            and (-v + half * w) / radius <= top
            and (-v - half * w) / radius <= top
        ):
            return False
    m_safety, m_gain, m_reach = params[5], params[6], params[7]
    for i in range(n):  # -n_ij' (Jx_i u - Jx_j u) <= gain (d_ij - safety)
        for j in range(i + 1, n):
            dx = points[i, 0] - points[j, 0]
            dy = points[i, 1] - points[j, 1]
            dist = math.hypot(dx, dy)
            if not dist < m_reach:
                continue
            inv = 1.0 / max(dist, 1e-9)
            ux, uy = dx * inv, dy * inv
            lhs = 0.0
            for c in range(2 * n):
                lhs -= (
                    ux * (Jx[2 * i, c] - Jx[2 * j, c])
                    + uy * (Jx[2 * i + 1, c] - Jx[2 * j + 1, c])
                ) * x[c]
            if not lhs <= m_gain * (dist - m_safety):
                return False
    reach = params[8]
    for kind in range(2):  # 0: obstacle points, 1: robots outside the team
        pts = pool if kind == 0 else others
        safety = params[9] if kind == 0 else params[11]
        gain = params[10] if kind == 0 else params[12]
        for i in range(n):
            c, s = cos[i], sin[i]
            v, w = x[2 * i], x[2 * i + 1]
            for k in range(pts.shape[0]):
                dx = points[i, 0] - pts[k, 0]
                dy = points[i, 1] - pts[k, 1]
                dist = math.hypot(dx, dy)
                if not dist < reach:
                    continue
                inv = 1.0 / max(dist, 1e-9)
                ux, uy = dx * inv, dy * inv
                lhs = -(ux * c + uy * s) * v + offset * (ux * s - uy * c) * w
                d = gain * (dist - safety)
                if kind == 1:
                    d -= ux * velocities[k, 0] + uy * velocities[k, 1]
                if not lhs <= d:
                    return False
    return True


def _tick(
    points: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    Jx: np.ndarray,
    edge_i: np.ndarray,
    edge_j: np.ndarray,
    target: np.ndarray,
    params: np.ndarray,
    pool: np.ndarray,
    others: np.ndarray,
    velocities: np.ndarray,
    navigation: bool,
    weights: np.ndarray,
    nav_b: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    info: np.ndarray,
) -> bool:
    """The formation level, then in S2 (``navigation``) the navigation level, each
    in closed form; True with the command in ``x`` if neither violates a row.

    ``params``: :data:`PARAMS`, in that order; ``weights``: the heading point's
    ``c`` of :class:`control.tasks.NavigationTask`; ``nav_b`` its wanted rate.
    ``u`` gets the commands ``(n, 2)`` saturated as :func:`control.kinematics.
    saturate` does, ``info`` each level's residual and the rank frozen before
    navigation.
    """
    n = points.shape[0]
    N = 2 * n
    E = edge_i.shape[0]
    # formation rows J_f J_x (Eq. 2.41): -unit at robot i, +unit at robot j
    A1 = np.empty((E, N))
    b1 = np.empty(E)
    for r in range(E):
        i, j = edge_i[r], edge_j[r]
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        d = math.hypot(dx, dy)
        inv = 1.0 / max(d, 1e-12)
        ux, uy = dx * inv, dy * inv
        for c in range(N):
            A1[r, c] = (
                -ux * Jx[2 * i, c]
                - uy * Jx[2 * i + 1, c]
                + ux * Jx[2 * j, c]
                + uy * Jx[2 * j + 1, c]
            )
        b1[r] = -params[1] * (d - target[r])
    w1 = params[13] if navigation else params[14]
    if not _least_squares(A1, b1, w1, x):
        return False
    if not _feasible(x, points, cos, sin, Jx, params, pool, others, velocities):
        return False
    info[0] = _residual(A1, b1, x)
    if not navigation:
        _saturate(x, params, u)
        return True
    # navigation rows J_n J_x (Eq. 2.45): the centroid, then the heading point
    A2 = np.zeros((3, N))
    X = Y = 0.0
    for i in range(n):
        X += weights[i] * points[i, 0]
        Y += weights[i] * points[i, 1]
    q = X * X + Y * Y
    for i in range(n):
        for c in range(N):
            A2[0, c] += Jx[2 * i, c] / n
            A2[1, c] += Jx[2 * i + 1, c] / n
            A2[2, c] += (-Y / q) * weights[i] * Jx[2 * i, c] + (X / q) * weights[
                i
            ] * Jx[2 * i + 1, c]
    _, s, vt = np.linalg.svd(A1, full_matrices=True)
    rank = 0
    scale = params[15] * max(1.0, s[0]) if s.shape[0] else 0.0
    for k in range(s.shape[0]):
        if s[k] > scale:
            rank += 1
    info[2] = rank
    if rank >= N:  # nothing left to navigate with: the level is skipped
        info[1] = _residual(A2, nav_b, x)
        _saturate(x, params, u)
        return True
    Z = np.ascontiguousarray(vt[rank:])
    F = Z.shape[0]
    # over x + Z' y: (B'B + w I) y = B'(b - A x) - w Z x, B = A Z'
    B = np.zeros((3, F))
    for r in range(3):
        for f in range(F):
            t = 0.0
            for c in range(N):
                t += A2[r, c] * Z[f, c]
            B[r, f] = t
    c2 = np.empty(3)
    for r in range(3):
        t = nav_b[r]
        for c in range(N):
            t -= A2[r, c] * x[c]
        c2[r] = t
    w2 = params[14]
    H = np.empty((F, F))
    rhs = np.empty(F)
    for f in range(F):
        for g in range(f, F):
            t = 0.0
            for r in range(3):
                t += B[r, f] * B[r, g]
            H[f, g] = t
            H[g, f] = t
        H[f, f] += w2
        t = 0.0
        for r in range(3):
            t += B[r, f] * c2[r]
        zx = 0.0
        for c in range(N):
            zx += Z[f, c] * x[c]
        rhs[f] = t - w2 * zx
    y = np.empty(F)
    if not _cholesky_solve(H, rhs, y):
        return False
    out = x.copy()
    for c in range(N):
        t = 0.0
        for f in range(F):
            t += Z[f, c] * y[f]
        out[c] += t
    if not _feasible(out, points, cos, sin, Jx, params, pool, others, velocities):
        return False
    x[:] = out
    info[1] = _residual(A2, nav_b, x)
    _saturate(x, params, u)
    return True


def _saturate(x: np.ndarray, params: np.ndarray, u: np.ndarray) -> None:
    """Each robot's ``[v, omega]`` of ``x`` into ``u``, scaled down so neither
    wheel exceeds its limit (the faster turns at ``(|v| + b/2 |omega|) / r``)."""
    top, radius, half = params[2], params[3], params[4]
    for i in range(u.shape[0]):
        v, w = x[2 * i], x[2 * i + 1]
        peak = (abs(v) + half * abs(w)) / radius
        scale = top / peak if peak > top else 1.0
        u[i, 0] = v * scale
        u[i, 1] = w * scale


def _state(
    poses: np.ndarray,
    turn: np.ndarray,
    offset: float,
    edge_i: np.ndarray,
    edge_j: np.ndarray,
    distances: np.ndarray,
    weights: np.ndarray,
    alpha: float,
    points: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    Jx: np.ndarray,
    errors: np.ndarray,
    pose: np.ndarray,
) -> None:
    """What a tick derives from the poses, into the arrays given: the control
    points (Eq. 2.3), each heading's cos and sin, ``J_x`` (Eq. 2.5) at the mid-step
    heading of ``turn`` (none when ``turn`` is empty), as
    :class:`control.tasks.TeamState`; the inter-distance errors of
    :meth:`control.tasks.FormationTask.errors` and the pose of
    :meth:`control.tasks.NavigationTask.pose`."""
    n = poses.shape[0]
    Jx[:, :] = 0.0
    X = Y = sx = sy = 0.0
    for i in range(n):
        th = poses[i, 2]
        c, s = math.cos(th), math.sin(th)
        cos[i], sin[i] = c, s
        px, py = poses[i, 0] + offset * c, poses[i, 1] + offset * s
        points[i, 0], points[i, 1] = px, py
        if turn.shape[0] == n:
            half = 0.5 * turn[i]
            k = 1.0 if abs(half) < 1e-8 else math.sin(half) / half
            c, s = math.cos(th + half) * k, math.sin(th + half) * k
        Jx[2 * i, 2 * i] = c
        Jx[2 * i, 2 * i + 1] = -offset * s
        Jx[2 * i + 1, 2 * i] = s
        Jx[2 * i + 1, 2 * i + 1] = offset * c
        X += weights[i] * px
        Y += weights[i] * py
        sx += px
        sy += py
    for r in range(edge_i.shape[0]):
        i, j = edge_i[r], edge_j[r]
        d = math.hypot(points[j, 0] - points[i, 0], points[j, 1] - points[i, 1])
        errors[r] = abs(d - distances[r])
    a = math.atan2(Y, X) - alpha
    pose[0], pose[1], pose[2] = sx / n, sy / n, math.atan2(math.sin(a), math.cos(a))


_kernel: Callable[..., bool] | None = None
_state_kernel: Callable[..., None] | None = None
_loaded = False
# the Python functions the entries call, callees first
_CALLEES = ("_cholesky_solve", "_least_squares", "_residual", "_feasible", "_saturate")


def kernel() -> Callable[..., bool] | None:
    """The compiled tick, or None without numba, with ``DISPATCHER_NO_KERNEL`` set,
    or where numba cannot compile it (then a warning says so): the Python levels
    run instead. Compiled on first use and cached as :mod:`sim.drive_kernel` is."""
    _load()
    return _kernel


def state() -> Callable[..., None] | None:
    """The compiled :func:`_state`, where :func:`kernel` is (else None)."""
    _load()
    return _state_kernel


def _load() -> None:
    global _kernel, _state_kernel, _loaded
    if not _loaded:
        _loaded = True
        got = compile_kernels(
            globals(),
            _CALLEES,
            ("_tick", "_state"),
            _trial,
            "the compiled team tick is off, the Python levels run",
        )
        _kernel, _state_kernel = got if got is not None else (None, None)


def warm() -> None:
    """Compile (or load) the tick now, so a team's first tick does not wait for
    it (once per process)."""
    kernel()


def _trial(run: Callable[..., bool], derive: Callable[..., None]) -> None:
    """A two-robot team through the compiled tick and state: compiles them, or
    loads them."""
    none = np.zeros((0, 2))
    edge = np.array([0], np.int64), np.array([1], np.int64)
    derive(
        np.zeros((2, 3)),
        np.zeros(0),
        0.2,
        *edge,
        np.ones(1),
        np.array([-0.5, 0.5]),
        0.0,
        np.zeros((2, 2)),
        np.zeros(2),
        np.zeros(2),
        np.zeros((4, 4)),
        np.zeros(1),
        np.zeros(3),
    )
    run(
        np.array([[0.0, 0.0], [1.0, 0.0]]),
        np.ones(2),
        np.zeros(2),
        np.eye(4),
        *edge,
        np.ones(1),
        np.ones(len(PARAMS)),
        none,
        none,
        none,
        True,
        np.array([-0.5, 0.5]),
        np.zeros(3),
        np.zeros(4),
        np.zeros((2, 2)),
        np.zeros(3),
    )

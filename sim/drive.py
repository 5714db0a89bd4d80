"""Driving one robot: follow waypoints, keep clear of obstacles and other robots, stay
within wheel limits.

The robot's control point ``p`` (offset ahead of the axle, thesis Eq. 2.3) moves as
``pdot = B(theta) u``, which is invertible, so the command is chosen in ``pdot`` space:
the velocity closest to the wanted one subject to half-planes, one per obstacle point
or robot (``n^T pdot >= -gain (d - d_s)``, the inequality tasks of Eq. 2.48-2.51 for one
robot) and four for the wheel limits (Eq. 2.53). A QP in two unknowns has its optimum on
at most two active constraints, so it is solved exactly by trying them all.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from control import DiffDrive
from sim import drive_kernel

__all__ = [
    "BODY_REACH",
    "OBSTACLE",
    "RACK",
    "ROBOT",
    "DriveParams",
    "body_rows",
    "closest_velocities",
    "closest_velocity",
    "drive_command",
    "drive_commands",
    "lookahead_point",
    "lookahead_points",
]


@dataclass(frozen=True)
class DriveParams:
    """Cruise speed (m/s), gains, lookahead (m) and safety distances (m) measured from
    the control point: to obstacle and rack surfaces, and to other robots' centres;
    ``body_safety`` from the robot's own centre to theirs."""

    cruise_speed: float = 0.8
    turn_gain: float = 2.0
    stop_gain: float = 1.0
    lookahead_m: float = 0.8
    obstacle_safety: float = 0.9
    rack_safety: float = 0.8
    robot_safety: float = 1.45
    avoid_gain: float = 1.0
    keep_right: float = 0.3
    # body centre to body centre (0: off): the control point keeps robot_safety,
    # but a robot backing or swinging round a turn moves its body, not the point
    body_safety: float = 0.0


def closest_velocity(
    wanted: np.ndarray, normals: np.ndarray, bounds: np.ndarray
) -> np.ndarray | None:
    """``argmin |x - wanted|`` over ``normals @ x >= bounds`` in 2-D, or None if empty.

    The optimum is ``wanted`` itself, its projection on one constraint's line, or the
    meeting point of two lines; every candidate is tried and the best feasible kept.
    """
    x0 = np.asarray(wanted, dtype=float)
    a = np.asarray(normals, dtype=float).reshape(-1, 2)
    b = np.asarray(bounds, dtype=float).ravel()
    if not len(a) or (a @ x0 >= b - 1e-12).all():
        return x0
    norm2 = np.einsum("ij,ij->i", a, a)
    cands = [x0 + ((b - a @ x0) / norm2)[:, None] * a]
    i, j = np.triu_indices(len(a), 1)
    det = a[i, 0] * a[j, 1] - a[i, 1] * a[j, 0]
    ok = np.abs(det) > 1e-12
    if ok.any():
        i, j, det = i[ok], j[ok], det[ok]
        x = (b[i] * a[j, 1] - b[j] * a[i, 1]) / det
        y = (a[i, 0] * b[j] - a[j, 0] * b[i]) / det
        cands.append(np.column_stack([x, y]))
    c = np.vstack(cands)
    feasible = (c @ a.T >= b[None, :] - 1e-9).all(axis=1)
    if not feasible.any():
        return None
    c = c[feasible]
    return c[np.argmin(np.hypot(c[:, 0] - x0[0], c[:, 1] - x0[1]))]


def _wheel_rows(theta: float, model: DiffDrive) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes on ``pdot`` equivalent to ``|v +- omega b/2| <= r w_max``."""
    c, s = math.cos(theta), math.sin(theta)
    # v = [c, s] . pdot, omega = [-s, c] . pdot / l
    v_row = np.array([c, s])
    w_row = np.array([-s, c]) / model.offset
    half = model.wheel_base / 2
    limit = model.wheel_radius * model.max_wheel_speed
    rows: list[np.ndarray] = []
    for sign in (1.0, -1.0):
        wheel = v_row + sign * half * w_row
        rows.extend((-wheel, wheel))
    return np.array(rows), np.full(4, -limit)


BEHIND = 0.8 * math.pi  # a target this far off the heading is turned to as before


_F64 = np.dtype(np.float64)
_look: Callable[..., tuple[float, float, int]] | None = None


def _compiled_lookahead() -> Callable[..., tuple[float, float, int]] | None:
    """The compiled lookahead, looked up once (None: the Python pass runs)."""
    global _look
    _look = drive_kernel.lookahead()
    return _look


def lookahead_points(
    paths: Sequence[np.ndarray],
    points: np.ndarray,
    segments: Sequence[int],
    lookahead: float,
) -> tuple[np.ndarray, list[int]]:
    """:func:`lookahead_point` for many paths at once, ``(len(paths), 2)`` and the
    segments reached: one compiled pass where numba is (the fleet's robots each
    tick), else path by path."""
    many = drive_kernel.lookahead_many()
    if many is None or not paths:
        got = [
            lookahead_point(q, pt, s, lookahead)
            for q, pt, s in zip(paths, points, segments, strict=True)
        ]
        out = np.array([g[0] for g in got], dtype=float).reshape(-1, 2)
        return out, [g[1] for g in got]
    buf, starts = drive_kernel.end_to_end(paths)
    segs = np.array(segments, dtype=np.int64)
    out = np.empty((len(paths), 2))
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    many(
        buf,
        starts,
        np.ascontiguousarray(pts[:, 0]),
        np.ascontiguousarray(pts[:, 1]),
        segs,
        float(lookahead),
        out,
    )
    return out, segs.tolist()


def lookahead_point(
    path: np.ndarray,
    point: np.ndarray,
    segment: int,
    lookahead: float,
    reference: bool = False,
) -> tuple[np.ndarray, int]:
    """The point ``lookahead`` metres on along ``path`` past the projection of
    ``point`` on segment ``segment``; also the segment reached (it never goes back).

    Compiled where numba is (:func:`sim.drive_kernel.lookahead`) for a float path;
    ``reference``: the plain-float Python pass, which runs for every robot every
    tick on a few points where numba is not.
    """
    n = len(path)
    if n == 1:
        return path[0], 0
    look = None if reference else _look or _compiled_lookahead()
    if look is not None and path.dtype is _F64 and path.flags.c_contiguous:
        px, py = point.tolist() if type(point) is np.ndarray else point
        x, y, seg = look(path, float(px), float(py), int(segment), lookahead)
        return np.array([x, y]), seg
    seg = min(segment, n - 2)
    px, py = float(point[0]), float(point[1])
    # the part of the path it can reach: from the segment on, lookahead-bounded
    # only as far as the waypoints are dense, so take it in growing windows
    pts: list[list[float]] = path[seg : seg + 16].tolist()
    base = seg

    def at(k: int) -> list[float]:
        nonlocal pts
        while k - base >= len(pts) and base + len(pts) < n:
            pts = path[base : base + 2 * len(pts)].tolist()
        return pts[k - base]

    # move on while the next waypoint is nearer than the lookahead
    while seg < n - 2:
        q = at(seg + 1)
        if math.hypot(px - q[0], py - q[1]) >= lookahead:
            break
        seg += 1
    ax, ay = at(seg)
    bx, by = at(seg + 1)
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = 0.0
    if length2 >= 1e-18:
        t = min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    remaining = lookahead
    x, y = ax + t * dx, ay + t * dy
    k = seg
    while True:
        ex, ey = at(k + 1)
        left = math.hypot(ex - x, ey - y)
        if left >= remaining or k + 1 == n - 1:
            if left < 1e-9:
                return np.array([ex, ey]), seg
            f = min(1.0, remaining / left)
            return np.array([x + (ex - x) * f, y + (ey - y) * f]), seg
        remaining -= left
        x, y = ex, ey
        k += 1


BODY_REACH = 0.5  # m past body_safety: nearer robots get a body row


def body_rows(
    body: np.ndarray,
    c: np.ndarray | float,
    s: np.ndarray | float,
    others: np.ndarray,
    safety: np.ndarray | float,
    gain: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``n . pdot >= bound`` keeping each body ``body`` ``(m, 2)`` (heading
    ``(c, s)``) ``safety`` from the robot centre ``others`` ``(m, 2)`` beside it,
    pair by pair (scalars serve every pair): the body moves at ``v h`` with
    ``v = h . pdot``, so the row's normal is ``(u . h) h`` for ``u`` the unit vector
    from the other robot. Only pairs within reach, and not abeam (no such motion),
    get a row: ``(normals, bounds, which pairs)``."""
    diff = body - others
    dist = np.hypot(diff[:, 0], diff[:, 1])
    proj = (diff[:, 0] * c + diff[:, 1] * s) / np.maximum(dist, 1e-9)
    keep = (dist < safety + BODY_REACH) & (np.abs(proj) >= 1e-6)
    normals = np.column_stack([proj * c, proj * s])[keep]
    bounds = (-gain * (dist - safety)) * np.ones_like(dist)
    return normals, bounds[keep], keep


def drive_command(
    pose: np.ndarray,
    target: np.ndarray | None,
    final: bool,
    model: DiffDrive,
    params: DriveParams,
    obstacles: np.ndarray,
    racks: np.ndarray,
    robots: np.ndarray,
    turning: float = 0.0,
) -> np.ndarray:
    """``[v, omega]`` for one robot heading for ``target`` (None: hold still).

    ``final``: the target is the goal, so slow down onto it. ``obstacles`` and
    ``racks`` are surface points ``(k, 2)`` near the robot, ``robots`` the centres of
    robots near it. Constraints it is already inside of ask it only not to go deeper,
    so a command always exists (at worst standing still). ``turning``: the last
    command's turn rate; a target nearly behind is turned to the same way (else the
    turn flips each tick as the bearing crosses the back, and the robot stands).
    """
    x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(theta), math.sin(theta)
    p = np.array([x + model.offset * c, y + model.offset * s])
    wanted = np.zeros(2)
    if target is not None:
        d = np.asarray(target, dtype=float) - p
        dist = float(np.hypot(*d))
        if dist > 1e-6:
            alpha = math.atan2(d[1], d[0]) - theta
            alpha = math.atan2(math.sin(alpha), math.cos(alpha))
            if abs(alpha) > BEHIND and turning * alpha < 0:
                alpha = math.copysign(abs(alpha), turning)
            speed = params.cruise_speed
            if final:
                speed = min(speed, params.stop_gain * dist)
            v = speed * max(0.0, math.cos(alpha))
            omega = params.turn_gain * alpha
            if final and dist < 0.3:
                # close in as a point: the offset point can move sideways
                wanted = d * min(1.0, params.stop_gain)
            else:
                wanted = np.array(
                    [v * c - model.offset * omega * s, v * s + model.offset * omega * c]
                )
    others = np.asarray(robots, dtype=float).reshape(-1, 2)
    if target is not None and params.keep_right > 0 and len(others):
        # traffic rule: pass robots ahead on their left, so two meeting head-on
        # both swerve right instead of mirroring each other into a standstill
        rel = others - p
        ahead = rel[:, 0] * c + rel[:, 1] * s
        lateral = rel[:, 0] * s - rel[:, 1] * c
        dist = np.hypot(rel[:, 0], rel[:, 1])
        near = (ahead > 0) & (np.abs(lateral) < 1.5) & (dist < 3.0)
        if near.any():
            push = params.keep_right * float((1.0 - dist[near] / 3.0).max())
            wanted = wanted + push * np.array([s, -c])
    normals, bounds = [], []
    for pts, safety in (
        (obstacles, params.obstacle_safety),
        (racks, params.rack_safety),
        (robots, params.robot_safety),
    ):
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        if not len(pts):
            continue
        diff = p - pts
        dist = np.hypot(diff[:, 0], diff[:, 1])
        n = diff / np.maximum(dist, 1e-9)[:, None]
        normals.append(n)
        bounds.append(-params.avoid_gain * (dist - safety))
    if params.body_safety > 0 and len(others):
        bn, bb, _ = body_rows(
            np.array([[x, y]]), c, s, others, params.body_safety, params.avoid_gain
        )
        normals.append(bn)
        bounds.append(bb)
    wa, wb = _wheel_rows(theta, model)
    a = np.vstack([*normals, wa]) if normals else wa
    b = np.concatenate([*bounds, wb]) if bounds else wb
    pdot = closest_velocity(wanted, a, b)
    if pdot is None:
        # inside some margins already: ask only not to go deeper
        k = len(b) - 4
        relaxed = b.copy()
        relaxed[:k] = np.minimum(relaxed[:k], 0.0)
        pdot = closest_velocity(wanted, a, relaxed)
        if pdot is None:
            pdot = np.zeros(2)
    v = c * pdot[0] + s * pdot[1]
    omega = (-s * pdot[0] + c * pdot[1]) / model.offset
    return np.array([v, omega])


# -- the fleet at once --------------------------------------------------------------

OBSTACLE, RACK, ROBOT = 0, 1, 2  # what a constraint point is, for its safety distance


def closest_velocities(
    wanted: np.ndarray, normals: np.ndarray, bounds: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`closest_velocity` for many robots at once: ``wanted`` ``(n, 2)``, rows
    ``normals`` ``(n, k, 2)`` and ``bounds`` ``(n, k)`` where ``valid``; returns the
    velocities ``(n, 2)`` and which problems were feasible ``(n,)``.

    Most robots want a velocity that is already feasible; of the rest, most end on
    one violated constraint, whose projection is then optimal (the problem with that
    constraint alone relaxes this one). Only robots left over try every pair.
    """
    x0 = np.asarray(wanted, dtype=float)
    out = x0.copy()
    ok = np.ones(len(x0), dtype=bool)
    ax0 = np.einsum("nkj,nj->nk", normals, x0)
    infeasible = ((ax0 < bounds - 1e-12) & valid).any(axis=1)
    rows = np.flatnonzero(infeasible)
    if not len(rows):
        return out, ok
    a, b, v, x = normals[rows], bounds[rows], valid[rows], x0[rows]
    norm2 = np.einsum("mkj,mkj->mk", a, a)
    usable = v & (norm2 > 0)
    step = (b - ax0[rows]) / np.where(usable, norm2, 1.0)
    proj = x[:, None, :] + step[..., None] * a
    feas = _feasible(proj, a, b, v) & usable
    violated = feas & (ax0[rows] < b - 1e-12)
    best, got = _nearest(proj, x, violated)
    out[rows[got]] = best[got]
    rest = np.flatnonzero(~got)
    if not len(rest):
        return out, ok
    # two constraints active: every projection and every meeting point, as one does
    a, b, v, x = a[rest], b[rest], v[rest], x[rest]
    i, j = np.triu_indices(a.shape[1], 1)
    det = a[:, i, 0] * a[:, j, 1] - a[:, i, 1] * a[:, j, 0]
    pair = v[:, i] & v[:, j] & (np.abs(det) > 1e-12)
    safe = np.where(pair, det, 1.0)
    px = (b[:, i] * a[:, j, 1] - b[:, j] * a[:, i, 1]) / safe
    py = (a[:, i, 0] * b[:, j] - a[:, j, 0] * b[:, i]) / safe
    meet = np.stack([px, py], axis=-1)
    cands = np.concatenate([proj[rest], meet], axis=1)
    allowed = np.concatenate([usable[rest], pair], axis=1)
    feas = _feasible(cands, a, b, v) & allowed
    best, got = _nearest(cands, x, feas)
    out[rows[rest[got]]] = best[got]
    ok[rows[rest[~got]]] = False
    return out, ok


def _feasible(c: np.ndarray, a: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Which candidates ``(m, c, 2)`` meet every valid row ``(m, k)`` (to 1e-9)."""
    lhs = np.einsum("mcj,mkj->mck", c, a)
    return ((lhs >= b[:, None, :] - 1e-9) | ~v[:, None, :]).all(axis=2)


def _nearest(
    c: np.ndarray, x: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per problem, the candidate in ``mask`` nearest ``x``, and whether there was
    one."""
    d = np.hypot(c[..., 0] - x[:, None, 0], c[..., 1] - x[:, None, 1])
    d = np.where(mask, d, np.inf)
    k = np.argmin(d, axis=1)
    return c[np.arange(len(c)), k], np.isfinite(d[np.arange(len(c)), k])


def _param_table(params: list[DriveParams]) -> np.ndarray:
    """One row per parameter set, in the columns :func:`drive_commands` reads."""
    return np.array(
        [
            [
                p.cruise_speed,
                p.turn_gain,
                p.stop_gain,
                p.avoid_gain,
                p.keep_right,
                p.obstacle_safety,
                p.rack_safety,
                p.robot_safety,
                p.body_safety,
            ]
            for p in params
        ],
        dtype=float,
    ).reshape(-1, 9)


def drive_commands(
    poses: np.ndarray,
    targets: np.ndarray,
    final: np.ndarray,
    model: DiffDrive,
    params: list[DriveParams],
    which: np.ndarray,
    owner: np.ndarray,
    points: np.ndarray,
    kind: np.ndarray,
    turning: np.ndarray | None = None,
    reference: bool = False,
) -> np.ndarray:
    """:func:`drive_command` for every robot in one vectorised pass: ``[v, omega]``
    ``(n, 2)`` (``turning``: each robot's last turn rate, ``(n,)``).

    ``targets`` ``(n, 2)`` (NaN: hold still), ``final`` ``(n,)``; robot ``i`` drives
    with ``params[which[i]]``. The points to keep clear of are one flat list:
    ``points[m]`` belongs to robot ``owner[m]`` and is an obstacle, rack or robot
    centre by ``kind[m]`` (:data:`OBSTACLE`, :data:`RACK`, :data:`ROBOT`).
    Compiled (:mod:`sim.drive_kernel`) where numba is there; this numpy pass is
    the reference.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    n = len(poses)
    if not n:
        return np.zeros((0, 2))
    tab = _param_table(params)[np.asarray(which, dtype=int)]
    run = None if reference else drive_kernel.kernel()
    if run is not None:
        return run(
            poses,
            np.asarray(targets, dtype=float).reshape(-1, 2),
            np.asarray(final, dtype=bool),
            tab,
            float(model.offset),
            model.wheel_base / 2,
            model.wheel_radius * model.max_wheel_speed,
            np.asarray(owner, dtype=np.int64),
            np.asarray(points, dtype=float).reshape(-1, 2),
            np.asarray(kind, dtype=np.int64),
            np.zeros(n) if turning is None else np.asarray(turning, dtype=float),
            turning is not None,
        )
    cruise, turn, stop, avoid, keep = (tab[:, c] for c in range(5))
    theta = poses[:, 2]
    c, s = np.cos(theta), np.sin(theta)
    off = model.offset
    p = poses[:, :2] + off * np.column_stack([c, s])
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    final = np.asarray(final, dtype=bool)
    has = ~np.isnan(targets[:, 0])
    d = np.where(has[:, None], targets - p, 0.0)
    dist = np.hypot(d[:, 0], d[:, 1])
    alpha = np.arctan2(d[:, 1], d[:, 0]) - theta
    alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
    if turning is not None:
        turn_back = (np.abs(alpha) > BEHIND) & (turning * alpha < 0)
        alpha = np.where(turn_back, np.copysign(np.abs(alpha), turning), alpha)
    speed = np.where(final, np.minimum(cruise, stop * dist), cruise)
    v = speed * np.maximum(0.0, np.cos(alpha))
    omega = turn * alpha
    wanted = np.column_stack([v * c - off * omega * s, v * s + off * omega * c])
    point_in = final & (dist < 0.3)
    wanted[point_in] = d[point_in] * np.minimum(1.0, stop[point_in])[:, None]
    wanted[~(has & (dist > 1e-6))] = 0.0

    owner = np.asarray(owner, dtype=int)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    kind = np.asarray(kind, dtype=int)
    rob = np.flatnonzero((kind == ROBOT) & has[owner] & (keep[owner] > 0))
    if len(rob):
        # traffic rule: pass robots ahead on their left (see drive_command)
        o = owner[rob]
        rel = pts[rob] - p[o]
        ahead = rel[:, 0] * c[o] + rel[:, 1] * s[o]
        lateral = rel[:, 0] * s[o] - rel[:, 1] * c[o]
        rd = np.hypot(rel[:, 0], rel[:, 1])
        near = (ahead > 0) & (np.abs(lateral) < 1.5) & (rd < 3.0)
        push = np.zeros(n)
        np.maximum.at(push, o[near], 1.0 - rd[near] / 3.0)
        wanted += (keep * push)[:, None] * np.column_stack([s, -c])

    # constraint rows, padded per robot: each one's point rows, then its body rows,
    # the four wheel rows last
    diff = p[owner] - pts
    dd = np.hypot(diff[:, 0], diff[:, 1])
    row_n = diff / np.maximum(dd, 1e-9)[:, None]
    row_b = -avoid[owner] * (dd - tab[owner, 5 + kind])
    row_o = owner
    body = np.flatnonzero((kind == ROBOT) & (tab[owner, 8] > 0))
    if len(body):
        o = owner[body]
        bn, bb, near = body_rows(
            poses[o, :2], c[o], s[o], pts[body], tab[o, 8], avoid[o]
        )
        row_n = np.vstack([row_n, bn])
        row_b = np.concatenate([row_b, bb])
        row_o = np.concatenate([row_o, o[near]])
    order = np.argsort(row_o, kind="stable")
    row_o, row_n, row_b = row_o[order], row_n[order], row_b[order]
    counts = np.bincount(row_o, minlength=n)
    k = int(counts.max()) if len(row_o) else 0
    slot = np.arange(len(row_o)) - np.repeat(np.cumsum(counts) - counts, counts)
    normals = np.zeros((n, k + 4, 2))
    bounds = np.full((n, k + 4), -1.0)
    valid = np.zeros((n, k + 4), dtype=bool)
    if len(row_o):
        normals[row_o, slot] = row_n
        bounds[row_o, slot] = row_b
        valid[row_o, slot] = True
    v_row = np.column_stack([c, s])
    w_row = np.column_stack([-s, c]) / off
    half = model.wheel_base / 2
    limit = model.wheel_radius * model.max_wheel_speed
    for q, sign in enumerate((1.0, -1.0)):
        wheel = v_row + sign * half * w_row
        normals[:, k + 2 * q] = -wheel
        normals[:, k + 2 * q + 1] = wheel
    bounds[:, k:] = -limit
    valid[:, k:] = True
    pdot, ok = closest_velocities(wanted, normals, bounds, valid)
    bad = np.flatnonzero(~ok)
    if len(bad):
        # inside some margins already: ask only not to go deeper
        relaxed = bounds[bad].copy()
        relaxed[:, :k] = np.minimum(relaxed[:, :k], 0.0)
        again, ok2 = closest_velocities(wanted[bad], normals[bad], relaxed, valid[bad])
        pdot[bad] = np.where(ok2[:, None], again, 0.0)
    v_out = c * pdot[:, 0] + s * pdot[:, 1]
    w_out = (-s * pdot[:, 0] + c * pdot[:, 1]) / off
    return np.column_stack([v_out, w_out])

"""Hierarchical quadratic programming on OSQP (thesis §2.3.2, Eq. 2.36).

Level k minimises ``||A_k x - b_k||^2`` subject to every higher level's optimum
(``A_i x = A_i u_i``, i < k) and the inequalities of levels 1..k. What the levels above
have frozen is kept as an orthonormal basis of their rows (an SVD of the stacked
``A_i``), so redundant rows (a complete graph's) freeze nothing twice and the rank of
what is frozen is known: a level left with no freedom is skipped. The last level adds a
small ``||x||^2`` term, so among its optima the minimum-norm command is returned.

Inequalities that cannot all hold do not raise: a first QP finds the least relaxation of
the soft rows (a slack on each, weighted by priority so the lowest priority gives way
first), then the level's task is solved within the relaxed bounds, and the result names
the rows that were relaxed. A relaxation, once made, is inherited by the levels below.
OSQP workspaces are kept across ticks per level and shape (fixed sparsity, values
updated, warm-started); OSQP's types never leave this module.

Most ticks no inequality binds: a team in open floor, wheels below their limits. A
level's least-squares optimum within the frozen rows is then found in closed form (in
the null space of what is frozen) and, if it satisfies every inequality of the levels so
far, it is the QP's optimum exactly (the problem is convex), so OSQP is not called. Only
when a row would be violated does the level go to OSQP.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import osqp
from scipy import sparse
from scipy.linalg import lapack

from control.limits import Inequality
from control.tasks import Equality

__all__ = ["HQPResult", "HQPSolver", "Level", "LevelResult"]

_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: "solved",
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "inaccurate",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: "infeasible",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE: "unbounded",
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE: "unbounded",
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: "max_iter",
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: "max_iter",
}


_local = threading.local()


class _Gate:
    """sys.stdout as it was, except that writes from a thread inside ``_quiet`` are
    dropped: OSQP prints on polish, through Python's stdout, even with verbose off."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        if getattr(_local, "quiet", False):
            return len(text)
        return int(self._stream.write(text))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextmanager
def _quiet() -> Iterator[None]:
    """Drop what this thread prints meanwhile; other threads' output passes."""
    installed = None
    if not isinstance(sys.stdout, _Gate):
        installed = sys.stdout = _Gate(sys.stdout)
    depth = getattr(_local, "depth", 0)
    _local.depth = depth + 1
    _local.quiet = True
    try:
        yield
    finally:
        _local.depth = depth
        _local.quiet = depth > 0
        if installed is not None and sys.stdout is installed:
            sys.stdout = installed._stream


_INFTY = 1e30  # OSQP's infinity; bounds are clamped to it before they reach OSQP


def _update(
    solver: osqp.OSQP,
    q: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    Px: np.ndarray,
    Ax: np.ndarray,
) -> None:
    """New values for a kept workspace. The extension's own calls skip the wrapper's
    per-call bookkeeping (a quarter of a small solve); the wrapper is the fallback."""
    raw = getattr(solver, "_solver", None)
    if raw is not None and hasattr(raw, "update_data_vec"):
        raw.update_data_vec(q=q, l=lower, u=upper)
        raw.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
    else:  # pragma: no cover - other osqp builds
        solver.update(q=q, l=lower, u=upper, Px=Px, Ax=Ax)


def _solve(solver: osqp.OSQP) -> tuple[int, np.ndarray, np.ndarray, int, int]:
    """Status value, primal and dual solutions, iterations and polish status."""
    raw = getattr(solver, "_solver", None)
    if raw is not None and hasattr(raw, "solution") and hasattr(raw, "info"):
        raw.solve()
        info, sol = raw.info, raw.solution
        return (
            int(info.status_val),
            sol.x,
            sol.y,
            int(info.iter),
            int(info.status_polish),
        )
    res = solver.solve(raise_error=False)  # pragma: no cover - other osqp builds
    return (
        int(res.info.status_val),
        res.x,
        res.y,
        int(res.info.iter),
        int(res.info.status_polish),
    )


class Level(NamedTuple):
    """One priority level: an equality task to minimise (or None) and inequalities."""

    name: str
    task: Equality | None
    constraints: tuple[Inequality, ...] = ()


@dataclass(frozen=True)
class LevelResult:
    """How one level went: status, residual ``||A x - b||``, rank frozen before it,
    whether OSQP's polish refined the answer (else it is as accurate as ``eps``), and
    whether no inequality bound, so the closed form gave it exactly (no OSQP call)."""

    name: str
    status: str
    residual: float
    frozen_rank: int
    iterations: int
    relaxed: tuple[str, ...] = ()
    polished: bool = False
    closed_form: bool = False


@dataclass(frozen=True)
class HQPResult:
    """The command ``x`` of the last level and what each level did."""

    x: np.ndarray
    levels: tuple[LevelResult, ...]
    relaxed: tuple[str, ...]
    solve_s: float

    @property
    def ok(self) -> bool:
        """Every level solved (or skipped for want of freedom)."""
        return all(lv.status in ("solved", "skipped") for lv in self.levels)


@dataclass
class _Workspace:
    solver: osqp.OSQP
    a_perm: np.ndarray
    p_rows: np.ndarray
    p_cols: np.ndarray
    rows_sorted: np.ndarray | None = None
    cols_sorted: np.ndarray | None = None
    x: np.ndarray | None = None
    y: np.ndarray | None = None


@dataclass
class HQPSolver:
    """Solves a stack of :class:`Level` s; keep one per team, it caches workspaces.

    ``eps``: OSQP's absolute and relative tolerance (1e-3, OSQP's default, lets the
    formation error double). ``reuse``: keep workspaces across calls (False sets OSQP
    up afresh every level, for comparison). ``slack_weight``: cost of a unit of
    relaxation at priority 0, times 10 per priority step. ``max_workspaces``: shapes
    kept (obstacles coming and going make new shapes; the least recently used go).
    ``closed_form``: solve a level with no binding inequality without OSQP (False
    sends every level to OSQP, for comparison).
    """

    eps: float = 1e-5
    max_iter: int = 4000
    regularization: float = 1e-9
    min_norm_weight: float = 1e-6
    rank_tol: float = 1e-7
    slack_weight: float = 1.0
    reuse: bool = True
    closed_form: bool = True
    max_workspaces: int = 64
    _cache: OrderedDict[tuple, _Workspace] = field(
        default_factory=OrderedDict, repr=False
    )
    _polished: bool = field(default=False, repr=False)

    def solve(self, n_vars: int, levels: Sequence[Level]) -> HQPResult:
        """Solve the levels in order (first = highest priority)."""
        with _quiet():
            return self._solve(n_vars, levels)

    def _solve(self, n_vars: int, levels: Sequence[Level]) -> HQPResult:
        t0 = time.perf_counter()
        N = n_vars
        E = np.zeros((0, N))
        e = np.zeros(0)
        # orthonormal rows spanning what E leaves free (None: all of it)
        null: np.ndarray | None = None
        inherited: list[tuple[Inequality, np.ndarray]] = []
        x = np.zeros(N)
        results = []
        relaxed_all: list[str] = []
        for k, level in enumerate(levels):
            last = k == len(levels) - 1
            A = level.task.A if level.task is not None else np.zeros((0, N))
            b = level.task.b if level.task is not None else np.zeros(0)
            rank = E.shape[0]
            if rank >= N:
                results.append(
                    LevelResult(
                        level.name, "skipped", float(np.linalg.norm(A @ x - b)), rank, 0
                    )
                )
                inherited.extend((c, c.d) for c in level.constraints)
                continue
            weight = self.min_norm_weight if last else self.regularization
            constraints = level.constraints
            relaxed: tuple[str, ...] = ()
            free = (
                self._free(A, b, weight, x, null, inherited, constraints)
                if self.closed_form
                else None
            )
            if free is not None:
                x = free
                inherited.extend((c, c.d) for c in constraints)
                residual = _norm(A @ x - b)
                results.append(
                    LevelResult(level.name, "solved", residual, rank, 0, (), True, True)
                )
                if len(b) and not last:
                    E, e, null = self._freeze(E, A, x)
                continue
            status, x_new, it, _ = self._qp(
                k, N, A, b, weight, E, e, inherited, constraints, soft=False
            )
            if status in ("infeasible", "max_iter", "unbounded") and any(
                c.soft for c in constraints
            ):
                # phase 1: the least relaxation that makes the level feasible
                st1, _, it1, slack = self._qp(
                    k,
                    N,
                    np.zeros((0, N)),
                    np.zeros(0),
                    self.regularization,
                    E,
                    e,
                    inherited,
                    constraints,
                    soft=True,
                )
                it += it1
                if st1 in ("solved", "inaccurate") and slack is not None:
                    relaxed = self._relaxed_names(constraints, slack)
                    constraints = self._relax(constraints, slack)
                    # phase 2: the level's task within the relaxed bounds
                    status, x_new, it2, _ = self._qp(
                        k, N, A, b, weight, E, e, inherited, constraints, soft=False
                    )
                    it += it2
                    if relaxed and status == "solved":
                        status = "relaxed"
            if x_new is None or not np.isfinite(x_new).all():
                results.append(
                    LevelResult(level.name, "failed", float("nan"), rank, it)
                )
                inherited.extend((c, c.d) for c in level.constraints)
                continue
            x = x_new
            inherited.extend((c, c.d) for c in constraints)
            relaxed_all.extend(relaxed)
            residual = _norm(A @ x - b)
            results.append(
                LevelResult(
                    level.name, status, residual, rank, it, relaxed, self._polished
                )
            )
            if len(b) and not last:
                E, e, null = self._freeze(E, A, x)
        return HQPResult(
            x, tuple(results), tuple(relaxed_all), time.perf_counter() - t0
        )

    def _freeze(
        self, E: np.ndarray, A: np.ndarray, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """An orthonormal basis of the rows of ``[E; A]``, its values at ``x``, and
        the basis of what it leaves free (one SVD gives both)."""
        M = np.vstack([E, A]) if len(E) else A
        _, s, vt, info = lapack.dgesdd(M, compute_uv=1, full_matrices=1)
        if info != 0:  # pragma: no cover - LAPACK's divide and conquer gave up
            _, s, vt = np.linalg.svd(M, full_matrices=True)
        rank = int(np.count_nonzero(s > self.rank_tol * max(1.0, float(s[0]))))
        basis = vt[:rank]
        return basis, basis @ x, vt[rank:]

    @staticmethod
    def _free(
        A: np.ndarray,
        b: np.ndarray,
        weight: float,
        x: np.ndarray,
        null: np.ndarray | None,
        inherited: list[tuple[Inequality, np.ndarray]],
        new: tuple[Inequality, ...],
    ) -> np.ndarray | None:
        """The level's optimum with no inequality binding, or None if it violates one.

        Over ``x + Z' y`` (``Z``: ``null``, so the frozen rows keep their values)
        ``||A x - b||^2 + w ||x||^2`` is least at ``(B'B + w I) y = B'c - w Z x`` with
        ``B = A Z'`` and ``c = b - A x``; a point of the convex problem's feasible set
        where its objective is least without the inequalities is its optimum.
        """
        if null is None:  # nothing frozen yet: Z = I, so x before does not matter
            H = A.T @ A
            H.flat[:: len(H) + 1] += weight
            _, out, info = lapack.dposv(H, A.T @ b)
        else:
            B = A @ null.T
            H = B.T @ B
            H.flat[:: len(H) + 1] += weight
            _, y, info = lapack.dposv(H, B.T @ (b - A @ x) - weight * (null @ x))
            out = x + null.T @ y
        if info != 0:
            return None
        for c, d in inherited:
            if not (c.C @ out <= d).all():
                return None
        for c in new:
            if not (c.C @ out <= c.d).all():
                return None
        return out

    @staticmethod
    def _relax(
        constraints: tuple[Inequality, ...], slack: np.ndarray
    ) -> tuple[Inequality, ...]:
        out, offset = [], 0
        for c in constraints:
            if c.soft:
                part = slack[offset : offset + len(c.d)]
                offset += len(c.d)
                c = c._replace(d=c.d + np.maximum(part, 0.0) + 1e-7)
            out.append(c)
        return tuple(out)

    @staticmethod
    def _relaxed_names(
        constraints: tuple[Inequality, ...], slack: np.ndarray | None
    ) -> tuple[str, ...]:
        if slack is None:
            return ()
        names, offset = [], 0
        for c in constraints:
            if not c.soft:
                continue
            part = slack[offset : offset + len(c.d)]
            offset += len(c.d)
            rows = c.row_names or tuple(c.name for _ in part)
            hit = np.flatnonzero(part > 1e-6).tolist()
            names.extend(sorted({rows[i] for i in hit}))
        return tuple(names)

    def _qp(
        self,
        k: int,
        N: int,
        A: np.ndarray,
        b: np.ndarray,
        weight: float,
        E: np.ndarray,
        e: np.ndarray,
        inherited: list[tuple[Inequality, np.ndarray]],
        new: tuple[Inequality, ...],
        soft: bool,
    ) -> tuple[str, np.ndarray | None, int, np.ndarray | None]:
        blocks = [(c.C, c.mask, d) for c, d in inherited] + [
            (c.C, c.mask, c.d) for c in new
        ]
        soft_rows = [c for c in new if c.soft] if soft else []
        n_slack = sum(len(c.d) for c in soft_rows)
        n_tot = N + n_slack
        # objective: 1/2 z'Pz + q'z with P = A'A + w I (+ slack weights), q = -A'b
        H = A.T @ A
        H.flat[:: N + 1] += weight
        q = np.zeros(n_tot)
        q[:N] = -(A.T @ b) if len(b) else 0.0
        slack_w = (
            np.concatenate(
                [
                    np.full(len(c.d), self.slack_weight * 10.0**c.priority)
                    for c in soft_rows
                ]
            )
            if soft_rows
            else np.zeros(0)
        )
        # constraint rows: frozen equalities, inequalities, slack bounds
        m_ineq = sum(len(d) for _, _, d in blocks)
        m = E.shape[0] + m_ineq + n_slack
        lower = np.empty(m)
        upper = np.empty(m)
        lower[: E.shape[0]] = e
        upper[: E.shape[0]] = e
        pos = E.shape[0]
        for _, _, d in blocks:
            lower[pos : pos + len(d)] = -_INFTY
            upper[pos : pos + len(d)] = np.minimum(d, _INFTY)
            pos += len(d)
        lower[pos:] = 0.0
        upper[pos:] = _INFTY
        key = (
            k,
            N,
            E.shape[0],
            soft,
            n_slack,
            tuple(
                (C.shape, None if mask is None else mask.tobytes())
                for C, mask, _ in blocks
            ),
        )
        vals = [E.ravel()] + [
            C.ravel() if mask is None else C[mask] for C, mask, _ in blocks
        ]
        if n_slack:
            vals.append(np.full(n_slack, -1.0))
            vals.append(np.ones(n_slack))
        data = np.concatenate(vals) if vals else np.zeros(0)
        ws = self._cache.get(key) if self.reuse else None
        if ws is None:
            ws = self._setup(N, n_tot, E.shape[0], blocks, new, soft_rows, n_slack)
            self._build(ws, H, slack_w, q, data, lower, upper, m, n_tot, N)
            if self.reuse:
                self._cache[key] = ws
                if len(self._cache) > self.max_workspaces:
                    self._cache.popitem(last=False)  # the least recently used shape
        else:
            self._cache.move_to_end(key)
            Px = np.concatenate(
                [
                    H[
                        ws.p_rows[: len(ws.p_rows) - n_slack],
                        ws.p_cols[: len(ws.p_cols) - n_slack],
                    ],
                    slack_w,
                ]
            )
            _update(ws.solver, q, lower, upper, Px, data[ws.a_perm])
            if ws.x is not None:
                ws.solver.warm_start(x=ws.x, y=ws.y)
        status_val, z, y, iters, polish = _solve(ws.solver)
        status = _STATUS.get(status_val, "failed")
        if status in ("solved", "inaccurate"):
            ws.x, ws.y = z.copy(), y.copy()
            self._polished = polish == 1
            return status, z[:N].copy(), iters, (z[N:].copy() if n_slack else None)
        ws.x = ws.y = None
        return status, None, iters, None

    def _setup(
        self,
        N: int,
        n_tot: int,
        n_eq: int,
        blocks: list,
        new: tuple,
        soft_rows: list,
        n_slack: int,
    ) -> _Workspace:
        rows, cols = [np.repeat(np.arange(n_eq), N)], [np.tile(np.arange(N), n_eq)]
        pos = n_eq
        soft_first: dict[int, int] = {}
        block_start = []
        for C, mask, d in blocks:
            block_start.append(pos)
            if mask is None:
                r, c = np.divmod(np.arange(C.size), C.shape[1])
            else:
                r, c = np.nonzero(mask)
            rows.append(r + pos)
            cols.append(c)
            pos += len(d)
        if n_slack:
            # soft rows of the new constraints are the last len(new) blocks
            starts = block_start[len(blocks) - len(new) :]
            slack_rows = []
            for c, start in zip(new, starts, strict=True):
                if c.soft:
                    slack_rows.append(np.arange(start, start + len(c.d)))
            srows = np.concatenate(slack_rows)
            rows.append(srows)
            cols.append(N + np.arange(n_slack))
            rows.append(pos + np.arange(n_slack))
            cols.append(N + np.arange(n_slack))
        del soft_first
        r_all, c_all = np.concatenate(rows), np.concatenate(cols)
        perm = np.lexsort((r_all, c_all))
        iu_r, iu_c = np.triu_indices(N)
        order = np.lexsort((iu_r, iu_c))
        p_rows = np.concatenate([iu_r[order], N + np.arange(n_slack)])
        p_cols = np.concatenate([iu_c[order], N + np.arange(n_slack)])
        ws = _Workspace(osqp.OSQP(), perm, p_rows, p_cols)
        ws.rows_sorted = r_all[perm]
        ws.cols_sorted = c_all[perm]
        return ws

    def _build(
        self,
        ws: _Workspace,
        H: np.ndarray,
        slack_w: np.ndarray,
        q: np.ndarray,
        data: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        m: int,
        n_tot: int,
        N: int,
    ) -> None:
        n_slack = n_tot - N
        assert ws.rows_sorted is not None and ws.cols_sorted is not None
        p_data = np.concatenate(
            [
                H[
                    ws.p_rows[: len(ws.p_rows) - n_slack],
                    ws.p_cols[: len(ws.p_cols) - n_slack],
                ],
                slack_w,
            ]
        )
        P = _csc(p_data, ws.p_rows, ws.p_cols, n_tot, n_tot)
        Amat = _csc(
            data[ws.a_perm],
            ws.rows_sorted,
            ws.cols_sorted,
            m,
            n_tot,
        )
        with _quiet():
            ws.solver.setup(
                P,
                q,
                Amat,
                lower,
                upper,
                verbose=False,
                eps_abs=self.eps,
                eps_rel=self.eps,
                max_iter=self.max_iter,
                polishing=True,
                warm_starting=True,
            )


def _norm(r: np.ndarray) -> float:
    """The Euclidean norm of a vector, without np.linalg.norm's checks."""
    return math.sqrt(float(r @ r))


def _csc(
    data: np.ndarray, rows: np.ndarray, cols: np.ndarray, m: int, n: int
) -> sparse.csc_matrix:
    """A CSC matrix keeping explicit zeros, from entries already in column order."""
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(indptr, cols + 1, 1)
    indptr = np.cumsum(indptr)
    return sparse.csc_matrix((data, rows.astype(np.int64), indptr), shape=(m, n))

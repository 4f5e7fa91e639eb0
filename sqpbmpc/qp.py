r"""The QP subproblem of one SQP iteration, solved through :mod:`qpsolvers`.

At an iterate :math:`z = (\theta, s)` (with :math:`s_i = \tau_i - t_0`) with
gradient :math:`g` and Hessian approximation :math:`B`, the step :math:`d` solves

.. math::

    \min_d\ \tfrac12 d^T B d + g^T d \quad\text{s.t.}\quad
    \begin{cases}
    s_i + d_{s,i} \le s_{i+1} + d_{s,i+1}, & i = 1..N-1 \quad (G d \le h)\\
    \ell_j - z_j \le d_j \le u_j - z_j & \text{(parameter bounds; } s_i \in [s_{\min}, \Delta])\\
    A (z + d) \le b & \text{(further linear constraints of the problem)}
    \end{cases}

with :math:`s_{\min}` the smallest allowed length of the first interval
(``0`` unless the MPC asks for more). Bounds go to the backend as ``lb``/``ub``;
the ordering is the only general inequality block. Each step is also limited
to :math:`|d_j| \le d_{\max}` so that unbounded parameters keep every bound finite.

Backends are any name in :data:`qpsolvers.available_solvers` or a callable
``backend(problem: qpsolvers.Problem) -> qpsolvers.Solution``. The point the
backend returns is then projected exactly onto the feasible set
(:meth:`FeasibleSet.project <sqpbmpc.feasible.FeasibleSet.project>`), so every iterate is feasible to the last bit
whatever the backend's tolerance.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
import warnings
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .exceptions import InvalidArgumentError, UnknownSolverError
from .feasible import FeasibleSet
from .jit import small_kernel

__all__ = [
    "QPSubproblem",
    "QPStep",
    "available_qp_solvers",
    "DEFAULT_QP_SOLVER",
    "TIME_LIMIT_OPTION",
    "tolerance_options",
    "resolve_backend",
    "quiet_backends",
]

QPBackend = Callable[[qpsolvers.Problem], qpsolvers.Solution]


#: The default QP backend. DAQP (a dual active-set method for small dense QPs)
#: solves this library's QPs fastest and to machine precision: a median of
#: 18 us against 43 us for quadprog, 0.7 ms for OSQP and 0.9 ms for Clarabel on
#: the QPs of the reference problems (``sqpbmpc bench``, docs/performance).
DEFAULT_QP_SOLVER = "daqp"


def available_qp_solvers() -> list[str]:
    """The QP backends :mod:`qpsolvers` finds installed (its own list, in its order)."""
    return list(qpsolvers.available_solvers)


#: One tolerance in each backend's own option names (:func:`tolerance_options`). ProxQP:
#: ``eps_rel = 0`` makes its residual tests absolute, and the duality-gap test (off by
#: default) is on with the same tolerance: ProxQP's residuals alone do not bound the
#: complementarity, and without it a solution can stop 2.5e-6 short of an active bound
#: at ``eps_abs = 1e-10`` (its sparse backend), so that the SQP cannot hit the bound.
_TOLERANCE_NAMES: dict[str, Callable[[float], dict]] = {
    "osqp": lambda t: {"eps_abs": t, "eps_rel": t, "max_iter": 100000},
    "clarabel": lambda t: {"tol_gap_abs": t, "tol_gap_rel": t, "tol_feas": t},
    "proxqp": lambda t: {"eps_abs": t, "eps_rel": 0.0, "check_duality_gap": True, "eps_duality_gap_abs": t,
                         "eps_duality_gap_rel": 0.0},
    "piqp": lambda t: {"eps_abs": t, "eps_rel": t},
    "cvxopt": lambda t: {"abstol": t, "reltol": t, "feastol": t},
    "highs": lambda t: {"primal_feasibility_tolerance": t, "dual_feasibility_tolerance": t},
    "daqp": lambda t: {"primal_tol": t, "dual_tol": t},
    "qpalm": lambda t: {"eps_abs": t, "eps_rel": t},
    "scs": lambda t: {"eps_abs": t, "eps_rel": t},
    "ecos": lambda t: {"abstol": t, "reltol": t, "feastol": t},
}

#: Backends that take a wall-time limit, and its option name: the SQP hands them
#: what is left of its ``max_time``, so that one QP cannot overrun the budget by much.
TIME_LIMIT_OPTION: dict[str, str] = {"osqp": "time_limit", "clarabel": "time_limit"}

#: Backend defaults that keep the library quiet and deterministic (``SQPOptions.qp_options`` override them).
#:
#: - OSQP: ``raise_error=False`` reports a failed solve in the solution instead of
#:   raising (and stops OSQP's warning that this default will change).
#: - ProxQP: its sparse backend. The dense one (qpsolvers' choice for the dense
#:   matrices given here) is not reproducible: the same QP, byte for byte, gives
#:   solutions that differ in the last bits (1e-18 to 5e-16) from one process to
#:   the next and even between calls of one process (they follow the state of the
#:   heap; not threads, settings or the input arrays' alignment), and an SQP run
#:   amplifies those bits into a different end (on the navigation problem, one
#:   run in three stopped on ``step_tol`` at a KKT residual of 1.8e-6, above
#:   ``tol``). The sparse backend gives the same bits on every call, and with the
#:   duality-gap test of :data:`_TOLERANCE_NAMES` the same accuracy (1.5e-10 from
#:   DAQP's solutions on the navigation QPs, the dense one 1.1e-10).
#: - HiGHS: ``output_flag=False`` keeps its solver log off the console (qpsolvers
#:   already sets ``log_to_console=False``); its banner is :func:`_silence_highs_banner`'s.
_QUIET: dict[str, dict] = {
    "osqp": {"raise_error": False},
    "proxqp": {"backend": "sparse"},
    "highs": {"output_flag": False},
}

#: The warnings a qpsolvers backend call is allowed to issue without reaching the
#: caller: the wrappers' reports of a failed or inexact solve (``UserWarning``s
#: such as "OSQP exited with status 'maximum iterations reached'", and
#: :class:`qpsolvers.warnings.QPWarning`), which the SQP sees in the returned
#: solution and recovers itself. They are matched by the module that issues
#: them (also inside a callable backend, which may call qpsolvers); any other
#: warning (the backends' own, NumPy's, a callable backend's) is left alone.
_BACKEND_WARNINGS: tuple[dict, ...] = (
    {"category": UserWarning, "module": r"qpsolvers(\.|$)"},
)

_EMPTY = np.zeros(0)  # no trust radius, no order rows
_QUIET_STATE = threading.local()  # depth of quiet_backends() contexts entered by this thread


@contextlib.contextmanager
def quiet_backends():
    """A context in which the backends' recoverable warnings are filtered out.

    They are the user warnings that qpsolvers' modules issue for a failed
    or inexact solve, which the SQP sees in the returned solution and
    recovers itself (the module's notes); any other warning passes.

    :meth:`QPSubproblem.solve` enters it for each backend call unless the
    calling thread is already inside one: :func:`~sqpbmpc.solve_sqp` enters it
    once for the whole solve, which spares every QP the cost of saving and
    restoring the warning filters. Re-entrant; the filters are
    :func:`warnings.catch_warnings`'s, process-wide as always.
    """
    depth = getattr(_QUIET_STATE, "depth", 0)
    with warnings.catch_warnings():
        for spec in _BACKEND_WARNINGS:
            warnings.filterwarnings("ignore", **spec)
        _QUIET_STATE.depth = depth + 1
        try:
            yield
        finally:
            _QUIET_STATE.depth = depth


@small_kernel
def _step_data(z, n_theta, gaps, dlb, dub, max_step, radius):
    r"""The iterate's part of the QP: the order rows' right-hand side and the step's bounds.

    ``h_k = (s_{k+1} - s_k) - \delta_{k+1}`` for the order rows
    :math:`d_{s,k} - d_{s,k+1} \le h_k` (``gaps`` holds the minimum lengths
    :math:`\delta_1..\delta_{N-1}`), and
    :math:`\max(\ell - z, -d_{\max}) \le d \le \min(u - z, d_{\max})`, each with 0
    inside, clipped to :math:`\pm` ``radius`` (one entry per variable) unless it is empty. The
    bounds are written with the comparisons of :func:`numpy.maximum` and :func:`numpy.minimum` (the
    second operand on ties, so signed zeros come out as NumPy's); ``h`` is NumPy's
    ``s[1:] - s[:-1] - gaps``.
    """
    n = z.shape[0]
    h = np.empty(gaps.shape[0])
    for k in range(gaps.shape[0]):
        h[k] = (z[n_theta + k + 1] - z[n_theta + k]) - gaps[k]
    lo = np.empty(n)
    hi = np.empty(n)
    clip = radius.shape[0] > 0
    for j in range(n):
        a = dlb[j] - z[j]
        a = a if a > -max_step else -max_step
        a = a if a < 0.0 else 0.0
        b = dub[j] - z[j]
        b = b if b < max_step else max_step
        b = b if b > 0.0 else 0.0
        if clip:
            a = a if a > -radius[j] else -radius[j]
            b = b if b < radius[j] else radius[j]
        lo[j] = a
        hi[j] = b
    return h, lo, hi


@small_kernel
def _simple_violation(lo, hi, x, n_theta, h):
    r"""The violation of the bounds and the order rows by the QP point ``x``, and whether ``x`` is finite.

    :math:`\max(0, \max_j (lo_j - x_j), \max_j (x_j - hi_j), \max_k (x_{n_\theta + k} - x_{n_\theta + k + 1} - h_k))`
    over the first ``lo.size`` entries of ``x`` and the ``h.size`` order rows: NumPy's
    ``(G @ x - h).max()`` of the order rows, whose two nonzero entries make the product exact up to the
    one rounding of the difference. Returns ``(v, finite)``, ``finite`` over the whole of ``x``.
    """
    finite = True
    for j in range(x.shape[0]):
        finite = finite and np.isfinite(x[j])
    v = 0.0
    for j in range(lo.shape[0]):
        d = lo[j] - x[j]
        if d > v:
            v = d
        d = x[j] - hi[j]
        if d > v:
            v = d
    for k in range(h.shape[0]):
        d = (x[n_theta + k] - x[n_theta + k + 1]) - h[k]
        if d > v:
            v = d
    return v, finite


def tolerance_options(solver: str, tol: float | None) -> dict:
    """One tolerance mapped to a backend's own option names.

    Parameters
    ----------
    solver : str
        Backend name.
    tol : float or None
        Target accuracy of the QP solution; ``None`` keeps the backend's defaults.

    Returns
    -------
    dict
        Keyword options for :func:`qpsolvers.solve_problem` (empty for backends
        that solve to machine precision, such as ``quadprog``, or are unknown),
        with the backend's quiet settings. For HiGHS, whose once-per-process
        banner no option can stop, the banner is also printed out of sight
        here, so that a direct :func:`qpsolvers.solve_problem` call with these
        options prints nothing either.
    """
    if solver == "highs":
        _silence_highs_banner()
    opts = dict(_QUIET.get(solver, {}))
    if tol is not None and solver in _TOLERANCE_NAMES:
        opts.update(_TOLERANCE_NAMES[solver](float(tol)))
    return opts


def resolve_backend(qp_solver: str | QPBackend) -> tuple[str, QPBackend | None]:
    """Check a backend choice: a name qpsolvers knows, or a callable.

    Returns
    -------
    name : str
        The backend's name (a callable's ``__name__``).
    backend : callable or None
        The callable, or ``None`` for a qpsolvers name.

    Raises
    ------
    InvalidArgumentError
        For anything that is neither a string nor a callable.
    UnknownSolverError
        For a name that is not installed; the message lists what is.
    """
    if callable(qp_solver):
        return getattr(qp_solver, "__name__", type(qp_solver).__name__), qp_solver
    if not isinstance(qp_solver, str):
        raise InvalidArgumentError(
            f"qp_solver must be a backend name or a callable, got {type(qp_solver).__name__}")
    if qp_solver not in qpsolvers.available_solvers:
        raise UnknownSolverError(
            f"unknown QP solver {qp_solver!r}; available: {', '.join(qpsolvers.available_solvers)} "
            "(or pass a callable backend(problem) -> qpsolvers.Solution)"
        )
    return qp_solver, None


#: The subproblems built on each feasible set (:meth:`QPSubproblem.on`), dropped with the set.
_BUILT: "weakref.WeakKeyDictionary[FeasibleSet, dict]" = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class QPStep:
    """Outcome of one QP solve.

    Attributes
    ----------
    d : ndarray or None
        The step as returned by the backend (``None`` on failure).
    found : bool
        Whether the backend reported a finite solution.
    violation : float
        Largest violation of the QP's constraints by the returned point, before
        any projection (0 for an exactly feasible point).
    solver : str
        Backend that produced it.
    error : str
        Why it failed (empty on success).
    time : float
        Wall time of the backend call (s).
    slack : ndarray or None
        Elastic slacks :math:`v` of the linearized nonlinear constraints.
    multipliers : ndarray or None
        The backend's multipliers of the linearized nonlinear constraints (if it returns duals).
    """

    d: np.ndarray | None
    found: bool
    violation: float
    solver: str
    error: str
    time: float
    slack: np.ndarray | None = None
    multipliers: np.ndarray | None = None


class QPSubproblem:
    r"""The SQP's QP, built once per solve and updated at every iteration.

    Over the variables :math:`(d, v)`, with :math:`v \in \mathbb{R}^{m}` the elastic
    slacks of the ``m`` nonlinear constraints :math:`h(z) \le 0`:

    .. math::

        \min\ \tfrac12 d^T B d + g^T d + \mu \textstyle\sum_j v_j + \tfrac{\epsilon}{2} v^T v
        \quad\text{s.t.}\quad
        \begin{cases}
        s_{k+1} + d_{k+1} - s_k - d_k \ge \delta_{k+1} & \text{(order, dwell times)}\\
        l_j - z_j \le d_j \le u_j - z_j,\ |d_j| \le d_{\max} & \text{(bounds)}\\
        d_a = d_b & \text{(shared parameters)}\\
        r_l + \eta \le A (z + d) \le r_u - \eta & \text{(general rows, margin } \eta)\\
        h(z) + \nabla h(z)\, d \le v,\ v \ge 0 & \text{(nonlinear, elastic)}\\
        |d_j| \le \Delta_j & \text{(trust region, with nonlinear constraints)}
        \end{cases}

    The elastic form is always feasible; :math:`\epsilon` (``1e-6`` times the
    largest diagonal entry of :math:`B`) keeps the QP strictly convex for
    backends that need it.

    Parameters
    ----------
    feasible : FeasibleSet
        Bounds, groups, ordering and dwell times.
    A, row_lower, row_upper : ndarray, optional
        General rows on ``z``.
    n_nonlinear : int
        Number of nonlinear constraints ``m``.
    max_step : float
        Bound on every component of the step.
    """

    def __init__(self, feasible: FeasibleSet, A: np.ndarray | None = None, row_lower=None, row_upper=None,
                 n_nonlinear: int = 0, max_step: float = 1e4):
        self.fs = feasible
        nt, N = feasible.n_theta, feasible.N
        self.n_theta, self.N = nt, N
        self.n = nt + N
        self.m = int(n_nonlinear)
        self.max_step = float(max_step)
        nx = self.n + self.m
        self.dlb = np.concatenate((feasible.lb, np.full(N, feasible.s_lo)))
        self.dub = np.concatenate((feasible.ub, np.full(N, feasible.s_hi - (feasible.gaps[-1] if N else 0.0))))
        rows = []
        for k in range(N - 1):
            r = np.zeros(nx)
            r[nt + k], r[nt + k + 1] = 1.0, -1.0
            rows.append(r)
        self.n_order = len(rows)
        self.A = np.zeros((0, self.n)) if A is None or not self.n else np.asarray(A, dtype=float).reshape(-1, self.n)
        lo = np.zeros(0) if row_lower is None else np.asarray(row_lower, dtype=float)
        hi = np.zeros(0) if row_upper is None else np.asarray(row_upper, dtype=float)
        self.up_rows = np.nonzero(np.isfinite(hi))[0]
        self.lo_rows = np.nonzero(np.isfinite(lo))[0]
        self.row_hi = hi[self.up_rows] - 1e-9 * (1.0 + np.abs(hi[self.up_rows]))
        self.row_lo = lo[self.lo_rows] + 1e-9 * (1.0 + np.abs(lo[self.lo_rows]))
        for j in self.up_rows:
            rows.append(np.concatenate((self.A[j], np.zeros(self.m))))
        for j in self.lo_rows:
            rows.append(np.concatenate((-self.A[j], np.zeros(self.m))))
        self.n_fixed = len(rows)
        self.G_fixed = np.array(rows, dtype=float).reshape(len(rows), nx)
        eq = []
        for grp in feasible.groups:
            for j in grp[1:]:
                r = np.zeros(nx)
                r[grp[0]], r[j] = 1.0, -1.0
                eq.append(r)
        self.A_eq = np.array(eq, dtype=float).reshape(len(eq), nx) if eq else None
        self.b_eq = np.zeros(len(eq)) if eq else None
        self.gaps_mid = feasible.gaps[1:N] if N > 1 else np.zeros(0)
        self.eps = 1e-6

    @classmethod
    def on(cls, feasible: FeasibleSet, A: np.ndarray | None = None, row_lower=None, row_upper=None,
           n_nonlinear: int = 0, max_step: float = 1e4) -> "QPSubproblem":
        """The subproblem for these data, built once per feasible set and reused (solves do not modify it)."""
        built = _BUILT.setdefault(feasible, {})
        key = (id(A), id(row_lower), id(row_upper), int(n_nonlinear), float(max_step))
        hit = built.get(key)
        if hit is not None and hit[0] is A and hit[1] is row_lower and hit[2] is row_upper:
            return hit[3]
        qp = cls(feasible, A, row_lower, row_upper, n_nonlinear, max_step)
        if len(built) < 16:
            built[key] = (A, row_lower, row_upper, qp)
        return qp

    def rhs(self, z: np.ndarray, h_nl=None, J_nl=None, radius=None):
        """``G``, ``h``, ``lb`` and ``ub`` of the QP at the iterate ``z`` (``|d_j| <= radius_j`` if given)."""
        z = np.ascontiguousarray(z, dtype=float)
        h_order, lo, hi = _step_data(z, self.n_theta, self.gaps_mid, self.dlb, self.dub, self.max_step,
                                     _EMPTY if radius is None else np.ascontiguousarray(radius, dtype=float))
        parts = [h_order] if self.n_order else []
        if self.up_rows.size:
            parts.append(self.row_hi - self.A[self.up_rows] @ z)
        if self.lo_rows.size:
            parts.append(self.A[self.lo_rows] @ z - self.row_lo)
        G = self.G_fixed
        if self.m:
            Gn = np.hstack((J_nl, -np.eye(self.m)))
            G = np.vstack((G, Gn))
            parts.append(-np.asarray(h_nl, dtype=float))
        h = (parts[0] if len(parts) == 1 else np.concatenate(parts)) if parts else None
        if self.m:
            lo = np.concatenate((lo, np.zeros(self.m)))
            hi = np.concatenate((hi, np.full(self.m, np.inf)))
        return (G if G.shape[0] else None), h, lo, hi

    def violation(self, z: np.ndarray, x: np.ndarray, rhs=None) -> float:
        """Largest violation of the QP's constraints by the QP point ``x = (d, v)`` at ``z``.

        Raises
        ------
        InvalidArgumentError
            If ``x`` is not a vector of the QP's ``n + m`` variables.
        """
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape != (self.n + self.m,):
            raise InvalidArgumentError(f"x has shape {x.shape}; the QP has {self.n + self.m} variables")
        return self._checked(x, self.rhs(z) if rhs is None else rhs)[0]

    def _checked(self, x: np.ndarray, rhs) -> tuple[float, bool]:
        """The violation of the QP point ``x`` (of the right length) and whether it is finite.

        The bounds and the order rows, the first ``n_order`` rows of ``G``, in one compiled loop;
        the other rows and the equalities by their products.
        """
        G, h, lo, hi = rhs
        no = self.n_order
        v, finite = _simple_violation(lo, hi, x, self.n_theta, h[:no] if no else _EMPTY)
        if G is not None and G.shape[0] > no:
            v = max(v, (G[no:] @ x - h[no:]).max())
        if self.A_eq is not None:
            v = max(v, np.abs(self.A_eq @ x).max())
        return float(v), finite

    def solve(self, B: np.ndarray, g: np.ndarray, z: np.ndarray, solver: str,
              backend: QPBackend | None, options: Mapping[str, Any], h_nl=None, J_nl=None,
              penalty: float = 0.0, radius: np.ndarray | None = None) -> QPStep:
        """Solve the QP for the step at ``z``; never raises for a backend failure.

        ``radius`` (one positive entry per variable) adds the trust region
        :math:`|d_j| \\le \\Delta_j` of the SQP's nonlinear-constraint path.
        """
        rhs = self.rhs(z, h_nl, J_nl, radius)
        G, h, lo, hi = rhs
        sparse = backend is None and solver in qpsolvers.sparse_solvers and solver not in qpsolvers.dense_solvers
        if self.m:
            P = np.zeros((self.n + self.m,) * 2)
            P[: self.n, : self.n] = B
            # A little curvature on the slacks keeps the QP strictly convex (and well conditioned).
            P[self.n:, self.n:] = self.eps * max(1.0, float(np.max(np.diag(B)))) * np.eye(self.m)
            q = np.concatenate((g, np.full(self.m, penalty)))
        else:
            P, q = B, g
        Aeq = self.A_eq
        if sparse:
            P = sp.csc_matrix(P)
            G = sp.csc_matrix(G) if G is not None else None
            Aeq = sp.csc_matrix(Aeq) if Aeq is not None else None
        problem = qpsolvers.Problem(P, q, G, h, Aeq, self.b_eq, lo, hi)
        if solver == "highs" and backend is None:
            _silence_highs_banner()
        t = time.perf_counter()
        try:
            with contextlib.nullcontext() if getattr(_QUIET_STATE, "depth", 0) else quiet_backends():
                sol = (qpsolvers.solve_problem(problem, solver=solver, **options) if backend is None
                       else backend(problem))
        except Exception as exc:  # any backend failure is recovered by the SQP
            return QPStep(None, False, math.inf, solver, f"{type(exc).__name__}: {exc}",
                          time.perf_counter() - t)
        elapsed = time.perf_counter() - t
        x = getattr(sol, "x", None)
        if not getattr(sol, "found", x is not None) or x is None:
            return QPStep(None, False, math.inf, solver, "backend reported no solution", elapsed)
        x = np.ascontiguousarray(x, dtype=float).reshape(-1)
        violation, finite = self._checked(x, rhs) if x.shape == (self.n + self.m,) else (math.inf, False)
        if not finite:
            return QPStep(None, False, math.inf, solver, "backend returned a non-finite or misshapen point",
                          elapsed)
        mult = None
        if self.m:
            zd = getattr(sol, "z", None)
            if zd is not None and np.size(zd) == (G.shape[0] if G is not None else 0):
                mult = np.maximum(np.asarray(zd, dtype=float).reshape(-1)[-self.m:], 0.0)
        return QPStep(x[: self.n], True, violation, solver, "", elapsed,
                      x[self.n:] if self.m else None, mult)


_HIGHS_BANNER_SHOWN = False


def _silence_highs_banner() -> None:
    """Have HiGHS print its banner once, where nobody sees it, before the first HiGHS solve.

    ``highspy.Highs()`` prints "Running HiGHS ..." to the C-level standard
    output the first time a HiGHS object is made in a process, from its
    constructor, so before any option (``output_flag``) can be set: no
    option passed through qpsolvers stops it. HiGHS prints it once per process
    and only while ``output_flag`` is on, so this makes that first object itself
    with file descriptor 1 pointed at the null device; every later object,
    qpsolvers' included, prints nothing. (The descriptor is the process's:
    another thread writing to standard output during this one construction
    would lose that output too.)
    """
    global _HIGHS_BANNER_SHOWN
    if _HIGHS_BANNER_SHOWN:
        return
    _HIGHS_BANNER_SHOWN = True
    try:
        import highspy
    except ImportError:
        return
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):  # no usable descriptor 1: nothing to keep clean
        highspy.Highs()
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        highspy.Highs()
        _flush_c_stdout()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _flush_c_stdout() -> None:
    """Flush the C library's ``stdout`` buffer (where it can be reached), so nothing buffered leaks later."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # e.g. Windows, where CDLL(None) is not the C library
        pass

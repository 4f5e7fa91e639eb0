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
(:func:`project_feasible`), so every iterate is feasible to the last bit
whatever the backend's tolerance.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .exceptions import UnknownSolverError

__all__ = [
    "QPSubproblem",
    "QPStep",
    "project_feasible",
    "FeasibleSet",
    "isotonic_projection",
    "available_qp_solvers",
    "DEFAULT_QP_SOLVER",
    "tolerance_options",
    "resolve_backend",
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


_TOLERANCE_NAMES: dict[str, Callable[[float], dict]] = {
    "osqp": lambda t: {"eps_abs": t, "eps_rel": t, "max_iter": 100000},
    "clarabel": lambda t: {"tol_gap_abs": t, "tol_gap_rel": t, "tol_feas": t},
    "proxqp": lambda t: {"eps_abs": t, "eps_rel": 0.0},
    "piqp": lambda t: {"eps_abs": t, "eps_rel": t},
    "cvxopt": lambda t: {"abstol": t, "reltol": t, "feastol": t},
    "highs": lambda t: {"primal_feasibility_tolerance": t, "dual_feasibility_tolerance": t},
    "daqp": lambda t: {"primal_tol": t, "dual_tol": t},
    "qpalm": lambda t: {"eps_abs": t, "eps_rel": t},
    "scs": lambda t: {"eps_abs": t, "eps_rel": t},
    "ecos": lambda t: {"abstol": t, "reltol": t, "feastol": t},
}

#: Backend defaults that keep the library quiet and deterministic.
_QUIET: dict[str, dict] = {"osqp": {"raise_error": False}}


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
        that solve to machine precision, such as ``quadprog``, or are unknown).
    """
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
    UnknownSolverError
        For a name that is not installed; the message lists what is.
    """
    if callable(qp_solver):
        return getattr(qp_solver, "__name__", type(qp_solver).__name__), qp_solver
    if not isinstance(qp_solver, str) or qp_solver not in qpsolvers.available_solvers:
        raise UnknownSolverError(
            f"unknown QP solver {qp_solver!r}; available: {', '.join(qpsolvers.available_solvers)} "
            "(or pass a callable backend(problem) -> qpsolvers.Solution)"
        )
    return qp_solver, None


def isotonic_projection(y: np.ndarray) -> np.ndarray:
    """Euclidean projection onto ``{x : x_1 <= x_2 <= ... <= x_n}`` (pool adjacent violators)."""
    n = y.shape[0]
    vals = np.empty(n)
    wts = np.empty(n)
    lens = np.empty(n, dtype=np.int64)
    m = 0
    for k in range(n):
        vals[m], wts[m], lens[m] = y[k], 1.0, 1
        while m > 0 and vals[m - 1] > vals[m]:
            w = wts[m - 1] + wts[m]
            vals[m - 1] = (wts[m - 1] * vals[m - 1] + wts[m] * vals[m]) / w
            wts[m - 1] = w
            lens[m - 1] += lens[m]
            m -= 1
        m += 1
    return np.repeat(vals[:m], lens[:m])


def project_feasible(z: np.ndarray, lb: np.ndarray, ub: np.ndarray, n_theta: int,
                     s_lo: float, s_hi: float, snap: np.ndarray | float = 0.0) -> np.ndarray:
    r"""Exact Euclidean projection onto the parameter box and the ordered switch times.

    ``lb`` and ``ub`` are the parameter bounds (or the bounds of the whole of
    ``z``, switch-time part included, as :class:`FeasibleSet` prepares them).
    The parameters are clipped to ``[lb, ub]``; the switch times are projected
    onto :math:`\{s_{lo} \le s_1 \le \dots \le s_N \le s_{hi}\}` by isotonic
    regression followed by clipping, which is the exact projection onto that
    set (clipping preserves order, and the bounded isotonic problem decouples).
    The result satisfies every bound and ordering constraint with no rounding
    slack: clipping returns the bound itself and the pooled values are
    non-decreasing by construction.

    With ``snap > 0`` (a scalar or one value per component of ``z``), values
    within ``snap`` of a bound are set onto it and switch times within
    ``snap`` of their predecessor are set equal to it. Interior-point backends
    return points a hair inside an active constraint; snapping identifies the
    active set, so that bounds active at the optimum are hit exactly.
    """
    if lb.shape[0] == z.shape[0]:  # bounds of the whole of z, prepared by FeasibleSet
        zlb, zub = lb, ub
        lb, ub = lb[:n_theta], ub[:n_theta]
    else:
        zlb = np.concatenate((lb, [s_lo] * (z.size - n_theta)))
        zub = np.concatenate((ub, [s_hi] * (z.size - n_theta)))
    out = np.minimum(np.maximum(z, zlb), zub)
    s = out[n_theta:]
    if s.size > 1 and np.any(s[1:] < s[:-1]):
        s[:] = np.minimum(np.maximum(isotonic_projection(z[n_theta:]), s_lo), s_hi)
    if np.any(snap):
        snap = np.broadcast_to(np.asarray(snap, dtype=float), z.shape)
        th = out[:n_theta]
        sn = snap[:n_theta]
        th[:] = np.where(th - lb <= sn, lb, np.where(ub - th <= sn, ub, th))
        ss = snap[n_theta:]
        s[:] = np.where(s - s_lo <= ss, s_lo, np.where(s_hi - s <= ss, s_hi, s))
        for k in range(1, s.size):
            if s[k] - s[k - 1] <= ss[k]:
                s[k] = s[k - 1]
    if s.size > 1:
        s[:] = np.maximum.accumulate(s)
    return out


class FeasibleSet:
    """The parameter box and the ordered switch times, with the exact projection onto them.

    Parameters
    ----------
    lb, ub : ndarray
        Parameter bounds.
    n_switches : int
        ``N``.
    s_lo, s_hi : float
        Range of the relative switch times.
    """

    def __init__(self, lb: np.ndarray, ub: np.ndarray, n_switches: int, s_lo: float, s_hi: float):
        self.n_theta = lb.shape[0]
        self.s_lo, self.s_hi = float(s_lo), float(s_hi)
        self.zlb = np.concatenate((lb, np.full(n_switches, self.s_lo)))
        self.zub = np.concatenate((ub, np.full(n_switches, self.s_hi)))

    def project(self, z: np.ndarray, snap: np.ndarray | float = 0.0) -> np.ndarray:
        """:func:`project_feasible` onto this set."""
        return project_feasible(z, self.zlb, self.zub, self.n_theta, self.s_lo, self.s_hi, snap)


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
    """

    d: np.ndarray | None
    found: bool
    violation: float
    solver: str
    error: str
    time: float


class QPSubproblem:
    """The SQP's QP, built once per solve and updated at every iteration.

    Parameters
    ----------
    n_theta, n_switches : int
        Sizes of the parameter and switch-time blocks of ``z``.
    lb, ub : ndarray
        Parameter bounds.
    s_lo, s_hi : float
        Range of the relative switch times.
    A, b : ndarray, optional
        Further constraints ``A z <= b``.
    max_step : float
        Bound on every component of the step.
    """

    def __init__(self, n_theta: int, n_switches: int, lb: np.ndarray, ub: np.ndarray, s_lo: float,
                 s_hi: float, A: np.ndarray | None = None, b: np.ndarray | None = None,
                 max_step: float = 1e4):
        self.n_theta = n_theta
        self.n = n_theta + n_switches
        self.zlb = np.concatenate((lb, np.full(n_switches, s_lo)))
        self.zub = np.concatenate((ub, np.full(n_switches, s_hi)))
        self.max_step = float(max_step)
        rows = []
        for k in range(n_switches - 1):
            r = np.zeros(self.n)
            r[n_theta + k] = 1.0
            r[n_theta + k + 1] = -1.0
            rows.append(r)
        order = np.array(rows).reshape(-1, self.n)
        self.n_order = order.shape[0]
        if A is not None:
            A = np.asarray(A, dtype=float).reshape(-1, self.n)
            self.A = A
            self.b = np.asarray(b, dtype=float).reshape(-1)
            G = np.vstack((order, A))
        else:
            self.A = np.zeros((0, self.n))
            self.b = np.zeros(0)
            G = order
        self.G_dense = G if G.shape[0] else None
        self.G_sparse = sp.csc_matrix(G) if G.shape[0] else None

    def rhs(self, z: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """``h``, ``lb`` and ``ub`` of the step at the iterate ``z``."""
        h = None
        if self.G_dense is not None:
            s = z[self.n_theta :]
            parts = [s[1:] - s[:-1]] if self.n_order else []
            if self.A.shape[0]:
                parts.append(self.b - self.A @ z)
            h = np.concatenate(parts)
        lo = np.maximum(self.zlb - z, -self.max_step)
        hi = np.minimum(self.zub - z, self.max_step)
        return h, np.minimum(lo, 0.0), np.maximum(hi, 0.0)

    def violation(self, z: np.ndarray, d: np.ndarray, rhs=None) -> float:
        """Largest violation of the QP's constraints by the step ``d`` at ``z`` (``rhs``: precomputed)."""
        h, lo, hi = self.rhs(z) if rhs is None else rhs
        v = max(0.0, float(np.max(lo - d, initial=0.0)), float(np.max(d - hi, initial=0.0)))
        if h is not None:
            v = max(v, float(np.max(self.G_dense @ d - h, initial=0.0)))
        return v

    def solve(self, B: np.ndarray, g: np.ndarray, z: np.ndarray, solver: str,
              backend: QPBackend | None, options: Mapping[str, Any]) -> QPStep:
        """Solve the QP for the step at ``z``; never raises for a backend failure."""
        import time

        rhs = self.rhs(z)
        h, lo, hi = rhs
        sparse = backend is None and solver in qpsolvers.sparse_solvers and solver not in qpsolvers.dense_solvers
        P = sp.csc_matrix(B) if sparse else B
        G = (self.G_sparse if sparse else self.G_dense) if h is not None else None
        problem = qpsolvers.Problem(P, g, G, h, None, None, lo, hi)
        t = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if backend is None:
                    sol = qpsolvers.solve_problem(problem, solver=solver, **options)
                else:
                    sol = backend(problem)
        except Exception as exc:  # any backend failure is recovered by the SQP
            return QPStep(None, False, math.inf, solver, f"{type(exc).__name__}: {exc}",
                          time.perf_counter() - t)
        elapsed = time.perf_counter() - t
        x = getattr(sol, "x", None)
        if not getattr(sol, "found", x is not None) or x is None:
            return QPStep(None, False, math.inf, solver, "backend reported no solution", elapsed)
        d = np.asarray(x, dtype=float).reshape(-1)
        if d.shape != (self.n,) or not np.all(np.isfinite(d)):
            return QPStep(None, False, math.inf, solver, "backend returned a non-finite or misshapen point",
                          elapsed)
        return QPStep(d, True, self.violation(z, d, rhs), solver, "", elapsed)


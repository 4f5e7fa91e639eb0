r"""Hard constraints on the plan: linear ones on ``z`` and nonlinear ones on the trajectory.

The decision vector is :math:`z = (\theta_0..\theta_N, s_1..s_N)` with relative
switch times :math:`s_i = \tau_i - t_0`, so that constraints on switch times
do not move with the horizon. Declared on a problem with
``SwitchedProblem(..., constraints=[...])``:

Linear constraints (held exactly at every iterate the SQP accepts):

- :func:`dwell_time`: every interval lasts at least :math:`\delta`,
  :math:`\tau_{i+1} - \tau_i \ge \delta` (and :math:`\tau_1 - t_0 \ge \delta_{first}`,
  :math:`t_0 + \Delta - \tau_N \ge \delta_{last}`). Handled by the exact
  projection, like the ordering (the gaps shift the ordered chain).
- :func:`pinned`: :math:`\theta_{i,k} = v` (a bound with ``lower = upper``).
- :func:`shared`: :math:`\theta_{i,k} = \theta_{j,k}` for a set of intervals
  (projection onto equal values, exact).
- :func:`rate_limit`: :math:`|\theta_{i,k} - \theta_{i-1,k}| \le c_k`.
- :class:`LinearConstraint`: any :math:`l \le A z \le u`.

The last two are general rows of the QP. The QP enforces them with a margin
of ``1e-9 (1 + |bound|)``, and the SQP accepts a point only if ``A @ z``,
evaluated in floating point, satisfies every row; a backend point that does
not is pulled back towards the current (feasible) iterate until it does.

Nonlinear constraints, linearized in the QP (an elastic :math:`\ell_1` QP that
is always feasible) with an :math:`\ell_1` merit function for the line
search; their gradients come from adjoint sweeps of the same simulation:

- :class:`TerminalConstraint`: :math:`g(x(t_0 + \Delta), O) \le 0` (componentwise).
- :class:`PathConstraint`: :math:`c(x(t_k), \theta_{i(k)}, O) \le 0` at every grid
  node :math:`t_k` after :math:`t_0`, aggregated into one smooth constraint by the
  Kreisselmeier--Steinhauser function

  .. math::

      \mathrm{KS}_\rho(c) = c_{\max} + \frac{1}{\rho}\log\sum_{k,j}
      e^{\rho (c_{kj} - c_{\max})} \;\ge\; \max_{k,j} c_{kj},

  which is conservative by at most :math:`\log(\#\text{terms})/\rho`. The SQP
  works on the aggregate; the controller checks the plan it applies against
  the node values themselves (:func:`~sqpbmpc.mpc.nonlinear_violation`).
  Written for one node, the constraint is called node by node; with
  ``vectorized=True`` it receives all the nodes of a plan in one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ._validation import check_callable, finite_float, integer, non_negative_float, positive_float
from .derivatives import fd_jacobian, fd_row_jacobians
from .exceptions import ProblemDefinitionError

_PDE = ProblemDefinitionError

__all__ = [
    "LinearConstraint",
    "DwellTime",
    "Pinned",
    "Shared",
    "TerminalConstraint",
    "PathConstraint",
    "RateLimit",
    "ConstraintSet",
    "compile_constraints",
    "dwell_time",
    "pinned",
    "shared",
    "rate_limit",
    "linear_constraint",
]


@dataclass(frozen=True)
class LinearConstraint:
    """General linear rows ``lower <= A z <= upper`` on ``z = (theta, tau - t0)``.

    Attributes
    ----------
    A : ndarray, shape (m, dim z)
        Row matrix.
    lower, upper : ndarray, shape (m,)
        Bounds (``-inf``/``inf`` for one-sided rows).
    name : str
        Label for reports.
    """

    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    name: str = "linear"

    def __post_init__(self):
        try:
            A = np.atleast_2d(np.asarray(self.A, dtype=float))
            lo = np.broadcast_to(np.asarray(self.lower, dtype=float), (A.shape[0],)).copy()
            hi = np.broadcast_to(np.asarray(self.upper, dtype=float), (A.shape[0],)).copy()
        except (TypeError, ValueError) as exc:
            raise ProblemDefinitionError(f"constraint {self.name}: A must be a matrix of numbers and lower, upper "
                                         f"numbers or one per row ({exc})") from exc
        if not np.all(np.isfinite(A)):
            raise ProblemDefinitionError(f"constraint {self.name}: A must be finite")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise ProblemDefinitionError(f"constraint {self.name}: need lower <= upper (no NaN)")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)


def linear_constraint(A, b, name: str = "A z <= b") -> LinearConstraint:
    """The user constraint :math:`A z \\le b` on ``z = (theta, tau - t0)``."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    return LinearConstraint(A, np.full(A.shape[0], -np.inf), np.asarray(b, dtype=float), name)


@dataclass(frozen=True)
class DwellTime:
    """Every interval lasts at least ``min_interval`` (see :func:`dwell_time`).

    Raises
    ------
    ProblemDefinitionError
        If a length is not a finite number ``>= 0``.
    """

    min_interval: float
    first: float | None = None
    last: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "min_interval",
                           non_negative_float(self.min_interval, "dwell_time: min_interval", _PDE))
        for name in ("first", "last"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, non_negative_float(v, f"dwell_time: {name}", _PDE))


def dwell_time(min_interval: float, first: float | None = None, last: float | None = None) -> DwellTime:
    r"""Minimum dwell time: :math:`\tau_{i+1} - \tau_i \ge \delta` for every interval.

    Parameters
    ----------
    min_interval : float
        :math:`\delta \ge 0` for the intervals between two switches.
    first : float, optional
        Minimum of :math:`\tau_1 - t_0` (default ``min_interval``); the MPC's
        own first-interval minimum ``dt`` applies on top.
    last : float, optional
        Minimum of :math:`t_0 + \Delta - \tau_N` (default ``min_interval``).

    Raises
    ------
    ProblemDefinitionError
        If a length is not a finite number ``>= 0`` (checked here, not when the
        problem is built).
    """
    return DwellTime(min_interval, first, last)


@dataclass(frozen=True)
class Pinned:
    """``theta[interval][index] == value`` (see :func:`pinned`)."""

    interval: int
    index: int
    value: float

    def __post_init__(self):
        object.__setattr__(self, "interval", integer(self.interval, "pinned: interval", _PDE, minimum=0))
        object.__setattr__(self, "index", integer(self.index, "pinned: index", _PDE, minimum=0))
        object.__setattr__(self, "value", finite_float(self.value, "pinned: value", _PDE))


def pinned(interval: int, index: int, value: float) -> Pinned:
    r"""Pin a parameter: :math:`\theta_{i,k} = v`, enforced as the bounds :math:`v \le \theta_{i,k} \le v`."""
    return Pinned(interval, index, value)


@dataclass(frozen=True)
class Shared:
    """``theta[i][index]`` equal for every ``i`` in ``intervals`` (see :func:`shared`)."""

    index: int
    intervals: tuple

    def __post_init__(self):
        object.__setattr__(self, "index", integer(self.index, "shared: index", _PDE, minimum=0))
        try:
            its = tuple(self.intervals)
        except TypeError as exc:
            raise ProblemDefinitionError(f"shared: intervals must be a sequence of interval indices, "
                                         f"got {self.intervals!r}") from exc
        object.__setattr__(self, "intervals",
                           tuple(integer(i, f"shared: intervals[{k}]", _PDE, minimum=0) for k, i in enumerate(its)))


def shared(index: int, intervals: Sequence[int] | None = None) -> Shared:
    r"""Share a parameter between intervals: :math:`\theta_{i,k} = \theta_{j,k}` for all listed ``i, j``.

    Parameters
    ----------
    index : int
        Parameter index ``k``.
    intervals : sequence of int, optional
        The intervals that share it (default: all).
    """
    return Shared(index, tuple(intervals) if intervals is not None else ())


@dataclass(frozen=True)
class RateLimit:
    """``|theta[i][index] - theta[i-1][index]| <= max_change`` (see :func:`rate_limit`)."""

    index: int
    max_change: float

    def __post_init__(self):
        object.__setattr__(self, "index", integer(self.index, "rate_limit: index", _PDE, minimum=0))
        object.__setattr__(self, "max_change",
                           non_negative_float(self.max_change, "rate_limit: max_change", _PDE, allow_inf=True))


def rate_limit(index: int, max_change: float) -> RateLimit:
    r"""Bound the change of a parameter between consecutive behaviors, :math:`|\theta_{i,k} - \theta_{i-1,k}| \le c`."""
    return RateLimit(index, max_change)


@dataclass(frozen=True)
class TerminalConstraint:
    """A terminal constraint :math:`g(x(t_0 + \\Delta), O) \\le 0` (componentwise).

    Attributes
    ----------
    fun : callable
        ``g(x, env) -> float or ndarray (m,)``.
    grad : callable or None
        ``(x, env) -> ndarray (m, n)`` (or ``(n,)`` for a scalar ``g``); central
        differences when omitted.
    name : str
        Label.
    """

    fun: Callable
    grad: Callable | None = None
    name: str = "terminal"

    def __post_init__(self):
        check_callable(self.fun, f"terminal constraint {self.name}: fun", _PDE)
        check_callable(self.grad, f"terminal constraint {self.name}: grad", _PDE, optional=True)

    def values(self, x, env) -> np.ndarray:
        """The constraint values ``g(x, env)``, shape ``(m,)``."""
        return np.atleast_1d(np.asarray(self.fun(x, env), dtype=float))

    def jacobian(self, x, env) -> np.ndarray:
        """The Jacobian ``dg/dx`` at ``x``, shape ``(m, n)``: ``grad`` if given, else central differences."""
        if self.grad is not None:
            return np.atleast_2d(np.asarray(self.grad(x, env), dtype=float))
        return fd_jacobian(lambda y: self.values(y, env), x)


@dataclass(frozen=True)
class PathConstraint:
    """A path constraint :math:`c(x(t_k), \\theta, O) \\le 0` at the grid nodes, KS-aggregated.

    Attributes
    ----------
    fun : callable
        ``c(x, theta, env) -> float or ndarray (m,)``; with ``vectorized``,
        ``c(X, Theta, env) -> ndarray (K,) or (K, m)`` for the ``K`` nodes of a
        plan at once (row ``k`` of ``X`` a node's state, of ``Theta`` the
        parameters of its interval).
    grad_x : callable or None
        ``(x, theta, env) -> ndarray (m, n)`` (vectorized: ``(K, m, n)``);
        central differences when omitted.
    grad_params : callable or None
        ``(x, theta, env) -> ndarray (m, p)`` (vectorized: ``(K, m, p)``);
        central differences when omitted.
    rho : float
        KS aggregation sharpness :math:`\\rho` (in the units of ``1 / c``).
    name : str
        Label.
    vectorized : bool, default False
        Whether the functions take all nodes at once: one call per plan
        instead of one per node, which is much faster for constraints written
        with array operations. Needs every interval to have the same number
        of parameters.
    """

    fun: Callable
    grad_x: Callable | None = None
    grad_params: Callable | None = None
    rho: float = 50.0
    name: str = "path"
    vectorized: bool = False

    def __post_init__(self):
        check_callable(self.fun, f"path constraint {self.name}: fun", _PDE)
        check_callable(self.grad_x, f"path constraint {self.name}: grad_x", _PDE, optional=True)
        check_callable(self.grad_params, f"path constraint {self.name}: grad_params", _PDE, optional=True)
        positive_float(self.rho, f"path constraint {self.name}: rho", _PDE)

    # One node: (x, theta) -> values (m,), Jacobians (m, n) and (m, p).
    def values(self, x, theta, env) -> np.ndarray:
        """The constraint values ``c(x, theta, env)`` at one node, shape ``(m,)``."""
        if self.vectorized:
            return self.node_values(np.atleast_2d(x), [theta], np.zeros(1, dtype=np.int64), env)[0]
        return np.atleast_1d(np.asarray(self.fun(x, theta, env), dtype=float))

    def jac_x(self, x, theta, env) -> np.ndarray:
        """The Jacobian ``dc/dx`` at one node, shape ``(m, n)``: ``grad_x`` if given, else central differences."""
        if self.vectorized:
            return self.node_jacobians(np.atleast_2d(x), [theta], np.zeros(1, dtype=np.int64), env)[0][0]
        if self.grad_x is not None:
            return np.atleast_2d(np.asarray(self.grad_x(x, theta, env), dtype=float))
        return fd_jacobian(lambda y: self.values(y, theta, env), x)

    def jac_params(self, x, theta, env) -> np.ndarray:
        """The Jacobian ``dc/dtheta`` at one node, shape ``(m, p)``: ``grad_params`` if given, else differences."""
        if self.vectorized:
            return self.node_jacobians(np.atleast_2d(x), [theta], np.zeros(1, dtype=np.int64), env)[1][0][0]
        if self.grad_params is not None:
            return np.atleast_2d(np.asarray(self.grad_params(x, theta, env), dtype=float)).reshape(-1, theta.size)
        return fd_jacobian(lambda p: self.values(x, p, env), theta)

    # All nodes of a plan: X (K, n), node k in interval interval[k] with parameters thetas[interval[k]].
    def node_values(self, X, thetas, interval, env) -> np.ndarray:
        """The values at ``K`` nodes, shape ``(K, m)``."""
        K = X.shape[0]
        if self.vectorized:
            return np.asarray(self.fun(X, np.asarray(thetas, dtype=float)[interval], env), dtype=float).reshape(K, -1)
        return np.array([self.values(X[k], thetas[interval[k]], env) for k in range(K)]).reshape(K, -1)

    def node_jacobians(self, X, thetas, interval, env) -> tuple[np.ndarray, list]:
        """The Jacobians at ``K`` nodes: ``dc/dx`` and, per interval, ``dc/dtheta_i``.

        ``dc/dx`` has shape ``(K, m, n)``; the list holds, per interval ``i``,
        the ``dc/dtheta_i`` of its nodes, shape ``(K_i, m, p_i)``.
        """
        K, n = X.shape
        if self.vectorized:
            Th = np.asarray(thetas, dtype=float)[interval]
            if self.grad_x is not None:
                Jx = np.asarray(self.grad_x(X, Th, env), dtype=float).reshape(K, -1, n)
            else:
                Jx = fd_row_jacobians(lambda Y: self.fun(Y, Th, env), X)
            if self.grad_params is not None:
                Jp = np.asarray(self.grad_params(X, Th, env), dtype=float).reshape(K, Jx.shape[1], Th.shape[1])
            else:
                Jp = fd_row_jacobians(lambda P: self.fun(X, P, env), Th)
            return Jx, [Jp[interval == i] for i in range(len(thetas))]
        Jx = np.array([self.jac_x(X[k], thetas[interval[k]], env) for k in range(K)]).reshape(K, -1, n)
        Jps = [np.array([self.jac_params(X[k], th, env) for k in np.nonzero(interval == i)[0]]).reshape(
            -1, Jx.shape[1], th.shape[0]) for i, th in enumerate(thetas)]
        return Jx, Jps


@dataclass(frozen=True)
class ConstraintSet:
    """A problem's constraints, sorted by how the SQP enforces them.

    Attributes
    ----------
    lower, upper : ndarray
        Parameter bounds with pinned parameters applied.
    groups : tuple of int arrays
        Positions in ``z`` of parameters that must be equal.
    min_lengths : ndarray, shape (N + 1,)
        Minimum length of every interval (dwell times).
    A, row_lower, row_upper : ndarray
        General rows ``row_lower <= A z <= row_upper`` (rate limits and user rows).
    nonlinear : tuple
        :class:`TerminalConstraint` and :class:`PathConstraint` objects.
    """

    lower: np.ndarray
    upper: np.ndarray
    groups: tuple
    min_lengths: np.ndarray
    A: np.ndarray
    row_lower: np.ndarray
    row_upper: np.ndarray
    nonlinear: tuple

    @property
    def n_rows(self) -> int:
        """Number of general linear rows."""
        return self.A.shape[0]

    def row_violation(self, z: np.ndarray) -> float:
        """Largest violation of the general rows at ``z`` (0 when all hold in floating point)."""
        if not self.n_rows:
            return 0.0
        Az = self.A @ z
        return float(max(0.0, np.max(Az - self.row_upper), np.max(self.row_lower - Az)))


def _position(layout, interval: int, index: int, what: str) -> int:
    if not (0 <= interval < layout.n_intervals):
        raise ProblemDefinitionError(f"{what}: interval {interval} is not in 0..{layout.n_intervals - 1}")
    if not (0 <= index < layout.n_params[interval]):
        raise ProblemDefinitionError(
            f"{what}: interval {interval} has {layout.n_params[interval]} parameters, no index {index}")
    return int(layout.offsets[interval]) + index


def compile_constraints(constraints, layout, lower: np.ndarray, upper: np.ndarray, horizon: float) -> ConstraintSet:
    """Sort a problem's constraint declarations and check that they can be met.

    Raises
    ------
    ProblemDefinitionError
        For a malformed constraint, or a constraint set that no plan satisfies
        (checked by a linear program over the bounds, the ordering, the dwell
        times and the general rows).
    """
    lb, ub = np.array(lower, dtype=float), np.array(upper, dtype=float)
    N, size = layout.n_switches, layout.size
    gaps = np.zeros(N + 1)
    groups, rows, lo, hi, nonlinear = [], [], [], [], []
    for c in constraints:
        if isinstance(c, DwellTime):
            d = c.min_interval  # finite and >= 0 (checked by DwellTime)
            first = d if c.first is None else c.first
            last = d if c.last is None else c.last
            new = np.full(N + 1, d)
            new[0], new[-1] = first, last
            if N == 0:
                new[:] = 0.0
            gaps = np.maximum(gaps, new)
        elif isinstance(c, Pinned):
            j = _position(layout, c.interval, c.index, "pinned")
            if not (lb[j] <= c.value <= ub[j]):
                raise ProblemDefinitionError(
                    f"pinned: value {c.value} of theta[{c.interval}][{c.index}] "
                    f"is outside its bounds [{lb[j]}, {ub[j]}]")
            lb[j] = ub[j] = c.value
        elif isinstance(c, Shared):
            its = c.intervals or tuple(range(layout.n_intervals))
            groups.append(np.array([_position(layout, i, c.index, "shared") for i in its], dtype=np.int64))
        elif isinstance(c, RateLimit):
            for i in range(1, layout.n_intervals):
                r = np.zeros(size)
                r[_position(layout, i, c.index, "rate_limit")] = 1.0
                r[_position(layout, i - 1, c.index, "rate_limit")] = -1.0
                rows.append(r)
                lo.append(-c.max_change)
                hi.append(c.max_change)
        elif isinstance(c, LinearConstraint):
            if c.A.shape[1] != size:
                raise ProblemDefinitionError(
                    f"constraint {c.name}: A has {c.A.shape[1]} columns; z has {size} entries")
            rows.extend(c.A)
            lo.extend(c.lower)
            hi.extend(c.upper)
        elif isinstance(c, (TerminalConstraint, PathConstraint)):
            if isinstance(c, PathConstraint) and c.vectorized and len(set(layout.n_params)) > 1:
                raise ProblemDefinitionError(
                    f"path constraint {c.name}: vectorized functions need every interval to have the same "
                    f"number of parameters, got {list(layout.n_params)}")
            nonlinear.append(c)
        else:
            raise ProblemDefinitionError(f"unknown constraint {c!r}")
    if gaps.sum() > horizon * (1 + 1e-12):
        raise ProblemDefinitionError(
            f"infeasible constraints: the dwell times {gaps.tolist()} add up to {gaps.sum():.6g}, more than "
            f"the horizon {horizon:.6g}")
    for g in groups:
        if lb[g].max() > ub[g].min():
            raise ProblemDefinitionError(f"infeasible constraints: shared parameters {g.tolist()} have disjoint bounds")
    A = np.array(rows, dtype=float).reshape(len(rows), size)
    cs = ConstraintSet(lb, ub, tuple(groups), gaps, A, np.array(lo, dtype=float), np.array(hi, dtype=float),
                       tuple(nonlinear))
    if A.shape[0] or groups:
        _check_feasible(cs, layout, horizon)
    return cs


def _check_feasible(cs: ConstraintSet, layout, horizon: float, s_lo: float = 0.0) -> None:
    """Raise unless a linear program finds a ``z`` meeting the bounds, order, dwell times, groups and rows."""
    from scipy.optimize import linprog

    nt, N, size = layout.n_theta, layout.n_switches, layout.size
    A_ub, b_ub, A_eq, b_eq = [], [], [], []
    gaps = cs.min_lengths.copy()
    if N:
        gaps[0] = max(gaps[0], s_lo)
    for i in range(N):  # s_{i} - s_{i+1} <= -gap_i   (s_0 = 0)
        r = np.zeros(size)
        r[nt + i] = -1.0
        if i:
            r[nt + i - 1] = 1.0
        A_ub.append(r)
        b_ub.append(-gaps[i])
    if N:
        r = np.zeros(size)
        r[nt + N - 1] = 1.0
        A_ub.append(r)
        b_ub.append(horizon - gaps[-1])
    for g in cs.groups:
        for j in g[1:]:
            r = np.zeros(size)
            r[g[0]], r[j] = 1.0, -1.0
            A_eq.append(r)
            b_eq.append(0.0)
    for r, lo, u in zip(cs.A, cs.row_lower, cs.row_upper):
        if np.isfinite(u):
            A_ub.append(r)
            b_ub.append(u)
        if np.isfinite(lo):
            A_ub.append(-r)
            b_ub.append(-lo)
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(b) else b)
              for a, b in zip(cs.lower, cs.upper)] + [(0.0, horizon)] * N
    res = linprog(np.zeros(size), A_ub=np.array(A_ub).reshape(-1, size) if A_ub else None,
                  b_ub=np.array(b_ub) if b_ub else None, A_eq=np.array(A_eq) if A_eq else None,
                  b_eq=np.array(b_eq) if b_eq else None, bounds=bounds, method="highs")
    if res.status == 2:
        raise ProblemDefinitionError("infeasible constraints: no plan satisfies the bounds, the ordering, the "
                                     "dwell times and the linear constraints together")

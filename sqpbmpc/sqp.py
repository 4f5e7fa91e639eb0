r"""The SQP over :math:`z = (\theta_0..\theta_N, \tau_1..\tau_N)`: one MPC step.

Each iteration

1. simulates forward and sweeps the adjoint backward: :math:`J(z)`, :math:`g = \nabla J(z)`;
2. solves the convex QP of :mod:`sqpbmpc.qp` for the step :math:`d` with the
   damped BFGS matrix :math:`B`, and projects :math:`z + d` exactly onto the
   feasible set;
3. backtracks along :math:`d` until the Armijo condition
   :math:`J(z + \alpha d) \le J(z) + c_1 \alpha\, g^T d` holds (a non-finite
   trial cost is a rejected step); the iterates stay feasible because the
   feasible set is convex;
4. updates :math:`B` by damped BFGS (:mod:`sqpbmpc.hessian`).

It stops when the projected-gradient norm

.. math::

    \chi(z) = \| P_\Omega(z - g) - z \|_\infty

(zero exactly at a KKT point of the bound- and order-constrained problem)
falls below ``tol``, on a small step, or on the iteration or wall-time
budget, and returns the best feasible iterate with a status saying why.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from .adjoint import nonlinear_constraints
from .exceptions import InvalidArgumentError, SimulationError
from .hessian import DampedBFGS
from .options import SQPOptions
from .problem import SwitchedProblem
from .result import STATUS_MESSAGES, SQPResult, SQPStatus
from .qp import DEFAULT_QP_SOLVER, TIME_LIMIT_OPTION, QPSubproblem, available_qp_solvers, resolve_backend, tolerance_options

__all__ = ["solve_sqp", "SQPOptimizer"]

@dataclass
class _Counters:
    nfev: int = 0
    njev: int = 0
    t_sim: float = 0.0
    t_adj: float = 0.0
    t_qp: float = 0.0
    qp_solves: int = 0
    qp_failures: int = 0
    max_violation: float = 0.0
    fallbacks: list = field(default_factory=list)


def solve_sqp(
    problem: SwitchedProblem,
    x0,
    t0: float,
    theta0,
    tau0,
    env: Any = None,
    qp_solver: str | Callable = DEFAULT_QP_SOLVER,
    options: SQPOptions | None = None,
    *,
    hessian: np.ndarray | SQPResult | None = None,
    callback: Callable[[SQPResult], None] | None = None,
    min_first_interval: float = 0.0,
) -> SQPResult:
    r"""Optimize the parameters and switch times of a plan by SQP.

    Parameters
    ----------
    problem : SwitchedProblem
        The switched problem.
    x0 : array_like
        State at the start of the horizon.
    t0 : float
        Start of the horizon.
    theta0 : sequence of N + 1 array_like
        Initial parameters (clipped into the bounds if outside).
    tau0 : array_like, shape (N,)
        Initial absolute switch times (projected onto the ordered set if needed).
    env : object, optional
        Environment data :math:`O(t_0)`, frozen during the solve.
    qp_solver : str or callable, default :data:`~sqpbmpc.qp.DEFAULT_QP_SOLVER` ("daqp")
        A name in :data:`qpsolvers.available_solvers`, or a callable
        ``backend(problem: qpsolvers.Problem) -> qpsolvers.Solution``.
    options : SQPOptions, optional
        Settings.
    hessian : ndarray or SQPResult, optional
        Initial BFGS matrix (warm start), or a previous result whose matrix to use.
    callback : callable, optional
        ``callback(intermediate_result)`` after every iteration with an
        :class:`SQPResult` of the current iterate; raising :class:`StopIteration`
        stops cleanly (status 4).
    min_first_interval : float, default 0
        Lower bound on :math:`\tau_1 - t_0`, so that the behavior applied now
        runs for at least this long.

    Returns
    -------
    SQPResult
        The best feasible plan found, with the reason for stopping.

    Raises
    ------
    InvalidArgumentError, ProblemDefinitionError
        For invalid inputs (shapes, non-finite values, unknown options).
    UnknownSolverError
        For a backend name that is not installed.
    """
    t_start = time.perf_counter()
    options = SQPOptions() if options is None else options
    if not isinstance(options, SQPOptions):
        raise InvalidArgumentError(f"options must be an SQPOptions, not {type(options).__name__}")
    if not isinstance(problem, SwitchedProblem):
        raise InvalidArgumentError(f"problem must be a SwitchedProblem, not {type(problem).__name__}")
    solver, backend = resolve_backend(qp_solver)
    t0 = problem._validate_t0(t0)
    x0 = problem.validate_state(x0)
    lay = problem.layout
    nt, N, H = lay.n_theta, lay.n_switches, problem.horizon
    try:
        min_first_interval = float(min_first_interval)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"min_first_interval must be a number, got {min_first_interval!r}") from exc
    if not (0.0 <= min_first_interval <= H):
        raise InvalidArgumentError(f"min_first_interval must lie in [0, horizon = {H}], got {min_first_interval}")
    s_lo = min_first_interval if N else 0.0
    theta_flat = problem.validate_theta(theta0)
    try:
        tau_arr = np.atleast_1d(np.asarray(tau0, dtype=float)) if N else np.zeros(0)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"tau0 must be {N} finite switch times, got {tau0!r}") from exc
    if tau_arr.shape != (N,) or not np.all(np.isfinite(tau_arr)):
        raise InvalidArgumentError(f"tau0 must be {N} finite switch times, got {tau0!r}")
    feasible = problem.feasible_set(s_lo)
    cons = problem.constraints
    has_rows = cons.n_rows > 0
    z = feasible.project(np.concatenate((theta_flat, tau_arr - t0)))
    n = z.size

    if isinstance(hessian, SQPResult):
        hessian = hessian.hessian
    if callback is not None and not callable(callback):
        raise InvalidArgumentError(f"callback must be callable, got {type(callback).__name__}")
    if hessian is not None:
        try:
            hessian = np.asarray(hessian, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(f"hessian must be a finite ({n}, {n}) matrix") from exc
        if hessian.shape != (n, n) or not np.all(np.isfinite(hessian)):
            raise InvalidArgumentError(f"hessian must be a finite ({n}, {n}) matrix")
    bfgs = DampedBFGS(problem.variable_scale, eta=options.bfgs_damping,
                      max_condition=options.bfgs_max_condition, B=hessian)
    chain = [(solver, backend)] + [(f, None) for f in options.qp_fallbacks
                                   if f != solver and f in available_qp_solvers()]
    qp_opts = {name: {**tolerance_options(name, options.qp_tol), **options.qp_options}
               if name == solver else tolerance_options(name, options.qp_tol) for name, _ in chain}
    cnt = _Counters()
    scale = problem.variable_scale
    snap = options.active_tol * scale
    viol_tol = options.qp_violation_tol * float(np.max(scale, initial=1.0))
    nonlinear = bool(cons.nonlinear)

    def evaluate(w, grad):
        ev = problem.evaluate(x0, t0, w, env, gradient=grad)
        cnt.nfev += 1
        cnt.njev += int(grad)
        cnt.t_sim += ev.time_forward
        cnt.t_adj += ev.time_backward
        return ev

    def gradient_of(ev):
        """The gradient of an evaluated point, from its stored forward sweep."""
        ev = ev.with_gradient()
        cnt.njev += 1
        cnt.t_adj += ev.time_backward
        return ev

    no_constraints = (np.zeros(0), np.zeros((0, n)))

    def constraints_at(ev, jac):
        if not nonlinear:
            return no_constraints
        t = time.perf_counter()
        h, Jh = nonlinear_constraints(ev, jacobian=jac)
        cnt.t_adj += time.perf_counter() - t
        return h, Jh

    def project(w, snap_active=False):
        return feasible.project(w, snap if snap_active else 0.0)

    def admissible(w):
        """Exactly feasible for the simple set (by construction) and for the general rows."""
        return not has_rows or cons.row_violation(w) == 0.0

    def chi(w, g):
        return float(np.abs(project(w - g) - w).max()) if w.size else 0.0

    stationarity = [math.inf]  # the last measure: chi, or the scaled QP step with general constraints
    h_now = [np.zeros(0)]

    def result(w, ev, status, nit, note=""):
        th = lay.unpack_theta(w)
        tau = t0 + w[nt:]
        msg = STATUS_MESSAGES[status] + (f"; {note}" if note else "")
        g = ev.grad if ev is not None and ev.grad is not None else np.full(n, np.nan)
        if ev is None:
            kkt = math.inf
        elif has_rows or nonlinear:
            kkt = stationarity[0]
        else:
            kkt = chi(w, g)
        return SQPResult(
            theta=th, tau=tau, fun=ev.fun if ev is not None else math.nan,
            x=np.concatenate((w[:nt], tau)), jac=g, success=status in (0, 1, 7), status=status,
            message=msg, nit=nit, nfev=cnt.nfev, njev=cnt.njev, kkt_residual=kkt,
            max_qp_violation=cnt.max_violation, qp_failures=cnt.qp_failures, qp_solves=cnt.qp_solves,
            fallbacks=list(cnt.fallbacks), hessian=bfgs.B.copy(), time_simulation=cnt.t_sim,
            time_adjoint=cnt.t_adj, time_qp=cnt.t_qp, time_total=time.perf_counter() - t_start,
            trajectory=ev.trajectory if ev is not None else None, z=w.copy(),
            constraint_violation=(max(0.0, float(h_now[0].max())) if h_now[0].size else 0.0) if ev is not None
            else math.inf,
        )

    if has_rows and not admissible(z):
        z = _restore_rows(z, feasible, cons, chain, qp_opts, cnt, project, options.max_step)
        if z is None:
            z = feasible.project(np.concatenate((theta_flat, tau_arr - t0)))
            return result(z, None, 8, 0, "no QP backend found a plan that meets the linear constraints")
    try:
        ev = evaluate(z, True)
        h, Jh = constraints_at(ev, True)
    except SimulationError as exc:
        return result(z, None, 6, 0, str(exc))
    h_now[0] = h
    qp = QPSubproblem.on(feasible, cons.A, cons.row_lower, cons.row_upper, n_nonlinear=h.size,
                         max_step=options.max_step)
    mu = options.penalty * max(1.0, abs(ev.fun))

    def merit(e, hv):
        return e.fun + mu * float(np.maximum(hv, 0.0).sum()) if hv.size else e.fun

    notes: list[str] = []
    status = 2
    nit = 0
    if n == 0:  # nothing to optimize: the plan is fixed
        return result(z, ev, 0, 0, "the problem has no decision variables")
    while nit < options.max_iter:
        g = ev.grad
        if not (has_rows or nonlinear):
            stationarity[0] = chi(z, g)
            if stationarity[0] <= options.tol:
                status = 0
                break
        if time.perf_counter() - t_start >= options.max_time:
            status = 3
            break
        step_qp = _qp_step(qp, bfgs.B, g, z, chain, qp_opts, cnt, viol_tol, t_start + options.max_time,
                           h, Jh, mu)
        d = lam = None
        if step_qp is not None:
            d = project(z + step_qp.d, snap_active=True) - z
            lam = step_qp.multipliers
            if has_rows and not admissible(z + d):
                d = _pull_back(z, d, project, admissible)
            if has_rows or nonlinear:
                stationarity[0] = float(np.max(np.abs(d) / scale, initial=0.0))
                if stationarity[0] <= options.tol and np.max(h, initial=0.0) <= options.constraint_tol:
                    status = 0
                    break
            if nonlinear:
                if lam is not None and lam.size:
                    mu = max(mu, 1.5 * float(np.max(lam)))
                if np.max(step_qp.slack, initial=0.0) > options.constraint_tol and mu < options.max_penalty:
                    mu = min(10.0 * mu, options.max_penalty)  # the linearization cannot be met: weigh it more
        phi0 = merit(ev, h)
        accepted = None
        if d is not None:
            slope = float(g @ d)
            if nonlinear:  # the l1 penalty's predicted change along d
                slope -= mu * float(np.maximum(h, 0.0).sum() - np.maximum(h + Jh @ d, 0.0).sum())
            if slope < 0.0:
                accepted = _line_search(evaluate, project, admissible, z, phi0, slope, d, options, t_start,
                                        (lambda e: constraints_at(e, False)[0]) if nonlinear else None, merit)
        if accepted is None and time.perf_counter() - t_start >= options.max_time:
            status = 3  # a QP call or the line search ran out of time: no further attempt
            break
        if accepted is None and nonlinear and np.max(h, initial=0.0) > options.constraint_tol:
            # Feasibility restoration: a step that only reduces the linearized violation,
            # accepted on any sufficient decrease of the violation itself.
            accepted = _restoration(qp, bfgs.B, z, h, Jh, chain, qp_opts, cnt, viol_tol, project, admissible,
                                    has_rows, evaluate, lambda e: constraints_at(e, False)[0], options, t_start)
            if accepted is not None:
                cnt.fallbacks.append("restoration")
        if accepted is None:
            if has_rows or nonlinear:
                status = 5  # no safe first-order fallback exists with general constraints
                break
            # The QP step failed or gave no decrease: reset the curvature and try a
            # projected-gradient step, the safe first-order fallback.
            bfgs.reset()
            d = project(z - g / np.diag(bfgs.B)) - z
            if g @ d < 0.0:
                accepted = _line_search(evaluate, project, admissible, z, phi0, float(g @ d), d, options,
                                        t_start, None, merit)
            if accepted is None:
                status = 5
                break
            cnt.fallbacks.append("gradient")
        alpha, z_new, ev_new = accepted
        try:
            ev_new = gradient_of(ev_new)
            h_new, Jh_new = constraints_at(ev_new, True)
        except SimulationError:  # a non-finite adjoint at an accepted point
            status = 5
            break
        step = z_new - z
        y = ev_new.grad - g
        if nonlinear and lam is not None:
            y = y + (Jh_new - Jh).T @ lam  # the change of the Lagrangian's gradient
        bfgs.update(step, y)
        f_old = phi0
        z, ev, h, Jh = z_new, ev_new, h_new, Jh_new
        h_now[0] = h
        nit += 1
        if callback is not None:
            try:
                callback(result(z, ev, -1, nit))
            except StopIteration:
                status = 4
                break
        if np.abs(step).max() <= options.step_tol:
            status = 1
            break
        if (options.ftol > 0.0 and f_old - merit(ev, h) <= options.ftol * max(1.0, abs(ev.fun))
                and np.max(h, initial=0.0) <= options.constraint_tol):
            status = 7
            break
    else:
        if not (has_rows or nonlinear) and chi(z, ev.grad) <= options.tol:
            status = 0
    if cnt.qp_failures:
        notes.append(f"{cnt.qp_failures} of {cnt.qp_solves} QP solves failed and were recovered")
    if nonlinear and np.max(h, initial=0.0) > options.constraint_tol:
        notes.append(f"nonlinear constraints violated by {float(np.max(h)):.3g}")
    return result(z, ev, status, nit, "; ".join(notes))


@dataclass(frozen=True)
class SQPOptimizer:
    """:func:`solve_sqp` with a fixed QP backend: the default optimizer of :class:`~sqpbmpc.MPCController`.

    Parameters
    ----------
    qp_solver : str or callable, default :data:`~sqpbmpc.qp.DEFAULT_QP_SOLVER`
        The QP backend, as for :func:`solve_sqp`.
    """

    qp_solver: str | Callable = DEFAULT_QP_SOLVER

    def __call__(self, problem: SwitchedProblem, x0, t0: float, theta0, tau0, env: Any = None, *,
                 options: SQPOptions | None = None, hessian: np.ndarray | SQPResult | None = None,
                 min_first_interval: float = 0.0) -> SQPResult:
        """``solve_sqp(problem, x0, t0, theta0, tau0, env, self.qp_solver, options, ...)``."""
        return solve_sqp(problem, x0, t0, theta0, tau0, env, self.qp_solver, options, hessian=hessian,
                         min_first_interval=min_first_interval)


def _restoration(qp, B, z, h, Jh, chain, qp_opts, cnt, viol_tol, project, admissible, has_rows, evaluate,
                 constraint_values, options, t_start):
    """A step on the constraint violation alone (cost ignored), or None."""
    step = _qp_step(qp, B, np.zeros(z.size), z, chain, qp_opts, cnt, viol_tol, t_start + options.max_time,
                    h, Jh, 1.0)
    if step is None:
        return None
    d = project(z + step.d) - z
    if has_rows and not admissible(z + d):
        d = _pull_back(z, d, project, admissible)
    v0 = float(np.sum(np.maximum(h, 0.0)))
    slope = -(v0 - float(np.sum(np.maximum(h + Jh @ d, 0.0))))
    if not slope < 0.0:
        return None
    return _line_search(evaluate, project, admissible, z, v0, slope, d, options, t_start, constraint_values,
                        lambda e, hv: float(np.sum(np.maximum(hv, 0.0))))


def _pull_back(z, d, project, admissible):
    """Shorten a step until the general rows hold exactly (the iterate ``z`` satisfies them)."""
    alpha = 1.0
    for _ in range(60):
        alpha *= 0.5
        w = project(z + alpha * d)
        if admissible(w):
            return w - z
    return np.zeros_like(d)


def _restore_rows(z, feasible, cons, chain, qp_opts, cnt, project, max_step):
    """The nearest point that meets the general rows exactly (a projection QP), or None."""
    qp = QPSubproblem(feasible, cons.A, cons.row_lower, cons.row_upper, max_step=max_step)
    eye = np.eye(z.size)
    for name, backend in chain:
        step = qp.solve(eye, np.zeros(z.size), z, name, backend, qp_opts[name])
        cnt.qp_solves += 1
        cnt.t_qp += step.time
        if step.found:
            w = project(z + step.d)
            if cons.row_violation(w) == 0.0:
                return w
        cnt.qp_failures += 1
    return None


def _qp_step(qp, B, g, z, chain, qp_opts, cnt, viol_tol, deadline=math.inf, h=None, Jh=None, penalty=0.0):
    """The step of the first backend of the chain that succeeds (a :class:`QPStep`), or None.

    A backend point that violates the QP's constraints by more than ``viol_tol``
    counts as a failure (its violation is still recorded). A running backend is
    never interrupted, but backends with a time limit of their own
    (:data:`~sqpbmpc.qp.TIME_LIMIT_OPTION`) get the time left before
    ``deadline`` (a ``time.perf_counter()`` value), and once it has passed no
    further backend of the chain is tried.
    """
    for k, (name, backend) in enumerate(chain):
        opts = qp_opts[name]
        if backend is None and name in TIME_LIMIT_OPTION and math.isfinite(deadline):
            opts = {**opts, TIME_LIMIT_OPTION[name]: max(deadline - time.perf_counter(), 1e-6)}
        step = qp.solve(B, g, z, name, backend, opts, h, Jh, penalty)
        cnt.qp_solves += 1
        cnt.t_qp += step.time
        if step.found:
            cnt.max_violation = max(cnt.max_violation, step.violation)
        if step.found and step.violation <= viol_tol:
            if k:
                cnt.fallbacks.append(name)
            return step
        cnt.qp_failures += 1
        if time.perf_counter() >= deadline:
            break
    return None


def _line_search(evaluate, project, admissible, z, phi0, slope, d, options, t_start, constraint_values, merit):
    r"""Backtracking Armijo search on the merit function along ``d``.

    The merit is the cost plus :math:`\mu \sum_j \max(0, h_j)` (just the cost
    without nonlinear constraints); ``slope`` is its directional derivative
    predicted by the QP. A trial that cannot be simulated, or that violates a
    general linear row in floating point, is a rejected step. Trial points are
    projected again, so that rounding in ``z + alpha d`` cannot move them off
    the feasible set by an ulp. Returns ``(alpha, point, evaluation)`` for the
    accepted point (whose gradient the caller adds from the stored forward
    sweep), or ``None``.
    """
    alpha = 1.0
    for _ in range(options.max_backtracks + 1):
        trial = project(z + alpha * d)
        phi, ev = math.inf, None
        if admissible(trial):
            try:
                ev = evaluate(trial, False)
                hv = constraint_values(ev) if constraint_values is not None else np.zeros(0)
                phi = merit(ev, hv)
            except SimulationError:
                phi = math.inf
        if phi <= phi0 + options.armijo * alpha * slope:
            return alpha, trial, ev
        if time.perf_counter() - t_start >= options.max_time:
            return None
        alpha *= options.backtrack
    return None

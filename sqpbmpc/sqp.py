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
4. updates :math:`B` by damped BFGS (:mod:`sqpbmpc.hessian`), or, with
   ``SQPOptions(hessian="exact")``, sets it before each QP to the convexified
   central-difference Hessian of the Lagrangian at the iterate
   (:class:`~sqpbmpc.hessian.ExactHessian`, :math:`2 \dim z` gradient
   evaluations per iteration, counted in ``nfev`` and ``njev``).

   By default (``SQPOptions.exact_after = 30``) a BFGS solve that has not
   converged after 30 iterations goes on with the exact Hessian: BFGS's
   first iterations choose the basin at one gradient each, and where it then
   crawls along a curved valley (orbit with three switches: 150 to 180
   iterations), Newton-like steps finish in 10 to 45 more, at the same local
   minimum in every measured case (``docs/convergence``).

It stops when the projected-gradient norm

.. math::

    \chi(z) = \| P_\Omega(z - g) - z \|_\infty

(zero exactly at a KKT point of the bound- and order-constrained problem)
falls below ``tol``, on a small step, or on the iteration or wall-time
budget, and returns the best feasible iterate with a status saying why.

Nonlinear constraints: a trust-region Sl1QP
-------------------------------------------
With nonlinear (terminal, path) constraints :math:`h(z) \le 0` the line
search gives way to Fletcher's S\ :math:`\ell_1`\ QP trust-region method
(Fletcher, *Practical Methods of Optimization*, 12.4; Nocedal and Wright,
18.5). The QP is elastic (:mod:`sqpbmpc.qp`: slacks :math:`v \ge 0`,
:math:`h + \nabla h\, d \le v`, weight :math:`\mu` on :math:`\sum v`) and
bounded by the trust region :math:`|d_j| \le \Delta D_j`
(:attr:`~sqpbmpc.SwitchedProblem.variable_scale`); its step is judged on the
:math:`\ell_1` merit function :math:`\phi(z) = J(z) + \mu \sum_j \max(0, h_j(z))`
by the ratio of the actual to the predicted decrease

.. math::

    \rho = \frac{\phi(z) - \phi(z + d)}
                 {-g^T d - \tfrac12 d^T B d + \mu \big(\|h^+\|_1 - \|(h + \nabla h\, d)^+\|_1\big)} .

A step with :math:`\rho < \eta = 0.05` is retried with second-order
corrections against the Maratos effect: the QP again with :math:`h` replaced
by :math:`h(z + d) - \nabla h(z)\, d`, so that the constraints' curvature
along :math:`d` is accounted for, and again from each corrected trial while
its violation falls (up to ``max_soc`` corrections, Wachter and Biegler's
rule; the one of lowest merit is judged); if that fails too and the constraints are violated, a *restoration* step
follows: the QP with the cost left out and no trust region, searched along
on a sufficient decrease of the violation alone (``"restoration"`` in
``fallbacks``); otherwise the step is rejected and :math:`\Delta` shrinks to
:math:`\|d\|/4`. An accepted step with
:math:`\rho > 3/4` on the boundary doubles :math:`\Delta` (up to
``max_trust_radius``); one with :math:`\rho < 1/4` halves it. :math:`\mu`
stays above :math:`1.5 \|\lambda\|_\infty` (the QP's multipliers) and grows
tenfold while the linearized constraints cannot be met inside the region.
:math:`B` is the damped BFGS matrix of the Lagrangian
:math:`J + \lambda^T h` (or its exact Hessian). The solve stops converged at a
KKT point of the constrained problem: the QP step, strictly inside the trust
region, below ``tol`` in the scaled infinity norm with the constraints met to
``constraint_tol`` (the QP's optimality conditions at :math:`d = 0` are the
problem's, with the QP's multipliers); a region that has shrunk below
``100 tol`` certifies nothing (there "strictly inside" is the QP's rounding),
and then the QP of the initial region :math:`\Delta_0` must give that small
step too. A step inside a region wider than that for which the QP promises
no decrease, the linearization met, is stationary to the QP's accuracy
(:attr:`~sqpbmpc.SQPStatus.SMALL_STEP`). A region that collapses where no such
certificate holds stops as :attr:`~sqpbmpc.SQPStatus.NO_DESCENT`, not as a success; and as
:attr:`~sqpbmpc.SQPStatus.LOCALLY_INFEASIBLE` when the constraints are
violated and no step inside any region reduces the violation at the largest
penalty. Every QP solve counts as an iteration (but for the certificate's). Problems without nonlinear
constraints keep the line search and its iterates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, overload

import numpy as np

from ._validation import check_callable, non_negative_float
from .adjoint import nonlinear_constraints
from .evaluation import Evaluation
from .exceptions import InvalidArgumentError, SimulationError
from .feasible import FeasibleSet
from .hessian import DampedBFGS, ExactHessian, pressed_bounds
from .options import SQPOptions
from .problem import SwitchedProblem
from .qp import (
    DEFAULT_QP_SOLVER,
    TIME_LIMIT_OPTION,
    QPStep,
    QPSubproblem,
    available_qp_solvers,
    quiet_backends,
    resolve_backend,
    tolerance_options,
)
from .result import STATUS_MESSAGES, SQPResult, SQPStatus

__all__ = ["solve_sqp", "SQPOptimizer"]

_NONE = np.zeros(0)
#: A QP step strictly inside a trust region at least this many ``tol`` wide certifies a KKT point; in a
#: narrower one "inside" may be the QP's rounding.
_CERTAIN = 100.0


def _l1_violation(h: np.ndarray) -> float:
    r""":math:`\|h^+\|_1 = \sum_j \max(0, h_j)`, the violation of :math:`h \le 0` (or of a linearization)."""
    return float(np.maximum(h, 0.0).sum())


@dataclass
class _Counters:
    """Work done so far: evaluations, QP solves and their failures, and timings."""

    nfev: int = 0
    njev: int = 0
    t_sim: float = 0.0
    t_adj: float = 0.0
    t_qp: float = 0.0
    qp_solves: int = 0
    qp_failures: int = 0
    max_violation: float = 0.0
    fallbacks: list = field(default_factory=list)
    no_descent_steps: int = 0  # QP steps that solved but gave no descent (the gradient step took over)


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
        Unused with ``options.hessian == "exact"``, which computes the matrix at every iterate.
    callback : callable, optional
        ``callback(intermediate_result)`` after every iteration with an
        :class:`SQPResult` of the current iterate; raising :class:`StopIteration`
        stops cleanly (status :attr:`~sqpbmpc.SQPStatus.CALLBACK`).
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
    name, backend = resolve_backend(qp_solver)
    t0 = problem._validate_t0(t0)
    x0 = problem.validate_state(x0)
    lay = problem.layout
    N, H = lay.n_switches, problem.horizon
    min_first_interval = non_negative_float(min_first_interval, "min_first_interval", InvalidArgumentError)
    if not min_first_interval <= H:
        raise InvalidArgumentError(f"min_first_interval must lie in [0, horizon = {H}], got {min_first_interval}")
    theta_flat = problem.validate_theta(theta0)
    try:
        tau_arr = np.atleast_1d(np.asarray(tau0, dtype=float)) if N else np.zeros(0)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"tau0 must be {N} finite switch times, got {tau0!r}") from exc
    if tau_arr.shape != (N,) or not np.all(np.isfinite(tau_arr)):
        raise InvalidArgumentError(f"tau0 must be {N} finite switch times, got {tau0!r}")
    start = np.concatenate((theta_flat, tau_arr - t0))
    if isinstance(hessian, SQPResult):
        hessian = hessian.hessian
    check_callable(callback, "callback", InvalidArgumentError, optional=True)
    n = start.size
    if hessian is not None:
        try:
            hessian = np.asarray(hessian, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(f"hessian must be a finite ({n}, {n}) matrix") from exc
        if hessian.shape != (n, n) or not np.all(np.isfinite(hessian)):
            raise InvalidArgumentError(f"hessian must be a finite ({n}, {n}) matrix")
    feasible = problem.feasible_set(min_first_interval if N else 0.0)
    chain = [(name, backend)] + [(f, None) for f in options.qp_fallbacks
                                 if f != name and f in available_qp_solvers()]
    solver = _SQPSolver(problem, x0, t0, env, options, feasible, chain, t_start)
    with quiet_backends():  # once for every QP of the solve
        return solver.run(start, hessian, callback)


class _SQPSolver:
    """The iteration state of one :func:`solve_sqp` call, and the steps of its iteration.

    The public entry point validates the inputs; this class holds what one solve
    carries from iteration to iteration (the BFGS matrix, the penalty weight,
    the last stationarity measure and constraint values, the counters) and
    implements the iteration of the module docstring as small methods.
    """

    def __init__(self, problem: SwitchedProblem, x0: np.ndarray, t0: float, env: Any, options: SQPOptions,
                 feasible: FeasibleSet, chain: list, t_start: float):
        self.problem, self.x0, self.t0, self.env, self.options = problem, x0, t0, env, options
        self.feasible = feasible
        self.chain = chain
        self.qp_opts = {name: {**tolerance_options(name, options.qp_tol), **options.qp_options}
                        if k == 0 else tolerance_options(name, options.qp_tol) for k, (name, _) in enumerate(chain)}
        self.t_start = t_start
        self.deadline = t_start + options.max_time
        self.cons = problem.constraints
        self.has_rows = self.cons.n_rows > 0
        self.nonlinear = bool(self.cons.nonlinear)
        scale = problem.variable_scale
        self.scale = scale
        self.snap = options.active_tol * scale
        self.viol_tol = options.qp_violation_tol * float(np.max(scale, initial=1.0))
        self.counters = _Counters()
        self.curvature: DampedBFGS | ExactHessian | None = None  # holds the QP's matrix B
        self.qp: QPSubproblem | None = None
        self.mu = 0.0  # weight of the l1 merit function's constraint term
        self.stationarity = math.inf  # the last measure: chi, or the scaled QP step with general constraints
        self.h = _NONE  # the nonlinear constraints' values at the current iterate
        self.no_jacobian = np.zeros((0, problem.layout.size))  # their Jacobian when there are none

    # ------------------------------------------------------------ evaluation
    def evaluate(self, w: np.ndarray, grad: bool) -> Evaluation:
        """Cost (and gradient) at ``w``, counted."""
        ev = self.problem.evaluate(self.x0, self.t0, w, self.env, gradient=grad)
        cnt = self.counters
        cnt.nfev += 1
        cnt.njev += int(grad)
        cnt.t_sim += ev.time_forward
        cnt.t_adj += ev.time_backward
        return ev

    def accept(self, ev: Evaluation) -> tuple[Evaluation, np.ndarray, np.ndarray] | None:
        """An accepted point's evaluation with its gradient and its constraints' values and Jacobian.

        ``None`` if the adjoint sweep (of the cost or of a constraint) is not finite there.
        """
        try:
            ev = self.gradient_of(ev)
            h, Jh = self.constraints_at(ev, True)
        except SimulationError:
            return None
        return ev, h, Jh

    def gradient_of(self, ev: Evaluation) -> Evaluation:
        """The gradient of an evaluated point, from its stored forward sweep."""
        ev = ev.with_gradient()
        self.counters.njev += 1
        self.counters.t_adj += ev.time_backward
        return ev

    @overload
    def constraints_at(self, ev: Evaluation, jac: Literal[True]) -> tuple[np.ndarray, np.ndarray]: ...

    @overload
    def constraints_at(self, ev: Evaluation, jac: bool) -> tuple[np.ndarray, np.ndarray | None]: ...

    def constraints_at(self, ev: Evaluation, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Values :math:`h` (and Jacobian) of the nonlinear constraints at an evaluated point."""
        if not self.nonlinear:
            return _NONE, self.no_jacobian
        t = time.perf_counter()
        h, Jh = nonlinear_constraints(ev, jacobian=jac)
        self.counters.t_adj += time.perf_counter() - t
        return h, Jh

    def lagrangian_gradient_change(self, ev_a: Evaluation, Jh_a: np.ndarray, ev_b: Evaluation, Jh_b: np.ndarray,
                                   lam: np.ndarray | None) -> np.ndarray:
        r"""The change of the Lagrangian's gradient from point b to point a, multipliers :math:`\lambda` fixed.

        :math:`\nabla J(a) - \nabla J(b) + (J_h(a) - J_h(b))^T \lambda`: BFGS's :math:`y`, and one column
        (times :math:`2\delta_j`) of the exact Hessian. Just the cost's gradient change without nonlinear
        constraints or multipliers.
        """
        assert ev_a.grad is not None and ev_b.grad is not None  # both points are evaluated with their gradients
        y = ev_a.grad - ev_b.grad
        if self.nonlinear and lam is not None:
            y = y + (Jh_a - Jh_b).T @ lam
        return y

    def binding_normals(self, z: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The normals of the linear constraints that bind at ``z`` (:mod:`sqpbmpc.hessian`), one per row.

        Parameter bounds that ``g`` presses against (shared parameters excepted) and general rows
        within ``qp_violation_tol`` (relative to the scales) of a bound that ``g`` presses against.
        """
        fs, nt = self.feasible, self.problem.layout.n_theta
        held = np.zeros(z.size, dtype=bool)
        held[:nt] = pressed_bounds(z[:nt], g[:nt], fs.lb, fs.ub)
        for group in fs.groups:
            held[group] = False
        normals = np.eye(z.size)[held]
        if not self.has_rows:
            return normals
        cons = self.cons
        Az, Ag = cons.A @ z, cons.A @ g
        near = self.options.qp_violation_tol * (np.abs(cons.A) @ self.scale)
        rows = ((Az >= cons.row_upper - near) & (Ag < 0.0)) | ((Az <= cons.row_lower + near) & (Ag > 0.0))
        return np.vstack((normals, cons.A[rows]))

    def exact_hessian(self, z: np.ndarray, g: np.ndarray, lam: np.ndarray | None) -> None:
        r"""Set the QP's matrix to the convexified difference Hessian of the Lagrangian at ``z``.

        Convexified apart on the null space of the binding constraints (:meth:`binding_normals`) and its
        complement. The :math:`2 \dim z` evaluations are counted like the iteration's own. If one of them
        cannot be simulated or gives a non-finite gradient, the matrix of the previous iterate (the scaled
        diagonal at the first) is kept, and ``"hessian"`` is added to the fallbacks.
        """
        assert isinstance(self.curvature, ExactHessian)  # set by run with options.hessian == "exact"
        normals = self.binding_normals(z, g)

        def at(w: np.ndarray) -> tuple[Evaluation, np.ndarray]:
            ev_w = self.evaluate(w, True)
            return ev_w, self.constraints_at(ev_w, True)[1]

        def change(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return self.lagrangian_gradient_change(*at(a), *at(b), lam)

        try:
            ok = self.curvature.compute(z, change, normals)
        except SimulationError:
            ok = False
        if not ok:
            self.counters.fallbacks.append("hessian")

    def newton_phase(self, nit: int) -> bool:
        """Whether the BFGS matrix gives way to the exact Hessian now: ``options.exact_after`` iterations done.

        Called at the top of each iteration while the matrix is BFGS's; on ``True`` the exact Hessian
        (:class:`~sqpbmpc.hessian.ExactHessian`) becomes the QP's matrix. The line search hands back to BFGS
        for good when an exact step gives no descent (near the solution, where the steps fall below the
        QP's resolution).
        """
        options = self.options
        if nit != options.exact_after:
            return False
        self.curvature = ExactHessian(self.problem.variable_scale, options.hessian_step, options.hessian_floor)
        return True

    def merit(self, ev: Evaluation, hv: np.ndarray) -> float:
        r"""The l1 merit function :math:`M = J + \mu \sum_j \max(0, h_j)` (just :math:`J` without constraints)."""
        return ev.fun + self.mu * _l1_violation(hv) if hv.size else ev.fun

    # ------------------------------------------------------------ feasibility
    def scaled_norm(self, d: np.ndarray) -> float:
        """:math:`\\max_j |d_j| / D_j`, the step in units of the variables' scales."""
        return float(np.max(np.abs(d) / self.scale, initial=0.0))

    def project(self, w: np.ndarray, snap_active: bool = False) -> np.ndarray:
        """The exact projection onto the simple constraints (snapping near-active ones if asked)."""
        return self.feasible.project(w, self.snap if snap_active else 0.0)

    def admissible(self, w: np.ndarray) -> bool:
        """Exactly feasible for the simple set (by construction) and for the general rows."""
        return not self.has_rows or self.cons.row_violation(w) == 0.0

    def chi(self, w: np.ndarray, g: np.ndarray) -> float:
        r"""The projected-gradient norm :math:`\|P_\Omega(w - g) - w\|_\infty`."""
        return float(np.abs(self.project(w - g) - w).max()) if w.size else 0.0

    def pull_back(self, z: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Shorten a step until the general rows hold exactly (the iterate ``z`` satisfies them)."""
        alpha = 1.0
        for _ in range(60):
            alpha *= 0.5
            w = self.project(z + alpha * d)
            if self.admissible(w):
                return w - z
        return np.zeros_like(d)

    def restore_rows(self, z: np.ndarray) -> np.ndarray | None:
        """The nearest point that meets the general rows exactly (a projection QP), or None."""
        cons, cnt = self.cons, self.counters
        qp = QPSubproblem(self.feasible, cons.A, cons.row_lower, cons.row_upper, max_step=self.options.max_step)
        eye = np.eye(z.size)
        for name, backend in self.chain:
            step = qp.solve(eye, np.zeros(z.size), z, name, backend, self.qp_opts[name])
            cnt.qp_solves += 1
            cnt.t_qp += step.time
            if step.found:
                w = self.project(z + step.d)
                if cons.row_violation(w) == 0.0:
                    return w
            cnt.qp_failures += 1
        return None

    # ------------------------------------------------------------ steps
    def qp_step(self, g: np.ndarray, z: np.ndarray, h: np.ndarray, Jh: np.ndarray, penalty: float,
                radius: np.ndarray | None = None) -> QPStep | None:
        """The step of the first backend of the chain that succeeds, or None.

        A backend point that violates the QP's constraints by more than
        ``viol_tol`` counts as a failure (its violation is still recorded). A
        running backend is never interrupted, but backends with a time limit of
        their own (:data:`~sqpbmpc.qp.TIME_LIMIT_OPTION`) get the time left
        before the deadline, and once it has passed no further backend of the
        chain is tried.
        """
        cnt, deadline = self.counters, self.deadline
        assert self.qp is not None and self.curvature is not None  # set by run before the first step
        for k, (name, backend) in enumerate(self.chain):
            opts = self.qp_opts[name]
            if backend is None and name in TIME_LIMIT_OPTION and math.isfinite(deadline):
                opts = {**opts, TIME_LIMIT_OPTION[name]: max(deadline - time.perf_counter(), 1e-6)}
            step = self.qp.solve(self.curvature.B, g, z, name, backend, opts, h, Jh, penalty, radius)
            cnt.qp_solves += 1
            cnt.t_qp += step.time
            if step.found:
                cnt.max_violation = max(cnt.max_violation, step.violation)
            if step.found and step.violation <= self.viol_tol:
                if k:
                    cnt.fallbacks.append(name)
                return step
            cnt.qp_failures += 1
            if time.perf_counter() >= deadline:
                break
        return None

    def line_search(self, z: np.ndarray, phi0: float, slope: float, d: np.ndarray,
                    merit: Callable[[Evaluation, np.ndarray], float]):
        r"""Backtracking Armijo search on a merit function along ``d``.

        ``slope`` is the merit's directional derivative predicted by the QP. A
        trial that cannot be simulated, or that violates a general linear row in
        floating point, is a rejected step. Trial points are projected again, so
        that rounding in ``z + alpha d`` cannot move them off the feasible set by
        an ulp. Returns ``(alpha, point, evaluation)`` for the accepted point
        (whose gradient the caller adds from the stored forward sweep), or ``None``.
        """
        options = self.options
        alpha = 1.0
        for _ in range(options.max_backtracks + 1):
            trial = self.project(z + alpha * d)
            phi, ev = math.inf, None
            if self.admissible(trial):
                try:
                    ev = self.evaluate(trial, False)
                    hv = self.constraints_at(ev, False)[0]
                    phi = merit(ev, hv)
                except SimulationError:
                    phi = math.inf
            if phi <= phi0 + options.armijo * alpha * slope:
                return alpha, trial, ev
            if time.perf_counter() - self.t_start >= options.max_time:
                return None
            alpha *= options.backtrack
        return None

    @staticmethod
    def violation(ev: Evaluation, hv: np.ndarray) -> float:
        r"""The restoration's merit: the total violation :math:`\sum_j \max(0, h_j)` alone."""
        return _l1_violation(hv)

    def restoration(self, z: np.ndarray, h: np.ndarray, Jh: np.ndarray):
        """A step on the constraint violation alone, beyond the trust region: the line search's result, or None.

        The QP with the cost left out (``g = 0``) and no trust region, searched
        along on a sufficient decrease of the violation :math:`\\sum_j \\max(0, h_j)` itself.
        """
        step = self.qp_step(np.zeros(z.size), z, h, Jh, 1.0)
        if step is None or step.d is None:
            return None
        d = self.project(z + step.d) - z
        if self.has_rows and not self.admissible(z + d):
            d = self.pull_back(z, d)
        v0 = _l1_violation(h)
        slope = -(v0 - _l1_violation(h + Jh @ d))
        if not slope < 0.0:
            return None
        return self.line_search(z, v0, slope, d, self.violation)

    def gradient_step(self, z: np.ndarray, g: np.ndarray, phi0: float):
        """The safe first-order fallback: reset the curvature and search along the projected gradient."""
        assert self.curvature is not None  # set by run before the first step
        self.curvature.reset()
        d = self.project(z - g / np.diag(self.curvature.B)) - z
        if g @ d < 0.0:
            return self.line_search(z, phi0, float(g @ d), d, self.merit)
        return None

    # ------------------------------------------------------------ result
    def result(self, w: np.ndarray, ev: Evaluation | None, status: SQPStatus, nit: int, note: str = "") -> SQPResult:
        """The :class:`SQPResult` of iterate ``w``."""
        lay, cnt = self.problem.layout, self.counters
        nt = lay.n_theta
        n = w.size
        tau = self.t0 + w[nt:]
        msg = STATUS_MESSAGES[status] + (f"; {note}" if note else "")
        g = ev.grad if ev is not None and ev.grad is not None else np.full(n, np.nan)
        if ev is None:
            kkt = math.inf
        elif self.has_rows or self.nonlinear:
            kkt = self.stationarity
        else:
            kkt = self.chi(w, g)
        h = self.h
        assert self.curvature is not None  # set by run before the first result
        return SQPResult(
            theta=lay.unpack_theta(w), tau=tau, fun=ev.fun if ev is not None else math.nan,
            x=np.concatenate((w[:nt], tau)), jac=g, success=status.converged, status=status,
            message=msg, nit=nit, nfev=cnt.nfev, njev=cnt.njev, kkt_residual=kkt,
            max_qp_violation=cnt.max_violation, qp_failures=cnt.qp_failures, qp_solves=cnt.qp_solves,
            fallbacks=list(cnt.fallbacks), hessian=self.curvature.B.copy(), time_simulation=cnt.t_sim,
            time_adjoint=cnt.t_adj, time_qp=cnt.t_qp, time_total=time.perf_counter() - self.t_start,
            trajectory=ev.trajectory if ev is not None else None, z=w.copy(),
            constraint_violation=(max(0.0, float(h.max())) if h.size else 0.0) if ev is not None else math.inf,
        )

    # ------------------------------------------------------------ iteration
    def run(self, start: np.ndarray, hessian: np.ndarray | None, callback) -> SQPResult:
        """Iterate from ``start`` (projected onto the simple constraints) until a stopping test holds."""
        problem, options, cons, cnt = self.problem, self.options, self.cons, self.counters
        has_rows, nonlinear = self.has_rows, self.nonlinear
        exact = options.hessian == "exact"
        if exact:
            self.curvature = ExactHessian(problem.variable_scale, options.hessian_step, options.hessian_floor)
        else:
            self.curvature = bfgs = DampedBFGS(problem.variable_scale, eta=options.bfgs_damping,
                                               max_condition=options.bfgs_max_condition, B=hessian)
        z = self.feasible.project(start)
        if has_rows and not self.admissible(z):
            restored = self.restore_rows(z)
            if restored is None:
                return self.result(self.feasible.project(start), None, SQPStatus.INFEASIBLE_START, 0,
                                   "no QP backend found a plan that meets the linear constraints")
            z = restored
        try:
            ev = self.evaluate(z, True)
            h, Jh = self.constraints_at(ev, True)
        except SimulationError as exc:
            return self.result(z, None, SQPStatus.SIMULATION_FAILED, 0, str(exc))
        self.h = h
        self.qp = QPSubproblem.on(self.feasible, cons.A, cons.row_lower, cons.row_upper, n_nonlinear=h.size,
                                  max_step=options.max_step)
        self.mu = options.penalty * max(1.0, abs(ev.fun))
        if z.size == 0:  # nothing to optimize: the plan is fixed
            return self.result(z, ev, SQPStatus.CONVERGED, 0, "the problem has no decision variables")
        if nonlinear:
            return self.trust_region(z, ev, h, Jh, callback)
        status = SQPStatus.MAX_ITER
        nit = 0
        lam = None  # the last QP's multipliers of the nonlinear constraints
        while nit < options.max_iter:
            g = ev.grad
            assert g is not None  # every iterate is evaluated with its gradient
            exact = exact or self.newton_phase(nit)
            if not (has_rows or nonlinear):
                self.stationarity = self.chi(z, g)
                if self.stationarity <= options.tol:
                    status = SQPStatus.CONVERGED
                    break
            if time.perf_counter() - self.t_start >= options.max_time:
                status = SQPStatus.MAX_TIME
                break
            if exact:
                self.exact_hessian(z, g, lam)
            step_qp = self.qp_step(g, z, h, Jh, self.mu)
            d = None
            if step_qp is not None:
                d = self.project(z + step_qp.d, snap_active=True) - z
                if has_rows and not self.admissible(z + d):
                    d = self.pull_back(z, d)
                if has_rows:
                    self.stationarity = self.scaled_norm(d)
                    if self.stationarity <= options.tol:
                        status = SQPStatus.CONVERGED
                        break
            phi0 = ev.fun
            accepted = None
            if d is not None:
                slope = float(g @ d)
                if slope < 0.0:
                    accepted = self.line_search(z, phi0, slope, d, self.merit)
            if accepted is None and time.perf_counter() - self.t_start >= options.max_time:
                status = SQPStatus.MAX_TIME  # a QP call or the line search ran out of time: no further attempt
                break
            if accepted is None:
                if has_rows:
                    status = SQPStatus.NO_DESCENT  # no safe first-order fallback exists with general constraints
                    break
                # The QP step failed or gave no decrease: the projected-gradient step.
                cnt.no_descent_steps += step_qp is not None
                if exact and options.hessian != "exact":
                    # The Newton phase's steps are below the QP's resolution here: BFGS again, for good.
                    self.curvature, exact = bfgs, False
                accepted = self.gradient_step(z, g, phi0)
                if accepted is None:
                    status = SQPStatus.NO_DESCENT
                    break
                cnt.fallbacks.append("gradient")
            _, z_new, ev_new = accepted
            done = self.accept(ev_new)
            if done is None:  # a non-finite adjoint at an accepted point
                status = SQPStatus.NO_DESCENT
                break
            ev_new, h_new, Jh_new = done
            step = z_new - z
            if not exact:
                bfgs.update(step, self.lagrangian_gradient_change(ev_new, Jh_new, ev, Jh, None))
            f_old = phi0
            z, ev, h, Jh = z_new, ev_new, h_new, Jh_new
            self.h = h
            nit += 1
            if callback is not None:
                try:
                    callback(self.result(z, ev, SQPStatus.IN_PROGRESS, nit))
                except StopIteration:
                    status = SQPStatus.CALLBACK
                    break
            if np.abs(step).max() <= options.step_tol:
                status = SQPStatus.SMALL_STEP
                break
            if options.ftol > 0.0 and f_old - ev.fun <= options.ftol * max(1.0, abs(ev.fun)):
                status = SQPStatus.SMALL_DECREASE
                break
        else:
            assert ev.grad is not None  # every iterate is evaluated with its gradient
            if not has_rows and self.chi(z, ev.grad) <= options.tol:
                status = SQPStatus.CONVERGED
        return self.finish(z, ev, status, nit)

    def finish(self, z: np.ndarray, ev: Evaluation, status: SQPStatus, nit: int, note: str = "") -> SQPResult:
        """The result of the last iterate, with ``note`` and notes on recovered failures and violated constraints."""
        cnt, h = self.counters, self.h
        notes = [note] if note else []
        if cnt.qp_failures:
            notes.append(f"{cnt.qp_failures} of {cnt.qp_solves} QP solves failed and were recovered")
        if cnt.no_descent_steps:
            notes.append(f"{cnt.no_descent_steps} QP step(s) gave no descent; the projected-gradient step took over")
        if self.nonlinear and np.max(h, initial=0.0) > self.options.constraint_tol:
            notes.append(f"nonlinear constraints violated by {float(np.max(h)):.3g}")
        return self.result(z, ev, status, nit, "; ".join(notes))

    # ------------------------------------------------------------ the trust region
    def predicted(self, g: np.ndarray, d: np.ndarray, h: np.ndarray, Jh: np.ndarray) -> float:
        r"""The QP model's decrease of the :math:`\ell_1` merit function along ``d`` (the ratio test's denominator)."""
        assert self.curvature is not None  # set by run
        quad = float(g @ d + 0.5 * d @ (self.curvature.B @ d))
        return -quad + self.mu * (_l1_violation(h) - _l1_violation(h + Jh @ d))

    def trial(self, z: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, Evaluation, np.ndarray, float] | None:
        """``(point, evaluation, constraint values, merit)`` of ``z + d`` projected, or None if it cannot be used."""
        w = self.project(z + d)
        if not self.admissible(w):
            return None
        try:
            ev = self.evaluate(w, False)
            hw = self.constraints_at(ev, False)[0]
        except SimulationError:
            return None
        return w, ev, hw, self.merit(ev, hw)

    def corrected(self, z: np.ndarray, g: np.ndarray, d: np.ndarray, new: tuple, Jh: np.ndarray,
                  radius: np.ndarray) -> tuple[np.ndarray, Evaluation, np.ndarray, float] | None:
        r"""The best (lowest merit) of up to ``max_soc`` second-order corrections of the trial ``z + d``.

        Correction :math:`k` solves the trust-region QP at :math:`z` with
        :math:`h` replaced by :math:`h(z + d_{k-1}) - \nabla h(z)\, d_{k-1}`
        (:math:`d_0 = d`), whose linearization is exact at the last trial; the
        corrections go on while the trial's violation is above
        ``constraint_tol`` and falls by at least a hundredth each time
        (Wachter and Biegler 2006, :math:`\kappa_{soc} = 0.99`). Returns
        ``(point, evaluation, constraint values, merit)`` or None.
        """
        best = None
        tol = self.options.constraint_tol
        for _ in range(self.options.max_soc):
            soc = self.tr_step(z, g, new[2] - Jh @ d, Jh, radius)
            if soc is None:
                break
            again = self.trial(z, soc[0])
            if again is None:
                break
            if best is None or again[3] < best[3]:
                best = again
            v_old, v_new = float(np.max(new[2], initial=0.0)), float(np.max(again[2], initial=0.0))
            if v_new <= tol or v_new > 0.99 * v_old:
                break
            d, new = soc[0], again
        return best

    def certified(self, z: np.ndarray, g: np.ndarray, h: np.ndarray, Jh: np.ndarray) -> bool:
        r"""Whether the QP of the initial region :math:`\Delta_0` (``trust_radius``) certifies ``z`` a KKT point.

        A QP step strictly inside its trust region is one of the QP without
        the region, so a step below ``tol`` that meets the linearized
        constraints is a KKT certificate; but not in a region that has
        shrunk to the QP's own accuracy, where "inside" is rounding. Costs one
        QP solve (not counted as an iteration).
        """
        step = self.tr_step(z, g, h, Jh, self.options.trust_radius * self.scale)
        if step is None:
            return False
        d = step[0]
        return (self.scaled_norm(d) <= self.options.tol
                and _l1_violation(h + Jh @ d) <= self.options.constraint_tol)

    def tr_step(self, z: np.ndarray, g: np.ndarray, h: np.ndarray, Jh: np.ndarray, radius: np.ndarray,
                penalty: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """``(d, slacks, multipliers)`` of the QP inside the trust region, or None if no backend succeeded.

        ``d`` is projected onto the simple constraints and pulled back onto the general rows; the weight of
        the slacks is ``penalty``, by default the merit function's :math:`\\mu`.
        """
        step = self.qp_step(g, z, h, Jh, self.mu if penalty is None else penalty, radius)
        if step is None or step.d is None:
            return None
        d = self.project(z + step.d, snap_active=True) - z
        if self.has_rows and not self.admissible(z + d):
            d = self.pull_back(z, d)
        assert step.slack is not None  # the QP has slacks with nonlinear constraints
        return d, step.slack, step.multipliers

    def steered_step(self, z: np.ndarray, g: np.ndarray, h: np.ndarray, Jh: np.ndarray, radius: np.ndarray):
        r"""The step of the trust-region QP, with :math:`\mu` raised until it makes enough progress on feasibility.

        The steering rule of Byrd, Nocedal and Waltz (2008): while the step
        leaves the linearized constraints violated, :math:`\mu` grows tenfold
        unless the step already achieves a tenth of the largest reduction of
        the linearized violation :math:`\|(h + \nabla h\, d)^+\|_1` possible
        in the region (the feasibility QP: zero gradient, unit weight).
        Returns ``(step, best)`` with ``best`` that largest reduction's
        remaining violation (``None`` if the step met the linearization), or
        ``None`` if no backend succeeded. A step that already removes a tenth
        of :math:`\|h^+\|_1` passes the rule whatever the largest reduction
        is; then the feasibility QP is not solved and ``best`` is the step's
        own remaining violation (an upper bound, which makes the same decisions).
        """
        options = self.options
        lin0 = _l1_violation(h)
        step = self.tr_step(z, g, h, Jh, radius)
        if step is None:
            return None
        lin = _l1_violation(h + Jh @ step[0])
        if lin <= options.constraint_tol:
            return step, None
        if lin0 > 1e-8 and lin0 - lin >= 0.1 * lin0:
            # Already a tenth of lin0 >= lin0 - best: the rule keeps mu whatever best is, and best <= lin
            # cannot flag a stationary violation either (lin0 - lin > 1e-9 max(lin0, 1)). No feasibility QP.
            return step, lin
        feasible = self.tr_step(z, np.zeros_like(g), h, Jh, radius, penalty=1.0)
        best = lin if feasible is None else min(lin, _l1_violation(h + Jh @ feasible[0]))
        while lin0 - lin < 0.1 * (lin0 - best) and self.mu < options.max_penalty:
            self.mu = min(10.0 * self.mu, options.max_penalty)
            again = self.tr_step(z, g, h, Jh, radius)
            if again is None:
                break
            step, lin = again, _l1_violation(h + Jh @ again[0])
        return step, best

    def trust_region(self, z: np.ndarray, ev: Evaluation, h: np.ndarray, Jh: np.ndarray, callback) -> SQPResult:
        """The Sl1QP trust-region iteration of the module docstring, from the evaluated iterate ``z``."""
        options, cnt, scale = self.options, self.counters, self.scale
        exact = isinstance(self.curvature, ExactHessian)
        ctol, eta = options.constraint_tol, 0.05
        delta = options.trust_radius
        status = SQPStatus.MAX_ITER
        note = ""
        nit = 0
        lam = None
        while nit < options.iteration_budget(True):
            g = ev.grad
            assert g is not None  # every iterate is evaluated with its gradient
            exact = exact or self.newton_phase(nit)
            if time.perf_counter() - self.t_start >= options.max_time:
                status = SQPStatus.MAX_TIME
                break
            if exact:
                self.exact_hessian(z, g, lam)
            steered = self.steered_step(z, g, h, Jh, delta * scale)
            nit += 1
            if steered is None:
                status = SQPStatus.NO_DESCENT  # every backend of the chain failed
                break
            (d, _, mult), best = steered
            viol = float(np.max(h, initial=0.0))
            if mult is not None and mult.size:
                lam = mult
                self.mu = min(max(self.mu, 1.5 * float(np.max(lam))), options.max_penalty)
            dn = self.scaled_norm(d)
            inside = dn < 0.99 * delta
            self.stationarity = dn
            if (inside and dn <= options.tol and viol <= ctol
                    and (delta >= _CERTAIN * options.tol or self.certified(z, g, h, Jh))):
                status = SQPStatus.CONVERGED
                break
            lin0 = _l1_violation(h)
            if best is not None and lin0 - best <= 1e-9 * max(lin0, 1.0) and viol > ctol:
                # No step in the region reduces the linearized violation: a stationary point of it, if the
                # region is the largest; else look farther.
                if delta >= options.max_trust_radius:
                    status = SQPStatus.LOCALLY_INFEASIBLE
                    break
                delta = min(4.0 * delta, options.max_trust_radius)
                continue
            phi0 = self.merit(ev, h)
            pred = self.predicted(g, d, h, Jh)
            new = self.trial(z, d) if pred > 0.0 else None
            rho = (phi0 - new[3]) / pred if new is not None else -math.inf
            if rho < eta and new is not None and pred > 0.0:
                # Second-order corrections: the constraints' curvature along d, seen at the trial point.
                again = self.corrected(z, g, d, new, Jh, delta * scale)
                if again is not None and (phi0 - again[3]) / pred >= eta:
                    new, rho = again, (phi0 - again[3]) / pred
                    cnt.fallbacks.append("soc")
            restored = False
            if rho < eta and viol > ctol:
                # Feasibility restoration: a step on the violation alone, not bounded by the region.
                rest = self.restoration(z, h, Jh)
                if rest is not None:
                    _, w_r, ev_r = rest
                    h_r = self.constraints_at(ev_r, False)[0]
                    new, rho, restored = (w_r, ev_r, h_r, self.merit(ev_r, h_r)), 0.5, True
                    cnt.fallbacks.append("restoration")
            if rho < eta:  # rejected: shrink the region around z
                model_flat = not pred > 0.0 and inside
                if model_flat and viol <= ctol and delta >= _CERTAIN * options.tol:
                    # No model decrease inside a region wider than rounding, the linearization met: the QP
                    # finds z stationary to its own accuracy.
                    status = SQPStatus.SMALL_STEP
                    break
                delta = 0.25 * max(dn, 1e-3 * delta) if dn > 0.0 else 0.25 * delta
                if delta * float(np.max(scale, initial=1.0)) <= options.step_tol or model_flat:
                    # The region collapsed: converged only where a step of the initial region certifies it.
                    if viol > ctol:
                        status = SQPStatus.LOCALLY_INFEASIBLE
                    elif self.certified(z, g, h, Jh):
                        status = SQPStatus.CONVERGED
                    else:
                        status = SQPStatus.NO_DESCENT
                        note = "the trust region collapsed at a point that is not stationary"
                    break
                continue
            if time.perf_counter() - self.t_start >= options.max_time:
                status = SQPStatus.MAX_TIME
                break
            assert new is not None  # rho >= eta needs an evaluated trial
            w, ev_w, _, phi_w = new
            done = self.accept(ev_w)
            if done is None:  # a non-finite adjoint at an accepted point
                status = SQPStatus.NO_DESCENT
                break
            ev_w, h_w, Jh_w = done
            if rho > 0.75 and dn >= 0.8 * delta:
                delta = min(2.0 * delta, options.max_trust_radius)
            elif rho < 0.25:
                delta = 0.5 * delta
            if not exact:
                assert isinstance(self.curvature, DampedBFGS)
                self.curvature.update(w - z, self.lagrangian_gradient_change(ev_w, Jh_w, ev, Jh, lam))
            small = float(np.abs(w - z).max()) <= options.step_tol
            decrease = phi0 - phi_w
            z, ev, h, Jh = w, ev_w, h_w, Jh_w
            self.h = h
            if callback is not None:
                try:
                    callback(self.result(z, ev, SQPStatus.IN_PROGRESS, nit))
                except StopIteration:
                    status = SQPStatus.CALLBACK
                    break
            met = float(np.max(h, initial=0.0)) <= ctol
            if small and met:
                status = SQPStatus.SMALL_STEP
                break
            if (options.ftol > 0.0 and inside and met and not restored
                    and decrease <= options.ftol * max(1.0, abs(ev.fun))):
                status = SQPStatus.SMALL_DECREASE
                break
        return self.finish(z, ev, status, nit, note)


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

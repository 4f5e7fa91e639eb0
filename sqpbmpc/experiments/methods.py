r"""Outer methods for one MPC step, side by side with the SQP, as optimizers of the controller.

Every method here minimizes the same cost :math:`J(z)` of the same
:class:`~sqpbmpc.SwitchedProblem` over the same decision vector
:math:`z = (\theta, s)`, :math:`s = \tau - t_0`, with the same adjoint gradient
(:meth:`~sqpbmpc.SwitchedProblem.evaluate` with ``gradient=True``) and the
same feasible set

.. math::

    \Omega = \{ z : \theta_{lb} \le \theta \le \theta_{ub},\
    s_{\min} \le s_1 \le s_2 \le \dots \le s_N \le \Delta \},

where :math:`s_{\min}` is the controller's smallest first interval (one
control period by default). Each is an *optimizer* composed into a plain
:class:`~sqpbmpc.MPCController` (``MPCController(problem, dt,
optimizer=ProjectedGradient())``): the warm start is
:meth:`MPCController.shifted_plan <sqpbmpc.MPCController.shifted_plan>`
itself, so every method starts every step from the same kind of plan, and
:func:`~sqpbmpc.simulate_closed_loop` runs them unchanged.
:func:`make_controller` builds the controller of a method by name.

Methods (:data:`METHODS`):

``sqp``
    :func:`~sqpbmpc.solve_sqp` (damped BFGS, QP subproblems through a
    qpsolvers backend): :class:`~sqpbmpc.SQPOptimizer`, the controller's default.
``projected-gradient``
    The first-order method the paper suggests: projected gradient descent with
    an Armijo backtracking search along the projection arc,
    :math:`z(\alpha) = P_\Omega(z - \alpha D g)`, accepted when
    :math:`J(z(\alpha)) \le J(z) + c_1 g^T (z(\alpha) - z)` (Bertsekas,
    *Nonlinear Programming*, 3rd ed., Sec. 2.3). :math:`P_\Omega` is the exact
    projection :meth:`~sqpbmpc.feasible.FeasibleSet.project`; :math:`D = \mathrm{diag}(D_j^2)`
    scales each variable by its typical magnitude (bound range, horizon), as
    the SQP's initial Hessian does. The first trial step of an iteration is
    twice the last accepted one: :class:`ProjectedGradient`.
``slsqp``, ``trust-constr``
    :func:`scipy.optimize.minimize` with the same gradient, the bounds as
    :class:`~scipy.optimize.Bounds` and the ordering rows
    :math:`s_i - s_{i+1} \le 0` as a :class:`~scipy.optimize.LinearConstraint`
    (``trust-constr`` with a damped BFGS Hessian,
    ``BFGS(exception_strategy="damp_update")``): :class:`ScipyMethod`.
``casadi-ipopt``
    The problem transcribed to CasADi and solved by IPOPT
    (:class:`~sqpbmpc.experiments.casadi_baseline.CasadiIpopt`; needs the ``casadi`` extra).

All methods share the SQP's :class:`~sqpbmpc.SQPOptions` and its stopping
tests: the projected-gradient norm
:math:`\chi(z) = \|P_\Omega(z - g) - z\|_\infty \le` ``tol``, checked at
every iterate (for the scipy methods through their callback), the iteration
budget ``max_iter`` and the wall-time budget ``max_time``; the two
line-search methods (SQP, projected gradient) also stop when an accepted
step lowers the cost by at most ``ftol * max(1, |J|)``; the scipy methods
may also stop on their own criteria. IPOPT gets ``tol``, ``max_iter`` and
``max_time`` as its own options (its error measure is not :math:`\chi`). A point a method
returns is projected onto :math:`\Omega` before it is used; its violation
before the projection (:func:`~sqpbmpc.feasible.plan_violation`) is reported
in ``max_qp_violation`` (the field that holds the QP backend's violation for
the SQP). Each step returns an :class:`~sqpbmpc.SQPResult` whose
``kkt_residual`` is :math:`\chi` at the applied plan, whichever method
produced it (:mod:`sqpbmpc.experiments.outer`).

:class:`StepRecorder` wraps any optimizer and keeps the numbers of the
result applied at every step (what the comparison tables are made of).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

from ..exceptions import InvalidArgumentError
from ..mpc import MPCController
from ..options import SQPOptions
from ..qp import DEFAULT_QP_SOLVER
from ..result import SQPResult, SQPStatus
from ..sqp import SQPOptimizer
from .casadi_baseline import CasadiIpopt, casadi_available
from .outer import OuterMethod, StepProblem, small_decrease

__all__ = ["METHODS", "QP_METHODS", "ProjectedGradient", "ScipyMethod", "StepRecorder", "make_optimizer",
           "make_controller", "available_methods", "step_record"]

#: The outer methods a comparison can run, in report order.
METHODS = ("sqp", "projected-gradient", "slsqp", "trust-constr", "casadi-ipopt")
#: The methods that solve QP subproblems through a qpsolvers backend.
QP_METHODS = ("sqp",)
#: Keyword arguments of :func:`make_controller` that go to the method, not to the controller.
_METHOD_KWARGS = ("scipy_options", "ipopt_options")


def available_methods() -> list[str]:
    """The methods whose dependencies are installed (``casadi-ipopt`` needs casadi)."""
    return [m for m in METHODS if m != "casadi-ipopt" or casadi_available()]


class ProjectedGradient(OuterMethod):
    r"""Projected gradient descent with Armijo steps along the projection arc, as an optimizer.

    Iteration: :math:`z(\alpha) = P_\Omega(z - \alpha D g)` with the exact
    projection, :math:`D = \mathrm{diag}(D_j^2)` from each variable's typical
    magnitude, and backtracking (factor ``options.backtrack``, at most
    ``options.max_backtracks`` times) until
    :math:`J(z(\alpha)) \le J(z) + c_1 g^T (z(\alpha) - z)`,
    :math:`c_1` = ``options.armijo``. The first trial of an iteration is
    twice the last accepted :math:`\alpha` (1 at the first iteration).
    Stops on the tests of :func:`~sqpbmpc.solve_sqp` (``tol``, ``step_tol``,
    ``ftol``, ``max_iter``, ``max_time``), with its status codes
    (:class:`~sqpbmpc.SQPStatus`).

    Examples
    --------
    >>> import sqpbmpc
    >>> from sqpbmpc.problems import orbit_problem
    >>> sc = orbit_problem(2)
    >>> ctl = sqpbmpc.MPCController(sc.problem, sc.dt, optimizer=ProjectedGradient(), warm_hessian=False)
    >>> ctl.step(sc.x0, 0.0).result.message.startswith("projected-gradient")
    True
    """

    method = "projected-gradient"

    def solve(self, step: StepProblem, theta0, tau0) -> SQPResult:
        """Run projected gradient descent on one step from the warm start and return its result."""
        opt = step.options
        obj = step.objective
        D = step.problem.variable_scale ** 2
        z = step.start(theta0, tau0)
        ev = obj(z, True)
        if ev is None:
            return self.result(step, z, None, SQPStatus.SIMULATION_FAILED, 0, "the initial plan could not be simulated")
        alpha = 1.0
        status, nit = SQPStatus.MAX_ITER, 0
        while nit < opt.max_iter:
            g = ev.grad
            assert g is not None  # every iterate is evaluated with its gradient
            if step.chi(z, g) <= opt.tol:
                status = SQPStatus.CONVERGED
                break
            if time.perf_counter() - obj.t_start >= opt.max_time:
                status = SQPStatus.MAX_TIME
                break
            a = min(2.0 * alpha, 1e6)
            accepted = None
            for _ in range(opt.max_backtracks + 1):
                trial = step.project(z - a * D * g)
                slope = float(g @ (trial - z))
                if slope >= 0.0:  # the projected step is no descent: z is (numerically) stationary
                    break
                tev = obj(trial, False)
                if tev is not None and tev.fun <= ev.fun + opt.armijo * slope:
                    accepted = trial
                    break
                a *= opt.backtrack
            if accepted is None:
                status = SQPStatus.NO_DESCENT
                break
            new = obj(accepted, True)
            if new is None:
                status = SQPStatus.NO_DESCENT
                break
            d = accepted - z
            f_old = ev.fun
            z, ev, alpha = accepted, new, a
            nit += 1
            if np.max(np.abs(d)) <= opt.step_tol:
                status = SQPStatus.SMALL_STEP
                break
            if small_decrease(opt, f_old, ev.fun):
                status = SQPStatus.SMALL_DECREASE
                break
        else:
            assert ev.grad is not None  # every iterate is evaluated with its gradient
            if step.chi(z, ev.grad) <= opt.tol:
                status = SQPStatus.CONVERGED
        return self.result(step, z, ev, status, nit)


class ScipyMethod(OuterMethod):
    """:func:`scipy.optimize.minimize` (``SLSQP`` or ``trust-constr``) on the same problem and gradient.

    Parameters
    ----------
    method : {"slsqp", "trust-constr"}
        The scipy method.
    scipy_options : dict, optional
        Further options for the scipy method (they override the defaults below).

    Notes
    -----
    ``maxiter`` is ``options.max_iter``; SLSQP gets ``ftol = tol**2`` and
    trust-constr ``gtol = tol``, ``xtol = step_tol``; both also stop through
    their callback on the SQP's first-order test :math:`\\chi \\le` ``tol``
    (at an iterate that meets the linear constraints,
    :func:`~sqpbmpc.feasible.plan_violation` at most 1e-12) or the wall-time
    budget. The SQP's ``ftol`` test is not applied: it judges accepted
    line-search steps, and the iterates of these methods are not monotone in
    the cost (SLSQP's may rise, trust-constr's first ones are short by design).
    A trial point whose simulation blows up gets a huge cost and a zero
    gradient (the methods reject it).

    Raises
    ------
    InvalidArgumentError
        For another method name.
    """

    def __init__(self, method: str = "slsqp", scipy_options: dict | None = None):
        if method not in ("slsqp", "trust-constr"):
            raise InvalidArgumentError(f"unknown scipy method {method!r}; choose 'slsqp' or 'trust-constr'")
        self.method = method
        self.scipy_options = dict(scipy_options or {})

    def __repr__(self) -> str:
        return f"ScipyMethod({self.method!r})"

    def solve(self, step: StepProblem, theta0, tau0) -> SQPResult:
        """Run :func:`scipy.optimize.minimize` with this method on one step from the warm start; return its result."""
        from scipy.optimize import BFGS, Bounds, LinearConstraint, minimize

        opt = step.options
        P = step.problem
        nt, N, n = P.layout.n_theta, P.n_switches, P.layout.size
        obj = step.objective
        z0 = step.start(theta0, tau0)
        if obj(z0, False) is None:
            return self.result(step, z0, None, SQPStatus.SIMULATION_FAILED, 0,
                               "the initial plan could not be simulated")
        lo, hi = step.bounds()
        constraints = []
        if N > 1:
            A = np.zeros((N - 1, n))
            for k in range(N - 1):
                A[k, nt + k], A[k, nt + k + 1] = 1.0, -1.0
            constraints.append(LinearConstraint(A, -np.inf, 0.0))
        state: dict[str, Any] = {"nit": 0, "stop": None}

        def callback(intermediate_result):
            # The SQP's first-order test at every feasible iterate, and the time budget.
            state["nit"] += 1
            z = np.asarray(intermediate_result.x, dtype=float)
            ev = obj.cached(z)
            if ev is not None and step.violation(z) <= 1e-12 and step.chi(z, ev.grad) <= opt.tol:
                state["stop"] = "chi"
                raise StopIteration
            if time.perf_counter() - obj.t_start >= opt.max_time:
                state["stop"] = "time"
                raise StopIteration

        if self.method == "slsqp":
            sopts = dict(maxiter=opt.max_iter, ftol=opt.tol ** 2)
            kwargs = dict(method="SLSQP")
        else:
            sopts = dict(maxiter=opt.max_iter, gtol=opt.tol, xtol=max(opt.step_tol, 1e-14))
            kwargs = dict(method="trust-constr", hess=BFGS(exception_strategy="damp_update"))
        sopts.update(self.scipy_options)
        res = minimize(obj.fun_and_grad, z0, jac=True, bounds=Bounds(lo, hi), constraints=constraints,
                       options=sopts, callback=callback, **kwargs)
        nit = int(getattr(res, "nit", state["nit"]) or state["nit"])
        if state["stop"] == "time":
            status = SQPStatus.MAX_TIME
        elif nit >= opt.max_iter:
            status = SQPStatus.MAX_ITER
        else:
            status = SQPStatus.NO_DESCENT
        note = f"scipy: {res.message}"
        if obj.blowups:
            note += f"; {obj.blowups} trial points blew up"
        own = bool(res.success) and state["stop"] is None
        return self.finish(step, np.asarray(res.x, dtype=float), status, nit, note, own_success=own)


# ----------------------------------------------------------------------------- recording
def step_record(result: SQPResult | None) -> dict:
    """The numbers a comparison keeps from the result applied at one step (``None``: the plan was held).

    Returns
    -------
    dict
        ``status``, ``success``, ``nit``, ``nfev``, ``njev``, ``time_qp``,
        ``qp_solves``, ``qp_failures``, ``max_qp_violation``,
        ``kkt_residual``, ``fun`` and ``time_total``; for a held plan (no
        result) ``status`` is ``None`` and the counts are zero.
    """
    r = result
    if r is None:
        return dict(status=None, success=False, nit=0, nfev=0, njev=0, time_qp=0.0, qp_solves=0, qp_failures=0,
                    max_qp_violation=0.0, kkt_residual=math.inf, fun=math.nan, time_total=math.nan)
    return dict(status=SQPStatus(r.status), success=bool(r.success), nit=int(r.nit), nfev=int(r.nfev),
                njev=int(r.njev), time_qp=float(r.time_qp), qp_solves=int(r.qp_solves),
                qp_failures=int(r.qp_failures), max_qp_violation=float(r.max_qp_violation),
                kkt_residual=float(r.kkt_residual), fun=float(r.fun), time_total=float(r.time_total))


class StepRecorder:
    """An optimizer that runs another one and keeps :func:`step_record` of every result at every step.

    The controller calls its optimizer once per step, or again when the
    warm start fails and it restarts cold, or when it restarts from the safe
    plan (:class:`~sqpbmpc.MPCController`'s ``safe_restart``); the plan it
    applies is one of the results at the step's time ``t0``. The closed-loop
    log (:class:`~sqpbmpc.ClosedLoopLog`) says which steps applied a result
    (``ok``), at what time, and the applied result's status, iteration count
    and predicted cost, by which :meth:`record` finds its record.

    Parameters
    ----------
    optimizer : callable
        The optimizer to run (:class:`~sqpbmpc.SQPOptimizer`, :class:`ProjectedGradient`, ...).

    Attributes
    ----------
    records : dict
        ``{t0: [step_record(result), ...]}`` of the calls at every ``t0`` since :meth:`clear`, in call order.
    """

    def __init__(self, optimizer: Callable[..., SQPResult]):
        if not callable(optimizer):
            raise InvalidArgumentError(f"optimizer must be callable, got {type(optimizer).__name__}")
        self.optimizer = optimizer
        self.records: dict[float, list[dict]] = {}

    def __call__(self, problem, x0, t0: float, theta0, tau0, env: Any = None, *, options: SQPOptions | None = None,
                 hessian: Any = None, min_first_interval: float = 0.0) -> SQPResult:
        """Run the wrapped optimizer, record its result at ``t0`` and return the result unchanged."""
        result = self.optimizer(problem, x0, t0, theta0, tau0, env, options=options, hessian=hessian,
                                min_first_interval=min_first_interval)
        self.records.setdefault(float(t0), []).append(step_record(result))
        return result

    def record(self, t0: float, status: int, nit: int, fun: float) -> dict | None:
        """The last record at ``t0`` of a result with this status, iteration count and cost; ``None`` if none."""
        for rec in reversed(self.records.get(float(t0), ())):
            if rec["status"] == status and rec["nit"] == nit and (rec["fun"] == fun or (rec["fun"] != rec["fun"]
                                                                                         and fun != fun)):
                return rec
        return None

    def clear(self) -> None:
        """Forget every record."""
        self.records = {}

    def __repr__(self) -> str:
        return f"StepRecorder({self.optimizer!r})"


# ----------------------------------------------------------------------------- factories
def make_optimizer(method: str, scenario=None, qp_solver: str | Callable = DEFAULT_QP_SOLVER, *,
                   scipy_options: dict | None = None, ipopt_options: dict | None = None) -> Callable[..., SQPResult]:
    """The optimizer of an outer method.

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    scenario : sqpbmpc.problems.Scenario, optional
        The reference scenario (``casadi-ipopt`` transcribes it; the others do not need it).
    qp_solver : str or callable
        QP backend (``sqp`` only).
    scipy_options, ipopt_options : dict, optional
        Further options of the scipy methods and of IPOPT.

    Raises
    ------
    InvalidArgumentError
        For an unknown method, or ``casadi-ipopt`` without a scenario.
    """
    if method == "sqp":
        return SQPOptimizer(qp_solver)
    if method == "projected-gradient":
        return ProjectedGradient()
    if method in ("slsqp", "trust-constr"):
        return ScipyMethod(method, scipy_options)
    if method == "casadi-ipopt":
        if scenario is None:
            raise InvalidArgumentError("casadi-ipopt transcribes a reference scenario: pass it")
        return CasadiIpopt(scenario, ipopt_options=ipopt_options)
    raise InvalidArgumentError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


def make_controller(method: str, scenario, qp_solver: str | Callable = DEFAULT_QP_SOLVER,
                    options: SQPOptions | None = None, *, optimizer: Callable[..., SQPResult] | None = None,
                    **kwargs) -> MPCController:
    """The controller of an outer method for a reference scenario.

    An :class:`~sqpbmpc.MPCController` with the method's optimizer.

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    scenario : sqpbmpc.problems.Scenario
        The scenario (its problem, control period and initial parameters).
    qp_solver : str or callable
        QP backend (``sqp`` only).
    options : SQPOptions, optional
        Tolerance and budgets shared by every method (and the SQP's QP settings).
    optimizer : callable, optional
        The optimizer to run instead of :func:`make_optimizer` ``(method, ...)``,
        e.g. that optimizer wrapped in a :class:`StepRecorder`.
    **kwargs
        ``scipy_options`` and ``ipopt_options`` go to the method
        (:func:`make_optimizer`); the rest to the controller (e.g.
        ``min_first_interval``, ``env_filter``); the scenario's
        ``env_filter`` (if it has one) is passed unless given. Methods other
        than the SQP do not carry a BFGS matrix (``warm_hessian=False``).

    Raises
    ------
    InvalidArgumentError
        For an unknown method.
    UnknownSolverError
        For a QP backend that is not installed.
    """
    sc = scenario
    method_kwargs = {k: kwargs.pop(k) for k in _METHOD_KWARGS if k in kwargs}
    if method not in METHODS:
        raise InvalidArgumentError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if optimizer is None:
        optimizer = make_optimizer(method, sc, qp_solver, **method_kwargs)
    kwargs.setdefault("env_filter", getattr(sc, "env_filter", None))
    if method in QP_METHODS:
        return MPCController(sc.problem, sc.dt, qp_solver=qp_solver, options=options, theta0=sc.theta0,
                             optimizer=optimizer, **kwargs)
    kwargs.setdefault("warm_hessian", False)
    return MPCController(sc.problem, sc.dt, options=options, theta0=sc.theta0, optimizer=optimizer, **kwargs)

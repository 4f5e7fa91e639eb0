r"""Outer methods for one MPC step, side by side with the SQP, as closed-loop controllers.

Every method here minimizes the same cost :math:`J(z)` of the same
:class:`~sqpbmpc.SwitchedProblem` over the same decision vector
:math:`z = (\theta, s)`, :math:`s = \tau - t_0`, with the same adjoint gradient
(:meth:`~sqpbmpc.SwitchedProblem.evaluate` with ``gradient=True``) and the
same feasible set

.. math::

    \Omega = \{ z : \theta_{lb} \le \theta \le \theta_{ub},\
    s_{\min} \le s_1 \le s_2 \le \dots \le s_N \le \Delta \},

where :math:`s_{\min}` is the controller's smallest first interval (one
control period by default). Each is a subclass of
:class:`~sqpbmpc.MPCController`: the warm start is
:meth:`MPCController.shifted_plan <sqpbmpc.MPCController.shifted_plan>`
itself, so every method starts every step from the same kind of plan, and
:func:`~sqpbmpc.simulate_closed_loop` runs them unchanged.

Methods (:data:`METHODS`):

``sqp``
    :func:`~sqpbmpc.solve_sqp` (damped BFGS, QP subproblems through a
    qpsolvers backend): :class:`SQPMethod`, the plain controller with a record
    of every step.
``projected-gradient``
    The first-order method the paper suggests: projected gradient descent with
    an Armijo backtracking search along the projection arc,
    :math:`z(\alpha) = P_\Omega(z - \alpha D g)`, accepted when
    :math:`J(z(\alpha)) \le J(z) + c_1 g^T (z(\alpha) - z)` (Bertsekas,
    *Nonlinear Programming*, 3rd ed., Sec. 2.3). :math:`P_\Omega` is the exact
    projection :meth:`~sqpbmpc.feasible.FeasibleSet.project`; :math:`D = \mathrm{diag}(D_j^2)`
    scales each variable by its typical magnitude (bound range, horizon), as
    the SQP's initial Hessian does. The first trial step of an iteration is
    twice the last accepted one.
``slsqp``, ``trust-constr``
    :func:`scipy.optimize.minimize` with the same gradient, the bounds as
    :class:`~scipy.optimize.Bounds` and the ordering rows
    :math:`s_i - s_{i+1} \le 0` as a :class:`~scipy.optimize.LinearConstraint`
    (``trust-constr`` with a damped BFGS Hessian,
    ``BFGS(exception_strategy="damp_update")``).
``casadi-ipopt``
    The problem transcribed to CasADi and solved by IPOPT
    (:mod:`sqpbmpc.experiments.casadi_baseline`; needs the ``casadi`` extra).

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
before the projection is reported in ``max_qp_violation`` (the field that
holds the QP backend's violation for the SQP). Each step returns an
:class:`~sqpbmpc.SQPResult` whose ``kkt_residual`` is :math:`\chi` at the
applied plan, whichever method produced it.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Sequence

import numpy as np

from ..exceptions import InvalidArgumentError, SimulationError
from ..mpc import MPCController, MPCStep
from ..problem import Evaluation, SwitchedProblem
from ..qp import DEFAULT_QP_SOLVER
from ..options import SQPOptions
from ..result import STATUS_MESSAGES, SQPResult

__all__ = ["METHODS", "QP_METHODS", "SQPMethod", "OuterMethodController", "ProjectedGradientController",
           "ScipyController", "make_controller", "step_record"]

#: The outer methods a comparison can run, in report order.
METHODS = ("sqp", "projected-gradient", "slsqp", "trust-constr", "casadi-ipopt")
#: The methods that solve QP subproblems through a qpsolvers backend.
QP_METHODS = ("sqp",)

#: Cost returned to scipy for a point whose simulation blows up (a rejected trial).
_BLOWUP_COST = 1e12
#: Status of a stop on a small relative decrease (``SQPOptions.ftol``), as :func:`~sqpbmpc.solve_sqp` reports it.
_FTOL_STATUS = 7
#: Statuses that count as converged.
_CONVERGED = (0, 1, _FTOL_STATUS)


def _small_decrease(options: SQPOptions, f_old: float, f_new: float) -> bool:
    """The SQP's ``ftol`` test: an accepted step lowered the cost by at most ``ftol * max(1, |J|)``."""
    ftol = getattr(options, "ftol", 0.0)
    return ftol > 0.0 and f_old - f_new <= ftol * max(1.0, abs(f_new))


def step_record(step: MPCStep, solve_time: float | None = None) -> dict:
    """The per-step numbers a comparison keeps from one controller step.

    Returns
    -------
    dict
        ``ok``, ``status``, ``success``, ``nit``, ``nfev``, ``njev``,
        ``time_qp``, ``qp_solves``, ``qp_failures``, ``max_qp_violation``,
        ``kkt_residual``, ``fun``, ``time_total`` and ``message``.
    """
    r = step.result
    if r is None:
        return dict(ok=False, status=-2, success=False, nit=0, nfev=0, njev=0, time_qp=0.0, qp_solves=0,
                    qp_failures=0, max_qp_violation=0.0, kkt_residual=math.inf, fun=math.nan,
                    time_total=math.nan if solve_time is None else solve_time, message=step.message)
    return dict(ok=bool(step.ok), status=int(r.status), success=bool(r.success), nit=int(r.nit),
                nfev=int(r.nfev), njev=int(r.njev), time_qp=float(r.time_qp), qp_solves=int(r.qp_solves),
                qp_failures=int(r.qp_failures), max_qp_violation=float(r.max_qp_violation),
                kkt_residual=float(r.kkt_residual), fun=float(r.fun), time_total=float(r.time_total),
                message=step.message)


class _Recorded:
    """Mixin: keep :func:`step_record` of every step in ``self.records``."""

    records: list

    def reset(self) -> None:
        super().reset()
        self.records = []

    def step(self, x, t: float, env: Any = None) -> MPCStep:
        step = super().step(x, t, env)
        self.records.append(step_record(step))
        return step


class SQPMethod(_Recorded, MPCController):
    """The SQP controller (:class:`~sqpbmpc.MPCController`, unchanged) with a record of every step.

    Attributes
    ----------
    method : str
        ``"sqp"``.
    records : list of dict
        :func:`step_record` of every step since the last :meth:`reset`.
    """

    method = "sqp"


class OuterMethodController(_Recorded, MPCController):
    """Base of the controllers whose steps another outer method solves.

    A subclass implements :meth:`solve`. The step itself is
    :meth:`MPCController.step <sqpbmpc.MPCController.step>`, unchanged: the
    warm start from :meth:`~sqpbmpc.MPCController.shifted_plan`, the sensor
    filter, the plan guard, the held plan and the step's status and faults are
    the SQP controller's; only the solve of the warm-started plan (and of the
    cold restart from the initial plan when the warm start cannot be
    simulated) is this method's. Parameters are those of
    :class:`~sqpbmpc.MPCController` without the QP backend.
    """

    method = "abstract"

    def __init__(self, problem: SwitchedProblem, dt: float, options: SQPOptions | None = None,
                 theta0: Sequence | None = None, min_first_interval: float | None = None,
                 max_iter: int | None = None, max_time: float | None = None,
                 env_filter: Callable[[Any], tuple[Any, str]] | None = None):
        super().__init__(problem, dt, options=options, theta0=theta0, min_first_interval=min_first_interval,
                         max_iter=max_iter, max_time=max_time, warm_hessian=False, env_filter=env_filter)
        self.qp_solver = None

    # The feasible set of one step, in relative switch times.
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        P = self.problem
        N = P.n_switches
        lo = np.concatenate((P.params_lower, np.full(N, self.min_first_interval)))
        hi = np.concatenate((P.params_upper, np.full(N, P.horizon)))
        return lo, hi

    def project(self, z: np.ndarray) -> np.ndarray:
        """The exact projection of ``z`` onto the feasible set of a step."""
        return self._feasible.project(z)

    def violation(self, z: np.ndarray) -> float:
        """Largest violation of the bounds and the ordering by ``z`` (0 when feasible)."""
        lo, hi = self._bounds()
        s = z[self.problem.layout.n_theta:]
        v = max(float(np.max(lo - z, initial=0.0)), float(np.max(z - hi, initial=0.0)))
        if s.size > 1:
            v = max(v, float(np.max(s[:-1] - s[1:])))
        return max(v, 0.0)

    def chi(self, z: np.ndarray, g: np.ndarray) -> float:
        """The projected-gradient norm :math:`\\|P_\\Omega(z - g) - z\\|_\\infty`, as the SQP measures it."""
        return float(np.max(np.abs(self.project(z - g) - z), initial=0.0))

    def solve(self, x: np.ndarray, t: float, theta: list, tau: np.ndarray, env: Any) -> SQPResult:
        """Optimize the plan of one step from ``(theta, tau)`` (absolute switch times); see the subclasses.

        Returns an :class:`~sqpbmpc.SQPResult` with status 6 when the start cannot be simulated.
        """
        raise NotImplementedError

    def optimize(self, x, t, theta, tau, env, hessian, options) -> SQPResult:
        """The hook of :meth:`MPCController.step`: this method instead of the SQP."""
        return self.solve(x, t, theta, tau, env)

    # ------------------------------------------------------------ helpers
    def _objective(self, x: np.ndarray, t: float, env: Any) -> "_Objective":
        return _Objective(self.problem, x, t, env)

    def _start(self, theta, tau, t) -> np.ndarray:
        lay = self.problem.layout
        return self.project(np.concatenate((lay.pack_theta(theta), np.asarray(tau, dtype=float) - t)))

    def _result(self, obj: "_Objective", t: float, z: np.ndarray, ev: Evaluation | None, status: int,
                nit: int, note: str = "", violation: float = 0.0, success: bool | None = None) -> SQPResult:
        lay = self.problem.layout
        nt, n = lay.n_theta, lay.size
        g = ev.grad if ev is not None and ev.grad is not None else np.full(n, np.nan)
        msg = STATUS_MESSAGES[status] + (f"; {note}" if note else "")
        tau = t + z[nt:]
        return SQPResult(
            theta=lay.unpack_theta(z), tau=tau, fun=ev.fun if ev is not None else math.nan,
            x=np.concatenate((z[:nt], tau)), jac=g, success=status in _CONVERGED if success is None else success,
            status=status, message=f"{self.method}: {msg}", nit=nit, nfev=obj.nfev, njev=obj.njev,
            kkt_residual=self.chi(z, g) if ev is not None else math.inf, max_qp_violation=float(violation),
            qp_failures=0, qp_solves=0, fallbacks=[], hessian=np.zeros((0, 0)), time_simulation=obj.t_sim,
            time_adjoint=obj.t_adj, time_qp=0.0, time_total=time.perf_counter() - obj.t_start,
            trajectory=ev.trajectory if ev is not None else None, z=z.copy(),
        )

    def _finish(self, obj: "_Objective", t: float, z: np.ndarray, status: int, nit: int, note: str = "",
                own_success: bool = False) -> SQPResult:
        """Project a returned point, evaluate it, and classify the outcome.

        ``status`` 0 when :math:`\\chi \\le` ``tol`` at the projected point,
        else 0 too when the method itself reported convergence (its own test),
        else the given ``status``.
        """
        viol = self.violation(z)
        zp = self.project(z)
        ev = obj(zp, True)
        if ev is None:
            return self._result(obj, t, zp, None, 6, nit, "the returned plan could not be simulated", viol)
        chi = self.chi(zp, ev.grad)
        if chi <= self.options.tol:
            status = 0
        elif status in _CONVERGED:
            pass
        elif own_success:
            status = 0
            note = (note + "; " if note else "") + f"converged by its own test (chi = {chi:.2e})"
        return self._result(obj, t, zp, ev, status, nit, note, viol)


class _Objective:
    """The cost and gradient of one step, counted and timed; ``None`` when the simulation blows up."""

    def __init__(self, problem: SwitchedProblem, x0: np.ndarray, t0: float, env: Any):
        self.problem, self.x0, self.t0, self.env = problem, x0, t0, env
        self.nfev = self.njev = self.blowups = 0
        self.t_sim = self.t_adj = 0.0
        self.t_start = time.perf_counter()
        self._recent: dict[bytes, Evaluation] = {}

    def __call__(self, z: np.ndarray, gradient: bool) -> Evaluation | None:
        try:
            ev = self.problem.evaluate(self.x0, self.t0, z, self.env, gradient=gradient)
        except SimulationError:
            self.nfev += 1
            self.blowups += 1
            return None
        self.nfev += 1
        self.njev += int(gradient)
        self.t_sim += ev.time_forward
        self.t_adj += ev.time_backward
        if gradient:
            if len(self._recent) >= 8:
                self._recent.pop(next(iter(self._recent)))
            self._recent[np.asarray(z, dtype=float).tobytes()] = ev
        return ev

    def fun_and_grad(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """``(J, grad J)`` for scipy; a blow-up is a huge cost with a zero gradient (a rejected trial)."""
        z = np.asarray(z, dtype=float)
        ev = self(z, True)
        if ev is None:
            return _BLOWUP_COST, np.zeros_like(z)
        return ev.fun, ev.grad

    def cached(self, z: np.ndarray) -> Evaluation | None:
        """The evaluation with gradient at exactly ``z``, if one of the last few was there."""
        return self._recent.get(np.asarray(z, dtype=float).tobytes())


class ProjectedGradientController(OuterMethodController):
    r"""Projected gradient descent with Armijo steps along the projection arc.

    Iteration: :math:`z(\alpha) = P_\Omega(z - \alpha D g)` with the exact
    projection, :math:`D = \mathrm{diag}(D_j^2)` from each variable's typical
    magnitude, and backtracking (factor ``options.backtrack``, at most
    ``options.max_backtracks`` times) until
    :math:`J(z(\alpha)) \le J(z) + c_1 g^T (z(\alpha) - z)`,
    :math:`c_1` = ``options.armijo``. The first trial of an iteration is
    twice the last accepted :math:`\alpha` (1 at the first iteration).
    Stops on the tests of :func:`~sqpbmpc.solve_sqp` (``tol``, ``step_tol``,
    ``ftol``, ``max_iter``, ``max_time``), with its status codes
    (:data:`~sqpbmpc.STATUS_MESSAGES`).
    """

    method = "projected-gradient"

    def solve(self, x, t, theta, tau, env) -> SQPResult:
        opt = self.options
        obj = self._objective(x, t, env)
        D = self.problem.variable_scale ** 2
        z = self._start(theta, tau, t)
        ev = obj(z, True)
        if ev is None:
            return self._result(obj, t, z, None, 6, 0, "the initial plan could not be simulated")
        alpha = 1.0
        status, nit = 2, 0
        while nit < opt.max_iter:
            g = ev.grad
            if self.chi(z, g) <= opt.tol:
                status = 0
                break
            if time.perf_counter() - obj.t_start >= opt.max_time:
                status = 3
                break
            a = min(2.0 * alpha, 1e6)
            accepted = None
            for _ in range(opt.max_backtracks + 1):
                trial = self.project(z - a * D * g)
                slope = float(g @ (trial - z))
                if slope >= 0.0:  # the projected step is no descent: z is (numerically) stationary
                    break
                tev = obj(trial, False)
                if tev is not None and tev.fun <= ev.fun + opt.armijo * slope:
                    accepted = trial
                    break
                a *= opt.backtrack
            if accepted is None:
                status = 5
                break
            new = obj(accepted, True)
            if new is None:
                status = 5
                break
            step = accepted - z
            f_old = ev.fun
            z, ev, alpha = accepted, new, a
            nit += 1
            if np.max(np.abs(step)) <= opt.step_tol:
                status = 1
                break
            if _small_decrease(opt, f_old, ev.fun):
                status = _FTOL_STATUS
                break
        else:
            if self.chi(z, ev.grad) <= opt.tol:
                status = 0
        return self._result(obj, t, z, ev, status, nit)


class ScipyController(OuterMethodController):
    """:func:`scipy.optimize.minimize` (``SLSQP`` or ``trust-constr``) on the same problem and gradient.

    Parameters
    ----------
    problem, dt, options, theta0, min_first_interval, max_iter, max_time, env_filter
        As for :class:`OuterMethodController`.
    method : {"slsqp", "trust-constr"}
        The scipy method.
    scipy_options : dict, optional
        Further options for the scipy method (they override the defaults below).

    Notes
    -----
    ``maxiter`` is ``options.max_iter``; SLSQP gets ``ftol = tol**2`` and
    trust-constr ``gtol = tol``, ``xtol = step_tol``; both also stop through
    their callback on the SQP's first-order test :math:`\\chi \\le` ``tol``
    or the wall-time budget. The SQP's ``ftol`` test is not applied: it
    judges accepted line-search steps, and the iterates of these methods are
    not monotone in the cost (SLSQP's may rise, trust-constr's first ones
    are short by design). A trial point whose simulation blows up gets a
    huge cost and a zero gradient (the methods reject it).
    """

    def __init__(self, problem: SwitchedProblem, dt: float, options: SQPOptions | None = None,
                 theta0: Sequence | None = None, min_first_interval: float | None = None,
                 max_iter: int | None = None, max_time: float | None = None,
                 env_filter: Callable[[Any], tuple[Any, str]] | None = None, method: str = "slsqp",
                 scipy_options: dict | None = None):
        if method not in ("slsqp", "trust-constr"):
            raise InvalidArgumentError(f"unknown scipy method {method!r}; choose 'slsqp' or 'trust-constr'")
        super().__init__(problem, dt, options, theta0, min_first_interval, max_iter, max_time, env_filter)
        self.method = method
        self.scipy_options = dict(scipy_options or {})

    def solve(self, x, t, theta, tau, env) -> SQPResult:
        from scipy.optimize import BFGS, Bounds, LinearConstraint, minimize

        opt = self.options
        P = self.problem
        nt, N, n = P.layout.n_theta, P.n_switches, P.layout.size
        obj = self._objective(x, t, env)
        z0 = self._start(theta, tau, t)
        if obj(z0, False) is None:
            return self._result(obj, t, z0, None, 6, 0, "the initial plan could not be simulated")
        lo, hi = self._bounds()
        constraints = []
        if N > 1:
            A = np.zeros((N - 1, n))
            for k in range(N - 1):
                A[k, nt + k], A[k, nt + k + 1] = 1.0, -1.0
            constraints.append(LinearConstraint(A, -np.inf, 0.0))
        state = {"nit": 0, "stop": None}

        def callback(intermediate_result):
            # The SQP's first-order test at every feasible iterate, and the time budget.
            state["nit"] += 1
            z = np.asarray(intermediate_result.x, dtype=float)
            ev = obj.cached(z)
            if ev is not None and self.violation(z) <= 1e-12 and self.chi(z, ev.grad) <= opt.tol:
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
            status = 3
        elif nit >= opt.max_iter:
            status = 2
        else:
            status = 5
        note = f"scipy: {res.message}"
        if obj.blowups:
            note += f"; {obj.blowups} trial points blew up"
        own = bool(res.success) and state["stop"] is None
        return self._finish(obj, t, np.asarray(res.x, dtype=float), status, nit, note, own_success=own)


def make_controller(method: str, scenario, qp_solver: str | Callable | None = DEFAULT_QP_SOLVER,
                    options: SQPOptions | None = None, **kwargs) -> MPCController:
    """The controller of an outer method for a reference scenario.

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
    **kwargs
        Passed to the controller's class (e.g. ``scipy_options``, ``ipopt_options``); the
        scenario's ``env_filter`` (if it has one) is passed unless given.

    Raises
    ------
    InvalidArgumentError
        For an unknown method.
    UnknownSolverError
        For a QP backend that is not installed.
    """
    sc = scenario
    kwargs.setdefault("env_filter", getattr(sc, "env_filter", None))
    if method == "sqp":
        return SQPMethod(sc.problem, sc.dt, qp_solver=qp_solver, options=options, theta0=sc.theta0, **kwargs)
    if method == "projected-gradient":
        return ProjectedGradientController(sc.problem, sc.dt, options=options, theta0=sc.theta0, **kwargs)
    if method in ("slsqp", "trust-constr"):
        return ScipyController(sc.problem, sc.dt, options=options, theta0=sc.theta0, method=method, **kwargs)
    if method == "casadi-ipopt":
        from .casadi_baseline import CasadiController

        return CasadiController(sc, options=options, **kwargs)
    raise InvalidArgumentError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")

r"""What every outer method other than the SQP shares: the optimizer frame of one MPC step.

An outer method is an *optimizer* in the sense of
:class:`~sqpbmpc.MPCController` (its ``optimizer=`` argument): a callable

``optimizer(problem, x0, t0, theta0, tau0, env, *, options, hessian, min_first_interval) -> SQPResult``

that optimizes one step's plan. :class:`OuterMethod` is the frame of the
methods of :mod:`sqpbmpc.experiments.methods` and
:mod:`sqpbmpc.experiments.casadi_baseline`: it sets up the step (the counted,
timed objective :class:`Objective`, the feasible set in relative switch
times, the projected start), and turns what a method returns into an
:class:`~sqpbmpc.SQPResult`: the returned point is projected onto the
feasible set :math:`\Omega` (:meth:`~sqpbmpc.feasible.FeasibleSet.project`),
its violation before the projection is measured by
:func:`~sqpbmpc.feasible.plan_violation` (the one measure of a plan's
linear-constraint violation) and reported as ``max_qp_violation``, and the
projected plan is evaluated with the problem's own simulation and adjoint,
so that ``fun`` and ``kkt_residual`` (the projected-gradient norm
:math:`\chi(z) = \|P_\Omega(z - g) - z\|_\infty`) mean the same for every
method.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..exceptions import SimulationError
from ..feasible import plan_violation
from ..options import SQPOptions
from ..problem import Evaluation, SwitchedProblem
from ..result import STATUS_MESSAGES, SQPResult, SQPStatus

__all__ = ["OuterMethod", "Objective", "StepProblem", "small_decrease"]

#: Cost returned to scipy for a point whose simulation blows up (a rejected trial).
BLOWUP_COST = 1e12


def small_decrease(options: SQPOptions, f_old: float, f_new: float) -> bool:
    """The SQP's ``ftol`` test: an accepted step lowered the cost by at most ``ftol * max(1, |J|)``."""
    ftol = getattr(options, "ftol", 0.0)
    return ftol > 0.0 and f_old - f_new <= ftol * max(1.0, abs(f_new))


class Objective:
    """The cost and gradient of one step, counted and timed; ``None`` when the simulation blows up."""

    def __init__(self, problem: SwitchedProblem, x0: np.ndarray, t0: float, env: Any):
        self.problem, self.x0, self.t0, self.env = problem, x0, t0, env
        self.nfev = self.njev = self.blowups = 0
        self.t_sim = self.t_adj = 0.0
        self.t_start = time.perf_counter()
        self._recent: dict[bytes, Evaluation] = {}

    def __call__(self, z: np.ndarray, gradient: bool) -> Evaluation | None:
        """Evaluate the cost at ``z`` (with its gradient if asked), counted; ``None`` if the simulation blows up."""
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
            return BLOWUP_COST, np.zeros_like(z)
        assert ev.grad is not None  # evaluated with its gradient
        return ev.fun, ev.grad

    def cached(self, z: np.ndarray) -> Evaluation | None:
        """The evaluation with gradient at exactly ``z``, if one of the last few was there."""
        return self._recent.get(np.asarray(z, dtype=float).tobytes())


class StepProblem:
    """One MPC step as an outer method sees it: objective, feasible set and measures, in relative times.

    Attributes
    ----------
    problem : SwitchedProblem
    x, t, env
        State, start of the horizon and sensor data of the step.
    options : SQPOptions
        Tolerance and budgets of the step.
    min_first_interval : float
        :math:`s_{\\min}`.
    objective : Objective
        The counted cost and gradient (its clock started with the step).
    """

    def __init__(self, problem: SwitchedProblem, x: np.ndarray, t: float, env: Any, options: SQPOptions,
                 min_first_interval: float):
        self.problem, self.x, self.t, self.env = problem, x, t, env
        self.options = options
        self.min_first_interval = float(min_first_interval)
        self.feasible = problem.feasible_set(self.min_first_interval)
        self.objective = Objective(problem, x, t, env)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``z = (theta, tau - t0)``: the parameter bounds, ``[s_min, Delta]``."""
        P = self.problem
        N = P.n_switches
        lo = np.concatenate((P.params_lower, np.full(N, self.min_first_interval)))
        hi = np.concatenate((P.params_upper, np.full(N, P.horizon)))
        return lo, hi

    def project(self, z: np.ndarray) -> np.ndarray:
        """The exact projection of ``z`` onto the feasible set of the step."""
        return self.feasible.project(z)

    def violation(self, z: np.ndarray) -> float:
        """:func:`~sqpbmpc.feasible.plan_violation` of ``z`` (0 when it meets every linear constraint)."""
        lay = self.problem.layout
        return plan_violation(self.problem, self.t, lay.unpack_theta(z), self.t + z[lay.n_theta:],
                              self.min_first_interval)

    def chi(self, z: np.ndarray, g: np.ndarray) -> float:
        """The projected-gradient norm :math:`\\|P_\\Omega(z - g) - z\\|_\\infty`, as the SQP measures it."""
        return float(np.max(np.abs(self.project(z - g) - z), initial=0.0))

    def start(self, theta, tau) -> np.ndarray:
        """The projected initial point ``(theta, tau - t0)``."""
        lay = self.problem.layout
        return self.project(np.concatenate((lay.pack_theta(theta), np.asarray(tau, dtype=float) - self.t)))


class OuterMethod:
    """The frame of an outer method: an optimizer for :class:`~sqpbmpc.MPCController` (``optimizer=``).

    A method implements :meth:`solve`; :meth:`__call__` has the optimizer
    signature of :class:`~sqpbmpc.SQPOptimizer`. The method ignores the
    carried BFGS matrix (``hessian``): the controller that runs it is built
    with ``warm_hessian=False`` (:func:`~sqpbmpc.experiments.methods.make_controller`).

    Attributes
    ----------
    method : str
        The method's name, the prefix of every result's ``message``.
    """

    method = "outer"

    def __call__(self, problem: SwitchedProblem, x0, t0: float, theta0, tau0, env: Any = None, *,
                 options: SQPOptions | None = None, hessian: Any = None,
                 min_first_interval: float = 0.0) -> SQPResult:
        """Optimize the plan of one step from ``(theta0, tau0)`` (absolute switch times).

        Returns an :class:`~sqpbmpc.SQPResult` with status
        :attr:`~sqpbmpc.SQPStatus.SIMULATION_FAILED` when the start cannot be simulated.
        """
        options = SQPOptions.for_mpc() if options is None else options
        x = np.asarray(x0, dtype=float)
        step = StepProblem(problem, x, float(t0), env, options, min_first_interval if problem.n_switches else 0.0)
        return self.solve(step, theta0, tau0)

    def solve(self, step: StepProblem, theta0, tau0) -> SQPResult:
        """Optimize one step; see the methods."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    # ------------------------------------------------------------ results
    def result(self, step: StepProblem, z: np.ndarray, ev: Evaluation | None, status: SQPStatus, nit: int,
               note: str = "", violation: float = 0.0) -> SQPResult:
        """The :class:`~sqpbmpc.SQPResult` of the plan ``z`` (relative times) with its evaluation ``ev``."""
        obj = step.objective
        lay = step.problem.layout
        nt, n = lay.n_theta, lay.size
        status = SQPStatus(status)
        g = ev.grad if ev is not None and ev.grad is not None else np.full(n, np.nan)
        msg = STATUS_MESSAGES[status] + (f"; {note}" if note else "")
        tau = step.t + z[nt:]
        return SQPResult(
            theta=lay.unpack_theta(z), tau=tau, fun=ev.fun if ev is not None else math.nan,
            x=np.concatenate((z[:nt], tau)), jac=g, success=status.converged, status=status,
            message=f"{self.method}: {msg}", nit=nit, nfev=obj.nfev, njev=obj.njev,
            kkt_residual=step.chi(z, g) if ev is not None else math.inf, max_qp_violation=float(violation),
            qp_failures=0, qp_solves=0, fallbacks=[], hessian=np.zeros((0, 0)), time_simulation=obj.t_sim,
            time_adjoint=obj.t_adj, time_qp=0.0, time_total=time.perf_counter() - obj.t_start,
            trajectory=ev.trajectory if ev is not None else None, z=z.copy(),
        )

    def finish(self, step: StepProblem, z: np.ndarray, status: SQPStatus, nit: int, note: str = "",
               own_success: bool = False) -> SQPResult:
        """Project a returned point, evaluate it, and classify the outcome.

        The status is :attr:`~sqpbmpc.SQPStatus.CONVERGED` when :math:`\\chi \\le`
        ``tol`` at the projected point, or when the method itself reported
        convergence (``own_success``, its own test); otherwise the given
        ``status`` (kept when it is a convergence status already).
        """
        viol = step.violation(z)
        zp = step.project(z)
        ev = step.objective(zp, True)
        if ev is None:
            return self.result(step, zp, None, SQPStatus.SIMULATION_FAILED, nit,
                               "the returned plan could not be simulated", viol)
        assert ev.grad is not None  # evaluated with its gradient
        chi = step.chi(zp, ev.grad)
        status = SQPStatus(status)
        if chi <= step.options.tol:
            status = SQPStatus.CONVERGED
        elif status.converged:
            pass
        elif own_success:
            status = SQPStatus.CONVERGED
            note = (note + "; " if note else "") + f"converged by its own test (chi = {chi:.2e})"
        return self.result(step, zp, ev, status, nit, note, viol)

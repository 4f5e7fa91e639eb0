"""What the SQP returns: :class:`SQPResult`, read like :class:`scipy.optimize.OptimizeResult`, and its status codes."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

__all__ = ["SQPStatus", "STATUS_MESSAGES", "SQPResult"]


class SQPStatus(IntEnum):
    """Why :func:`~sqpbmpc.solve_sqp` stopped (:attr:`SQPResult.status`); the values are stable."""

    #: An intermediate result handed to the callback.
    IN_PROGRESS = -1
    #: Converged: the first-order optimality measure is below ``tol``.
    CONVERGED = 0
    #: Converged: the accepted step is below ``step_tol``.
    SMALL_STEP = 1
    #: Stopped: the iteration budget was reached (``max_iter``; ``max_iter_nonlinear`` with nonlinear constraints).
    MAX_ITER = 2
    #: Stopped: the time budget ``max_time`` was reached.
    MAX_TIME = 3
    #: Stopped by the callback (it raised :class:`StopIteration`).
    CALLBACK = 4
    #: Stopped: no descent step was found.
    NO_DESCENT = 5
    #: Failed: the initial plan could not be simulated.
    SIMULATION_FAILED = 6
    #: Converged: the relative cost decrease of a step is below ``ftol``.
    SMALL_DECREASE = 7
    #: Failed: the initial plan could not be made to meet the linear constraints.
    INFEASIBLE_START = 8
    #: Failed: the nonlinear constraints are violated and no step reduces their violation
    #: (a stationary point of the violation: locally infeasible).
    LOCALLY_INFEASIBLE = 9

    @property
    def converged(self) -> bool:
        """Whether this status is one of the convergence tests."""
        return self in _CONVERGED


_CONVERGED = frozenset((SQPStatus.CONVERGED, SQPStatus.SMALL_STEP, SQPStatus.SMALL_DECREASE))


#: Status codes of :class:`SQPResult` and their meaning.
STATUS_MESSAGES: dict[int, str] = {
    SQPStatus.IN_PROGRESS: "in progress (intermediate result handed to the callback)",
    SQPStatus.CONVERGED: "converged: projected-gradient norm below tol",
    SQPStatus.SMALL_STEP: "converged: step below step_tol",
    SQPStatus.SMALL_DECREASE: "converged: relative cost decrease below ftol",
    SQPStatus.INFEASIBLE_START: "failed: the initial plan could not be made to meet the linear constraints",
    SQPStatus.MAX_ITER: "stopped: iteration budget reached",
    SQPStatus.MAX_TIME: "stopped: time budget max_time reached",
    SQPStatus.CALLBACK: "stopped by the callback",
    SQPStatus.NO_DESCENT: "stopped: no descent step found (line search and gradient step, or trust region, failed)",
    SQPStatus.SIMULATION_FAILED: "failed: the initial plan could not be simulated",
    SQPStatus.LOCALLY_INFEASIBLE: "failed: locally infeasible (no step reduces the nonlinear constraints' violation)",
}


@dataclass
class SQPResult:
    """Outcome of :func:`solve_sqp`, read like :class:`scipy.optimize.OptimizeResult`.

    Attributes
    ----------
    theta : list of ndarray
        Optimized parameters of every interval.
    tau : ndarray
        Optimized absolute switch times.
    fun : float
        Cost at the returned plan.
    x : ndarray
        The returned plan as one vector ``(theta, tau)`` with absolute switch times.
    jac : ndarray
        :math:`\\nabla J` at ``x``.
    success : bool
        Whether a convergence test was met (:attr:`SQPStatus.converged`).
    status : SQPStatus
        Why the solver stopped (an :class:`int`; see :data:`STATUS_MESSAGES`).
    message : str
        Why the solver stopped, plus notes on recoveries.
    nit : int
        SQP iterations.
    nfev, njev : int
        Cost evaluations (line-search trials included) and gradient evaluations.
    kkt_residual : float
        Projected-gradient norm :math:`\\chi` at the returned plan.
    max_qp_violation : float
        Largest constraint violation of any point a QP backend returned, before projection.
    qp_failures : int
        QP solves that failed (the fallback then took over).
    qp_solves : int
        QP solves attempted.
    fallbacks : list of str
        Which fallback produced each recovered step (a backend name or ``"gradient"``).
    hessian : ndarray
        The final BFGS matrix (to warm-start the next solve).
    time_simulation, time_adjoint, time_qp, time_total : float
        Seconds spent in forward simulations, adjoint sweeps, QP backends, and overall.
    trajectory : Trajectory
        The simulated returned plan.
    z : ndarray or None
        The returned plan as the relative decision vector ``(theta, tau - t0)``.
    constraint_violation : float
        Largest violation of the nonlinear constraints at the returned plan, as
        the SQP sees them (each path constraint's KS aggregate, an upper bound
        of its largest node value: :func:`~sqpbmpc.adjoint.nonlinear_constraints`);
        linear constraints always hold exactly.
    """

    theta: list
    tau: np.ndarray
    fun: float
    x: np.ndarray
    jac: np.ndarray
    success: bool
    status: int
    message: str
    nit: int
    nfev: int
    njev: int
    kkt_residual: float
    max_qp_violation: float
    qp_failures: int
    qp_solves: int
    fallbacks: list
    hessian: np.ndarray
    time_simulation: float
    time_adjoint: float
    time_qp: float
    time_total: float
    trajectory: Any = None
    z: np.ndarray | None = None  # relative decision vector (theta, tau - t0)
    constraint_violation: float = 0.0

    def __repr__(self) -> str:
        return (f"SQPResult(status={self.status}, success={self.success}, fun={self.fun:.10g}, "
                f"nit={self.nit}, kkt_residual={self.kkt_residual:.3e}, message={self.message!r})")

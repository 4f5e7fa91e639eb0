r"""Receding-horizon control: the controller step, the warm start, the closed loop.

At time :math:`t_0` the controller solves the SQP over the horizon
:math:`[t_0, t_0 + \Delta]`, applies the behavior that is active at
:math:`t_0` with its optimized parameters for one control period ``dt``,
and at the next step warm-starts from the previous solution shifted in time:
switch times stay absolute; an interval whose end :math:`\tau_{i+1}` has
passed retires, the later intervals move up one place, and a new
zero-length interval (with the parameters of the last one) is appended at the
end of the horizon, so the string keeps its length. The BFGS matrix is carried
along with the same shift.

By default the first interval must last at least one control period,
:math:`\tau_1 \ge t_0 + dt`: otherwise a plan could apply parameters that the
optimization never saw (a zero-length first interval has no effect on the
cost).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from .exceptions import InvalidArgumentError, SQPBMPCError
from .hessian import DampedBFGS
from .problem import SwitchedProblem
from .qp import project_feasible, resolve_backend
from .sqp import SQPOptions, SQPResult, _variable_scale, solve_sqp

__all__ = ["MPCController", "MPCStep"]


@dataclass(frozen=True)
class MPCStep:
    """What the controller decided at one step.

    Attributes
    ----------
    theta : ndarray
        Parameters of the behavior to apply now.
    behavior : int
        Index (in ``problem.behaviors``) of the interval whose behavior to apply now.
    plan_theta : list of ndarray
        The whole planned string of parameters.
    plan_tau : ndarray
        The planned absolute switch times.
    result : SQPResult or None
        The SQP's result (``None`` if the SQP raised).
    ok : bool
        Whether the plan came from the SQP (``False``: the previous plan,
        shifted, was returned instead).
    message : str
        What happened.
    """

    theta: np.ndarray
    behavior: int
    plan_theta: list
    plan_tau: np.ndarray
    result: SQPResult | None
    ok: bool
    message: str


class MPCController:
    """Receding-horizon controller over a :class:`~sqpbmpc.SwitchedProblem`.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem solved at every step (immutable; the loop state lives here).
    dt : float
        Control period.
    qp_solver : str or callable, default "osqp"
        QP backend (see :func:`~sqpbmpc.solve_sqp`).
    options : SQPOptions, optional
        SQP settings for every step (default :meth:`SQPOptions.for_mpc`).
    theta0 : sequence of N + 1 array_like, optional
        Parameters for the first step (default: the middle of finite bounds, else 0).
    min_first_interval : float or None, optional
        Lower bound on :math:`\\tau_1 - t_0`; ``None`` means ``dt``; ``0`` switches it off.
    max_iter : int, optional
        Per-step iteration budget (overrides ``options.max_iter``).
    max_time : float, optional
        Per-step wall-time budget in seconds (overrides ``options.max_time``).
    warm_hessian : bool, default True
        Carry the BFGS matrix from step to step.
    """

    def __init__(self, problem: SwitchedProblem, dt: float, qp_solver: str | Callable = "osqp",
                 options: SQPOptions | None = None, theta0: Sequence | None = None,
                 min_first_interval: float | None = None, max_iter: int | None = None,
                 max_time: float | None = None, warm_hessian: bool = True):
        if not isinstance(problem, SwitchedProblem):
            raise InvalidArgumentError(f"problem must be a SwitchedProblem, not {type(problem).__name__}")
        try:
            dt = float(dt)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(f"dt must be a number, got {dt!r}") from exc
        if not (0.0 < dt <= problem.horizon) or not math.isfinite(dt):
            raise InvalidArgumentError(f"dt must lie in (0, horizon = {problem.horizon}], got {dt}")
        resolve_backend(qp_solver)
        options = SQPOptions.for_mpc() if options is None else options
        if not isinstance(options, SQPOptions):
            raise InvalidArgumentError(f"options must be an SQPOptions, not {type(options).__name__}")
        changes = {}
        if max_iter is not None:
            changes["max_iter"] = max_iter
        if max_time is not None:
            changes["max_time"] = max_time
        self.options = options.replace(**changes) if changes else options
        self.problem = problem
        self.dt = dt
        self.qp_solver = qp_solver
        first = dt if min_first_interval is None else float(min_first_interval)
        if not (0.0 <= first <= problem.horizon):
            raise InvalidArgumentError(f"min_first_interval must lie in [0, horizon], got {first}")
        self.min_first_interval = first if problem.n_switches else 0.0
        lb, ub = problem.params_lower, problem.params_upper
        mid = np.where(np.isfinite(lb) & np.isfinite(ub), 0.5 * (lb + ub),
                       np.clip(0.0, lb, ub))
        self._theta_init = (problem.layout.unpack_theta(mid) if theta0 is None
                            else problem.layout.unpack_theta(problem.validate_theta(theta0)))
        self.warm_hessian = bool(warm_hessian)
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan and the curvature (the next step starts cold)."""
        self._theta: list | None = None
        self._tau: np.ndarray | None = None
        self._hessian: np.ndarray | None = None
        self.steps = 0
        self.failures = 0

    @property
    def plan(self) -> tuple[list, np.ndarray] | None:
        """The last plan ``(theta, tau)``, or ``None`` before the first step."""
        if self._theta is None:
            return None
        return [th.copy() for th in self._theta], self._tau.copy()

    # ----------------------------------------------------------------- shift
    def initial_plan(self, t: float) -> tuple[list, np.ndarray]:
        """The cold-start plan at ``t``: initial parameters, switch times evenly spaced."""
        N, H = self.problem.n_switches, self.problem.horizon
        tau = np.maximum(t + H * np.arange(1, N + 1) / (N + 1), t + self.min_first_interval)
        return [th.copy() for th in self._theta_init], np.minimum(tau, t + H)

    def shifted_plan(self, t: float) -> tuple[list, np.ndarray, np.ndarray | None]:
        """The previous plan moved to a horizon starting at ``t``, and the matching Hessian.

        Intervals that ended at or before ``t`` retire; the remaining ones keep
        their absolute switch times; retired places are refilled at the end with
        zero-length intervals carrying the parameters of the last interval (or
        the initial parameters where the sizes differ). The result is projected
        onto the feasible set of the new horizon.
        """
        P = self.problem
        N, H = P.n_switches, P.horizon
        lay = P.layout
        if self._theta is None:
            return self.initial_plan(t) + (None,)
        k = int(np.searchsorted(self._tau, t, side="right"))
        theta: list = []
        for i in range(N + 1):
            j = i + k
            src = self._theta[j] if j <= N else self._theta[N]
            theta.append(src.copy() if src.shape == self._theta_init[i].shape else self._theta_init[i].copy())
        tau = np.concatenate((self._tau[k:], np.full(k, t + H)))
        z = project_feasible(np.concatenate((lay.pack_theta(theta), tau - t)), P.params_lower, P.params_upper,
                             lay.n_theta, self.min_first_interval, H)
        B = None
        if self._hessian is not None and self.warm_hessian:
            B = self._shift_hessian(k)
        return lay.unpack_theta(z), t + z[lay.n_theta:], B

    def _shift_hessian(self, k: int) -> np.ndarray | None:
        P = self.problem
        lay = P.layout
        if k == 0:
            return self._hessian
        if len(set(lay.n_params)) != 1:
            return None
        n_theta, N = lay.n_theta, lay.n_switches
        p = lay.n_params[0]
        old = np.full(lay.size, -1)
        for i in range(N + 1):
            if i + k <= N:
                old[i * p:(i + 1) * p] = np.arange((i + k) * p, (i + k + 1) * p)
        for i in range(N):
            if i + k < N:
                old[n_theta + i] = n_theta + i + k
        B = DampedBFGS(_variable_scale(P)).initial()
        keep = np.nonzero(old >= 0)[0]
        B[np.ix_(keep, keep)] = self._hessian[np.ix_(old[keep], old[keep])]
        return B

    # ------------------------------------------------------------------ step
    def step(self, x, t: float, env: Any = None) -> MPCStep:
        """Plan from state ``x`` at time ``t`` with sensor data ``env``.

        Returns
        -------
        MPCStep
            The behavior to apply now and its parameters; always finite and,
            with the plan, feasible. If the SQP fails the previous plan, shifted,
            is returned with ``ok = False`` and a message saying why.

        Raises
        ------
        InvalidArgumentError
            For a state or time that is not finite or of the wrong shape.
        """
        P = self.problem
        t = P._validate_t0(t)
        x = P.validate_state(x)
        theta_ws, tau_ws, B = self.shifted_plan(t)
        result: SQPResult | None = None
        try:
            result = solve_sqp(P, x, t, theta_ws, tau_ws, env, self.qp_solver, self.options, hessian=B,
                               min_first_interval=self.min_first_interval)
            if result.status == 6 and self._theta is not None:
                # The warm start cannot be simulated: retry from the initial plan.
                theta_c, tau_c = self.initial_plan(t)
                result = solve_sqp(P, x, t, theta_c, tau_c, env, self.qp_solver, self.options,
                                   min_first_interval=self.min_first_interval)
            msg = result.message
        except SQPBMPCError as exc:
            msg = f"SQP raised {type(exc).__name__}: {exc}"
        self.steps += 1
        ok = result is not None and result.status != 6
        if ok:
            theta, tau = result.theta, result.tau
            if self.warm_hessian:
                self._hessian = result.hessian
        else:
            self.failures += 1
            theta, tau = theta_ws, tau_ws
            msg = f"kept the previous plan, shifted ({msg})"
        self._theta = [np.asarray(th, dtype=float).copy() for th in theta]
        self._tau = np.asarray(tau, dtype=float).copy()
        # The interval that holds t (0 unless the first one has zero length).
        active = int(np.searchsorted(self._tau, t, side="right"))
        return MPCStep(theta=self._theta[active].copy(), behavior=active,
                       plan_theta=[th.copy() for th in self._theta], plan_tau=self._tau.copy(),
                       result=result, ok=ok, message=msg)

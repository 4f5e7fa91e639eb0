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

What a step guarantees
----------------------
:meth:`MPCController.step` validates its inputs (a state or time that is not
finite, a state of the wrong shape or length, or a time before the previous
step's, is an :class:`~sqpbmpc.InvalidArgumentError`)
and otherwise *always returns a plan*: finite parameters within their bounds
and ordered switch times in :math:`[t_0 + s_{\min}, t_0 + \Delta]`, checked
exactly before it is returned. Faults on the way are recovered and reported in
:attr:`MPCStep.status` (:data:`STEP_STATUS`) and :attr:`MPCStep.faults`
(:data:`STEP_FAULTS`):

1. The sensor data pass through ``env_filter`` if one is given (for the
   navigation problem :func:`sqpbmpc.problems.navigation.clean_scan` drops non-finite
   and duplicated points). A filter that rejects the data (raises a library
   error) makes the step hold the previous plan.
2. The SQP runs warm-started. QP failures (a backend that raises, reports no
   solution, returns non-finite values or a point violating the constraints)
   are recovered inside :func:`~sqpbmpc.solve_sqp` by the fallback backends and
   the projected-gradient step; trial points whose simulation is not finite
   are rejected steps of the line search.
3. If the warm start cannot be simulated, or the SQP raises a library error,
   the SQP is restarted once from the initial plan without the carried
   Hessian (with what is left of the time budget).
4. If that fails too, or a returned plan is not finite and feasible (a guard
   that should never fire), the previous plan, shifted to the new horizon, is
   held (``status = "held"``); before the first success that is the initial plan.

The time budget ``max_time`` is checked by the SQP between iterations,
between line-search trials and between QP calls. A running backend call is not
interrupted: a compiled QP solver cannot be stopped safely from Python. A call
that hangs past the budget therefore makes the step late; the step then
reports ``"time-overrun"``, tries no further backend, and returns the best
feasible plan found. A backend that never returns blocks the step; guard the
process with an external watchdog if that must be survived.

Exceptions raised by user code (behaviors, costs, the filter) other than
library errors and arithmetic overflow (which the problem reports as a
:class:`~sqpbmpc.SimulationError`) are programming errors and propagate, and so
does a :class:`~sqpbmpc.ProblemDefinitionError` (a running cost found to
return a vector on the problem's first evaluation, ...): no retry repairs a
problem defined wrongly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ._validation import check_callable, finite_float
from .exceptions import InvalidArgumentError, ProblemDefinitionError, SimulationError, SQPBMPCError
from .feasible import plan_violation
from .hessian import DampedBFGS
from .options import SQPOptions
from .problem import SwitchedProblem
from .qp import DEFAULT_QP_SOLVER, resolve_backend
from .result import SQPResult, SQPStatus
from .sqp import SQPOptimizer

__all__ = ["MPCController", "MPCStep", "STEP_STATUS", "STEP_FAULTS"]

#: Values of :attr:`MPCStep.status` and their meaning.
STEP_STATUS = {
    "converged": "the SQP met a convergence test; its plan is applied",
    "iteration-budget": "the SQP stopped on its iteration budget; its best feasible iterate is applied",
    "time-budget": "the SQP stopped on its time budget; its best feasible iterate is applied",
    "stalled": "the SQP found no descent step; its best feasible iterate is applied",
    "stopped": "the SQP stopped for another reason (see the message); its best feasible iterate is applied",
    "held": "no plan could be optimized; the previous plan, shifted to the new horizon, is applied",
}

#: Faults that :attr:`MPCStep.faults` reports, and what was done about them.
STEP_FAULTS = {
    "sensor": "the env_filter changed the sensor data (the message says how); the plan uses the cleaned data",
    "sensor-rejected": "the env_filter rejected the sensor data; the previous plan is held",
    "qp-failure": "QP solves failed and were recovered by a fallback backend or a projected-gradient step",
    "time-overrun": "the step took longer than max_time (a backend call is not interrupted)",
    "warm-start-failed": "the warm-started SQP could not simulate its start or raised; it was restarted cold",
    "simulation": "no plan could be simulated (non-finite state or cost); the previous plan is held",
    "sqp-error": "the SQP raised a library error (message given); the previous plan is held",
    "invalid-plan": "the SQP returned a non-finite or infeasible plan; it was discarded and the previous one held",
}

_SQP_STATUS: dict[int, str] = {SQPStatus.CONVERGED: "converged", SQPStatus.SMALL_STEP: "converged",
                               SQPStatus.SMALL_DECREASE: "converged", SQPStatus.MAX_ITER: "iteration-budget",
                               SQPStatus.MAX_TIME: "time-budget", SQPStatus.NO_DESCENT: "stalled"}


@dataclass(frozen=True)
class MPCStep:
    """What the controller decided at one step.

    Attributes
    ----------
    theta : ndarray
        Parameters of the behavior to apply now (finite, within the bounds).
    behavior : int
        Index (in ``problem.behaviors``) of the interval whose behavior to apply now.
    plan_theta : list of ndarray
        The whole planned string of parameters.
    plan_tau : ndarray
        The planned absolute switch times (ordered, in the horizon).
    result : SQPResult or None
        The result of the SQP whose plan is applied (``None`` if the plan is held).
    ok : bool
        Whether the plan came from the SQP (``False``: the previous plan,
        shifted, was held instead).
    message : str
        What happened.
    status : str
        One of :data:`STEP_STATUS`.
    faults : tuple of str
        The faults detected and handled in this step, keys of :data:`STEP_FAULTS`.
    time : float
        Wall time of the step (s).
    env : object
        The sensor data the applied plan was computed with (after
        ``env_filter``; for a held plan, the data of the last optimized plan).
    """

    theta: np.ndarray
    behavior: int
    plan_theta: list
    plan_tau: np.ndarray
    result: SQPResult | None
    ok: bool
    message: str
    status: str = "converged"
    faults: tuple = ()
    time: float = 0.0
    env: Any = None


class MPCController:
    """Receding-horizon controller over a :class:`~sqpbmpc.SwitchedProblem`.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem solved at every step (immutable; the loop state lives here).
    dt : float
        Control period.
    qp_solver : str or callable, default :data:`~sqpbmpc.qp.DEFAULT_QP_SOLVER` ("daqp")
        QP backend (see :func:`~sqpbmpc.solve_sqp`).
    options : SQPOptions, optional
        SQP settings for every step (default :meth:`SQPOptions.for_mpc`).
    theta0 : sequence of N + 1 array_like, optional
        Parameters for the first step (default: the middle of finite bounds, else 0),
        clipped into the bounds.
    min_first_interval : float or None, optional
        Lower bound on :math:`\\tau_1 - t_0`; ``None`` means ``dt``; ``0`` switches it off.
    max_iter : int, optional
        Per-step iteration budget (overrides ``options.max_iter``).
    max_time : float, optional
        Per-step wall-time budget in seconds (overrides ``options.max_time``).
    warm_hessian : bool, default True
        Carry the BFGS matrix from step to step.
    optimizer : callable, optional
        The outer method of every step, a callable with the signature of
        :func:`~sqpbmpc.solve_sqp` without its backend:
        ``optimizer(problem, x0, t0, theta0, tau0, env, *, options, hessian,
        min_first_interval) -> SQPResult``. It must return a plan that meets the
        problem's linear constraints exactly (the controller checks, and holds
        the previous plan otherwise), with status
        :attr:`~sqpbmpc.SQPStatus.SIMULATION_FAILED` when the start cannot be
        simulated. Default: :class:`~sqpbmpc.SQPOptimizer` with ``qp_solver``;
        other methods are in :mod:`sqpbmpc.experiments.methods`.
    env_filter : callable, optional
        ``env_filter(env) -> (env, note)`` applied to the sensor data of every
        step before planning: it returns the data to plan with and a note
        (``""`` when it changed nothing; otherwise the step reports the fault
        ``"sensor"`` with the note). Raising an :class:`~sqpbmpc.SQPBMPCError`
        rejects the data (the step holds the previous plan). For the navigation
        problem: :func:`sqpbmpc.problems.navigation.clean_scan`.

    Raises
    ------
    InvalidArgumentError
        For an invalid argument (``qp_solver`` neither a name nor a callable
        included); :class:`~sqpbmpc.UnknownSolverError` for a backend name
        that is not installed.
    """

    def __init__(self, problem: SwitchedProblem, dt: float, qp_solver: str | Callable = DEFAULT_QP_SOLVER,
                 options: SQPOptions | None = None, theta0: Sequence | None = None,
                 min_first_interval: float | None = None, max_iter: int | None = None,
                 max_time: float | None = None, warm_hessian: bool = True,
                 env_filter: Callable[[Any], tuple[Any, str]] | None = None,
                 optimizer: Callable[..., SQPResult] | None = None):
        if not isinstance(problem, SwitchedProblem):
            raise InvalidArgumentError(f"problem must be a SwitchedProblem, not {type(problem).__name__}")
        dt = finite_float(dt, "dt", InvalidArgumentError)
        if not (0.0 < dt <= problem.horizon):
            raise InvalidArgumentError(f"dt must lie in (0, horizon = {problem.horizon}], got {dt}")
        resolve_backend(qp_solver)
        check_callable(optimizer, "optimizer", InvalidArgumentError, optional=True)
        self.optimizer = SQPOptimizer(qp_solver) if optimizer is None else optimizer
        options = SQPOptions.for_mpc() if options is None else options
        if not isinstance(options, SQPOptions):
            raise InvalidArgumentError(f"options must be an SQPOptions, not {type(options).__name__}")
        changes: dict[str, Any] = {}
        if max_iter is not None:
            changes["max_iter"] = max_iter
        if max_time is not None:
            changes["max_time"] = max_time
        self.options = options.replace(**changes) if changes else options
        self.problem = problem
        self.dt = dt
        self.qp_solver = qp_solver
        first = dt if min_first_interval is None else finite_float(min_first_interval, "min_first_interval",
                                                                   InvalidArgumentError)
        if not (0.0 <= first <= problem.horizon):
            raise InvalidArgumentError(f"min_first_interval must lie in [0, horizon], got {first}")
        self.min_first_interval = first if problem.n_switches else 0.0
        self._feasible = problem.feasible_set(self.min_first_interval)  # fails early if dwell times cannot fit
        self.env_filter = check_callable(env_filter, "env_filter", InvalidArgumentError, optional=True)
        lb, ub = problem.params_lower, problem.params_upper
        both = np.isfinite(lb) & np.isfinite(ub)
        mid = np.where(both, 0.5 * (np.where(both, lb, 0.0) + np.where(both, ub, 0.0)), np.clip(0.0, lb, ub))
        start = mid if theta0 is None else np.clip(problem.validate_theta(theta0), lb, ub)
        self._theta_init = problem.layout.unpack_theta(start)
        self.warm_hessian = bool(warm_hessian)
        self.reset()
        #: Seconds the last :meth:`warmup` took (compiling or loading the kernels), ``None`` before one.
        self.compile_time: float | None = None
        if problem.state_dim is not None:
            try:
                self.warmup()
            except SimulationError:  # the zero state cannot be simulated: the first step compiles instead
                pass

    def warmup(self, x=None, env: Any = None) -> float:
        """Compile (or load from the disk cache) what the first control step would otherwise pay for.

        Evaluates the cost and gradient of the initial plan at state ``x`` with
        ``env``: this compiles the problem's kernels (numba) and the
        optimizer's small loops and checks the model, so that no control step
        includes JIT time. The controller's own state (plan, Hessian) is not
        touched. The controller calls it when it is built if the problem
        declares its state length (:attr:`SwitchedProblem.state_dim
        <sqpbmpc.SwitchedProblem.state_dim>`, as the unicycle and symbolic
        behaviors do); otherwise call it with a state.

        Parameters
        ----------
        x : array_like, optional
            A state; default the zero state of the declared length.
        env : object, optional
            Sensor data of the kind the steps will receive (``None`` works for
            compiled models, whose kernels take an empty array for it).

        Returns
        -------
        float
            The seconds it took, also kept in :attr:`compile_time`.

        Raises
        ------
        InvalidArgumentError
            Without ``x`` for a problem that declares no state length, or for a bad ``x``.
        SimulationError
            If the initial plan cannot be simulated from ``x``.
        """
        P = self.problem
        if x is None:
            if P.state_dim is None:
                raise InvalidArgumentError("warmup needs a state x: the problem declares no state_dim")
            x = np.zeros(P.state_dim)
        tic = time.perf_counter()
        x = P.validate_state(x, "x")
        theta, tau = self.initial_plan(0.0)
        P.evaluate(x, 0.0, np.concatenate((P.layout.pack_theta(theta), tau)), env, gradient=True)
        self.compile_time = time.perf_counter() - tic
        return self.compile_time

    def reset(self) -> None:
        """Forget the previous plan, the curvature and the last step's time (the next step starts cold, at any time)."""
        self._last_t: float | None = None
        self._theta: list | None = None
        self._tau: np.ndarray | None = None
        self._hessian: np.ndarray | None = None
        self._env: Any = None
        self.steps = 0
        self.failures = 0

    @property
    def plan(self) -> tuple[list, np.ndarray] | None:
        """The last plan ``(theta, tau)``, or ``None`` before the first step."""
        if self._theta is None or self._tau is None:  # both set by the first step
            return None
        return [th.copy() for th in self._theta], self._tau.copy()

    # ----------------------------------------------------------------- shift
    def initial_plan(self, t: float) -> tuple[list, np.ndarray]:
        """The cold-start plan at ``t``: initial parameters, switch times evenly spaced.

        Projected onto the simple constraints (bounds, shared parameters,
        ordering, the first-interval minimum and dwell times), so that it is a
        feasible plan to hold even before the first successful step.
        """
        P = self.problem
        lay = P.layout
        s = P.horizon * np.arange(1, P.n_switches + 1) / (P.n_switches + 1)
        z = self._feasible.project(np.concatenate((lay.pack_theta(self._theta_init), s)))
        return lay.unpack_theta(z), t + z[lay.n_theta:]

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
        if self._theta is None or self._tau is None:  # both set by the first step
            return self.initial_plan(t) + (None,)
        k = int(np.searchsorted(self._tau, t, side="right"))
        theta: list = []
        for i in range(N + 1):
            j = i + k
            src = self._theta[j] if j <= N else self._theta[N]
            theta.append(src.copy() if src.shape == self._theta_init[i].shape else self._theta_init[i].copy())
        tau = np.concatenate((self._tau[k:], np.full(k, t + H)))
        z = self._feasible.project(np.concatenate(theta + [tau - t]))  # the stored plan is validated
        B = None
        if self._hessian is not None and self.warm_hessian:
            B = self._shift_hessian(k)
        return lay.unpack_theta(z), t + z[lay.n_theta:], B

    def _shift_hessian(self, k: int) -> np.ndarray | None:
        P = self.problem
        lay = P.layout
        hess = self._hessian
        if k == 0 or hess is None:
            return hess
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
        B = DampedBFGS(P.variable_scale).initial()
        keep = np.nonzero(old >= 0)[0]
        B[np.ix_(keep, keep)] = hess[np.ix_(old[keep], old[keep])]
        return B

    def plan_is_valid(self, t: float, theta, tau) -> bool:
        """Whether a plan at ``t`` is finite and meets every linear constraint.

        The test is :func:`~sqpbmpc.feasible.plan_violation`.

        No tolerance beyond the ulps of absolute time: the SQP and the shift
        produce plans that satisfy every constraint to the last bit.
        """
        return plan_violation(self.problem, t, theta, tau, self.min_first_interval) == 0.0

    # ------------------------------------------------------------------ step
    def step(self, x, t: float, env: Any = None) -> MPCStep:
        """Plan from state ``x`` at time ``t`` with sensor data ``env``.

        Returns
        -------
        MPCStep
            The behavior to apply now and its parameters, always finite and,
            with the whole plan, exactly feasible; ``status`` and ``faults``
            say what happened (see the module documentation). If no plan could
            be optimized the previous plan, shifted, is held with ``ok = False``.

        Steps come in time order: ``t`` may equal the last step's time (a
        re-plan at the same instant, warm-started from that plan) but not be
        earlier; :meth:`reset` starts over at any time.

        Raises
        ------
        InvalidArgumentError
            For a state or time that is not finite or of the wrong shape (the
            state's length is checked against the problem's, see
            :meth:`SwitchedProblem.validate_state <sqpbmpc.SwitchedProblem.validate_state>`),
            or a time before the last step's.
        ProblemDefinitionError
            For a problem found to be defined inconsistently on its first use
            (a behavior or a running cost returning the wrong shape): that is
            a programming error, not a fault to recover from.
        """
        tic = time.perf_counter()
        P = self.problem
        t = P._validate_t0(t, "t")
        if self._last_t is not None and t < self._last_t:
            raise InvalidArgumentError(
                f"t = {t!r} is before the last step's time {self._last_t!r}: steps must not go back in time "
                "(reset() starts over)")
        x = P.validate_state(x, "x")
        faults: list[str] = []
        notes: list[str] = []
        theta_ws, tau_ws, B = self.shifted_plan(t)
        if B is not None and (B.shape != (P.layout.size,) * 2 or not np.all(np.isfinite(B))):
            B = None
        result: SQPResult | None = None
        env_ok = True
        if self.env_filter is not None:
            try:
                env, note = self.env_filter(env)
            except SQPBMPCError as exc:
                env_ok = False
                env = self._env
                faults.append("sensor-rejected")
                notes.append(f"sensor data rejected: {exc}")
            else:
                if note:
                    faults.append("sensor")
                    notes.append(str(note))
        if env_ok:
            result = self._solve(x, t, env, theta_ws, tau_ws, B, tic, faults, notes)
        if result is not None and not self.plan_is_valid(t, result.theta, result.tau):
            faults.append("invalid-plan")
            notes.append(f"the SQP returned an invalid plan (status {result.status}); discarded")
            result = None
        self.steps += 1
        if result is not None:
            theta, tau = result.theta, result.tau
            status = _SQP_STATUS.get(result.status, "stopped")
            if self.warm_hessian:
                self._hessian = result.hessian
            if result.qp_failures:
                faults.append("qp-failure")
            notes.insert(0, result.message)
            self._env = env
        else:
            self.failures += 1
            theta, tau = theta_ws, tau_ws
            status = "held"
            self._hessian = B
            env = self._env  # the data the held plan was optimized with
            notes.insert(0, "kept the previous plan, shifted")
        self._theta = [np.asarray(th, dtype=float).copy() for th in theta]
        self._tau = np.asarray(tau, dtype=float).copy()
        self._last_t = t
        elapsed = time.perf_counter() - tic
        if elapsed > self.options.max_time:
            faults.append("time-overrun")
            notes.append(f"the step took {elapsed:.3g} s, over max_time = {self.options.max_time:g} s")
        # The interval that holds t (0 unless the first one has zero length).
        active = int(np.searchsorted(self._tau, t, side="right"))
        return MPCStep(theta=self._theta[active].copy(), behavior=active,
                       plan_theta=[th.copy() for th in self._theta], plan_tau=self._tau.copy(),
                       result=result, ok=result is not None, message="; ".join(n for n in notes if n),
                       status=status, faults=tuple(dict.fromkeys(faults)), time=elapsed, env=env)

    def _optimize(self, x: np.ndarray, t: float, theta, tau, env: Any, hessian: np.ndarray | None,
                 options: SQPOptions) -> SQPResult:
        """Optimize one step's plan from ``(theta, tau)`` with the controller's :attr:`optimizer`.

        Returns a result with status :attr:`~sqpbmpc.SQPStatus.SIMULATION_FAILED` when the start cannot be simulated;
        may raise an :class:`~sqpbmpc.SQPBMPCError`.
        """
        return self.optimizer(self.problem, x, t, theta, tau, env, options=options, hessian=hessian,
                              min_first_interval=self.min_first_interval)

    def _solve(self, x, t, env, theta_ws, tau_ws, B, tic, faults, notes) -> SQPResult | None:
        """The warm-started optimization, then once more from the initial plan if it failed; ``None`` if both did."""
        opts = self.options
        result: SQPResult | None = None
        try:
            result = self._optimize(x, t, theta_ws, tau_ws, env, B, opts)
        except ProblemDefinitionError:  # a programming error, not a fault: no retry can repair it
            raise
        except SQPBMPCError as exc:
            notes.append(f"the optimizer raised {type(exc).__name__}: {exc}")
            kind = "sqp-error"
        else:
            if result.status != SQPStatus.SIMULATION_FAILED:
                return result
            notes.append(result.message)
            kind = "simulation"
        warm = self._theta is not None or B is not None
        if not warm:
            faults.append(kind)
            return None
        faults.append("warm-start-failed")
        theta_c, tau_c = self.initial_plan(t)
        if math.isfinite(opts.max_time):
            opts = opts.replace(max_time=max(opts.max_time - (time.perf_counter() - tic), 1e-9))
        try:
            result = self._optimize(x, t, theta_c, tau_c, env, None, opts)
        except ProblemDefinitionError:
            raise
        except SQPBMPCError as exc:
            notes.append(f"the cold restart raised {type(exc).__name__}: {exc}")
            faults.append("sqp-error")
            return None
        if result.status == SQPStatus.SIMULATION_FAILED:
            notes.append(f"the cold restart failed too: {result.message}")
            faults.append("simulation")
            return None
        return result

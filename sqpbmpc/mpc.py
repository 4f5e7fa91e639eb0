r"""Receding-horizon control: the controller step, the warm start, the closed loop.

At time :math:`t_0` the controller solves the SQP over the horizon
:math:`[t_0, t_0 + \Delta]`, applies the behavior that is active at
:math:`t_0` with its optimized parameters for one control period ``dt``,
and at the next step warm-starts from the previous solution shifted in time:
switch times stay absolute; an interval whose end :math:`\tau_{i+1}` has
passed retires, the later intervals move up one place, and a new
zero-length interval is appended at the end of the horizon, so the string
keeps its length. The BFGS matrix is carried along with the same shift.

Progression through the behavior string
---------------------------------------
The problem's behaviors :math:`\kappa_0, \dots, \kappa_N` are the start of
a behavior string :math:`\sigma_0, \sigma_1, \sigma_2, \dots` (element
:math:`s` runs the problem's behavior :math:`\sigma_s`, with
:math:`\sigma_s = s` for :math:`s \le N`), which the controller walks along.
It keeps its position :math:`p` in the string, the element its plan starts
with, and at every step solves the window
:math:`(\sigma_p, \dots, \sigma_{p+N})`, the problem whose interval ``i``
is the problem's interval :math:`\sigma_{p+i}`
(:meth:`SwitchedProblem.window <sqpbmpc.SwitchedProblem.window>`). When
:math:`k` switch times of the last plan have come due (:math:`\tau_i \le t`),
its first :math:`k` intervals have been run: the position advances,
:math:`p \leftarrow p + k`, and the next plan starts from the behavior the
last plan switched to. Parameters move with their intervals, so interval
``i`` of the warm start has the parameters the last plan gave the same string
element; the :math:`k` new elements at the end take the parameters of the
last plan's latest interval of the same kind
(:attr:`SwitchedProblem.interval_classes
<sqpbmpc.SwitchedProblem.interval_classes>`), or the initial parameters of
their behavior if it had none. The string beyond the problem's own ``N + 1``
behaviors is the *tail*, set by the controller's ``tail`` option:
``"repeat"`` (:math:`\sigma_s = N`, the last behavior runs on; the default),
``"cycle"`` (:math:`\sigma_s = s \bmod (N + 1)`), or a callable
``tail(s) -> int`` that names the problem's behavior of element :math:`s`.
For a string of one behavior every window is the problem itself and the
controller does what it always did.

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
5. *Restart from the safe plan* (``safe_restart``, on by default). With
   nonlinear constraints and a ``safe_plan``, a result that is not
   *certified*, a convergence test met (:attr:`SQPResult.success
   <sqpbmpc.SQPResult.success>`) by a plan within the SQP's
   ``constraint_tol``, has the optimizer run once more, cold (no Hessian,
   a fresh iteration budget, what is left of ``max_time``), from the plan of
   ``safe_plan(x, t, env)`` if that plan meets the constraints (checked as in
   item 6). A warm start that a new scan has put through an obstacle is a
   trap for any local method: the violation's gradient vanishes where the
   plan crosses the sensed surface, and the SQP ends locally infeasible or
   on its budget; from the safe plan, feasible by construction, it stays in
   the feasible set. The step applies the restart's result if it is
   certified and the first is not, else by the rule of
   :func:`~sqpbmpc.multistart.better_result` (feasibility, then cost or
   violation); the fault ``"safe-restart"`` and the message say which.
   On the navigation problem with the hard clearance in place of the
   obstacle cost, over 8 starts per environment, the converged steps rose
   from 97.8 to 99.2 % (forest) and from 97.6 to 99.3 % (zigzag), 99.9 % in
   the gap either way, with up to 2 % of the steps restarted (docs/reliability).
6. A problem with nonlinear constraints (:class:`~sqpbmpc.TerminalConstraint`,
   :class:`~sqpbmpc.PathConstraint`) has them checked at the plan about to be
   applied (the optimizer's or the held one), simulated from ``x`` at ``t``
   with the step's sensor data (after ``env_filter``; the last accepted data
   if it rejected them): its largest violation is :math:`\max(0, \max_j h_j)`
   of the constraints themselves, :math:`h` the terminal components and each
   path constraint's largest node value
   (:func:`~sqpbmpc.adjoint.nonlinear_constraints` with ``aggregate=False``).
   The SQP works on a path constraint's KS aggregate, which exceeds that
   largest value by at most :math:`\log K/\rho` (``K`` node values): a plan
   the SQP returns feasible (:attr:`SQPResult.constraint_violation
   <sqpbmpc.SQPResult.constraint_violation>` within the tolerance) is feasible
   here, and a plan the aggregate overstates, such as the navigation's stop
   plan 0.45 to 0.47 m from the sensed surface, is not refused. If it exceeds the controller's ``constraint_tol``,
   the plan is not applied silently: the step reports the fault
   ``"nonlinear-violation"`` and applies (:attr:`MPCStep.safe`, :data:`STEP_SAFE`):

   a. the plan of the user's ``safe_plan(x, t, env)``, ``safe = "safe_plan"``,
      if it meets the linear constraints exactly (the check of
      :meth:`~MPCController.plan_is_valid`) and the nonlinear ones within
      ``constraint_tol``; a plan that is malformed, not finite or violates a
      linear constraint, or a ``safe_plan`` that raises a library error, is
      rejected (fault ``"safe-plan-invalid"``);
   b. else the previous plan, shifted to the new horizon (the plan that
      ``status = "held"`` holds), ``safe = "previous"``, if it meets them;
   c. else, no plan being known to satisfy them, the least-violating of the
      candidates (the step's own plan first on a tie, then the safe plan, then
      the previous one), flagged: ``safe = "none"`` and the fault
      ``"no-safe-plan"``.

   The violation of the plan applied is :attr:`MPCStep.constraint_violation`
   (``0.0`` for a problem without nonlinear constraints, where nothing of this
   runs). The applied plan is the controller's plan from then on: the next
   step warm-starts from it. The step's ``status`` still says how the
   optimizer ended, and ``result`` is its result.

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

from ._validation import check_callable, finite_float, non_negative_float, non_negative_int
from .adjoint import nonlinear_constraints
from .exceptions import InvalidArgumentError, ProblemDefinitionError, SimulationError, SQPBMPCError
from .feasible import plan_violation
from .hessian import DampedBFGS
from .multistart import MultiStart, better_result
from .options import SQPOptions
from .problem import SwitchedProblem
from .qp import DEFAULT_QP_SOLVER, resolve_backend
from .result import SQPResult, SQPStatus
from .sqp import SQPOptimizer

__all__ = ["MPCController", "MPCStep", "STEP_STATUS", "STEP_FAULTS", "STEP_SAFE", "TAIL_POLICIES",
           "nonlinear_violation"]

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
    "nonlinear-violation": "the plan violated the nonlinear constraints by more than constraint_tol; a plan known "
                           "to satisfy them was applied instead if there was one (MPCStep.safe says which)",
    "no-safe-plan": "no plan was known to satisfy the nonlinear constraints; the least-violating one was applied "
                    "(MPCStep.safe = 'none', its violation in MPCStep.constraint_violation)",
    "safe-plan-invalid": "safe_plan raised a library error or returned a plan that is malformed, not finite or "
                         "violates a linear constraint; it was rejected",
    "safe-restart": "the optimizer's plan was not certified (converged and within the nonlinear constraints); the "
                    "optimizer ran again from safe_plan's plan and the better result was applied (the message says "
                    "which)",
}

#: Values of :attr:`MPCStep.safe`: which plan a step applied in place of one violating the nonlinear constraints.
STEP_SAFE = {
    "": "the plan (the optimizer's, or the held one) met the nonlinear constraints, or the problem has none",
    "safe_plan": "it violated them; the controller's safe_plan(x, t, env) met them and was applied",
    "previous": "it violated them; the previous plan, shifted to the new horizon, met them and was applied",
    "none": "it violated them and no plan was known to meet them; the least-violating one was applied",
}

_SQP_STATUS: dict[int, str] = {SQPStatus.CONVERGED: "converged", SQPStatus.SMALL_STEP: "converged",
                               SQPStatus.SMALL_DECREASE: "converged", SQPStatus.MAX_ITER: "iteration-budget",
                               SQPStatus.MAX_TIME: "time-budget", SQPStatus.NO_DESCENT: "stalled"}


def nonlinear_violation(problem: SwitchedProblem, x, t: float, theta, tau, env: Any = None) -> float:
    r"""The largest violation of a problem's nonlinear constraints by a plan from state ``x`` at ``t`` with ``env``.

    :math:`\max(0, \max_j h_j)` over the values :math:`h` of the problem's
    :class:`~sqpbmpc.TerminalConstraint` components and
    :class:`~sqpbmpc.PathConstraint` node values (each path constraint's
    largest, :math:`c_{\max}`) along the plan's simulation, by
    :func:`~sqpbmpc.adjoint.nonlinear_constraints` with ``aggregate=False``:
    the controller's check of the plan it applies
    (:attr:`MPCStep.constraint_violation`). At most
    :attr:`SQPResult.constraint_violation <sqpbmpc.SQPResult.constraint_violation>`
    of the same plan, which measures the KS aggregates the SQP works on
    (:math:`c_{\max} \le \mathrm{KS} \le c_{\max} + \log K/\rho`). The
    counterpart of :func:`~sqpbmpc.plan_violation` for the linear constraints.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem (for a controller's plan at ``t``: its window,
        ``controller.window(controller.position_at(t))``).
    x : array_like
        State at ``t``.
    t : float
        Start of the plan's horizon.
    theta : sequence of N + 1 array_like
        Parameters of every interval.
    tau : array_like, shape (N,)
        Absolute switch times.
    env : object, optional
        The sensor data the constraints see.

    Returns
    -------
    float
        ``0.0`` for a problem without nonlinear constraints (nothing is
        simulated); ``inf`` for a malformed or non-finite plan, or one whose
        simulation or constraint values are not finite.

    Raises
    ------
    InvalidArgumentError
        For a state or time that is not finite or of the wrong shape.
    """
    t = problem._validate_t0(t, "t")
    return _nonlinear_violation(problem, problem.validate_state(x, "x"), t, theta, tau, env)


def _nonlinear_violation(P: SwitchedProblem, x: np.ndarray, t: float, theta, tau, env: Any) -> float:
    """:func:`nonlinear_violation` of a validated state and time."""
    if not P.constraints.nonlinear:
        return 0.0
    if plan_violation(P, t, theta, tau) == math.inf:  # malformed or not finite
        return math.inf
    z = np.concatenate([np.asarray(th, dtype=float) for th in theta] + [np.asarray(tau, dtype=float) - t])
    try:
        h, _ = nonlinear_constraints(P.evaluate(x, t, z, env), aggregate=False)
    except SimulationError:
        return math.inf
    return max(0.0, float(h.max())) if h.size else 0.0


def _short_repr(value: Any, width: int = 60) -> str:
    """``repr(value)``, cut to ``width`` characters."""
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


@dataclass(frozen=True)
class MPCStep:
    """What the controller decided at one step.

    Attributes
    ----------
    theta : ndarray
        Parameters of the behavior to apply now (finite, within the bounds).
    behavior : int
        Index in the controller's ``problem.behaviors`` of the behavior to
        apply now (``problem.behaviors[behavior]`` runs with ``theta``). It
        follows the behavior string: 0 until the first switch comes due, then
        the behaviors the plans switch to.
    plan_theta : list of ndarray
        The whole planned string of parameters.
    plan_tau : ndarray
        The planned absolute switch times (ordered, in the horizon).
    result : SQPResult or None
        The optimizer's result (``None`` if the plan is held); its plan is
        the one applied unless :attr:`safe` names another.
    ok : bool
        Whether the optimizer produced a plan (``False``: the previous plan,
        shifted, was held instead).
    message : str
        What happened.
    status : str
        One of :data:`STEP_STATUS`: how the optimizer ended, or ``"held"``
        (the plan applied in place of a violating one is named by :attr:`safe`).
    faults : tuple of str
        The faults detected and handled in this step, keys of :data:`STEP_FAULTS`.
    time : float
        Wall time of the step (s).
    env : object
        The sensor data the applied plan was computed with (after
        ``env_filter``; for a held plan, the data of the last optimized plan).
    behavior_name : str
        The name of the behavior to apply now.
    string_index : int
        Its position in the behavior string (0 at the first step after the
        controller is built or reset; one more at every switch that came due).
    interval : int
        The plan's interval that holds the step's time: ``theta`` is
        ``plan_theta[interval]`` (0 unless the first interval has zero length).
    plan_behaviors : tuple of int
        For each interval of the plan, its index in ``problem.behaviors``.
    problem : SwitchedProblem or None
        The problem the plan solves: the window of the behavior string that
        starts at the plan's first interval (the controller's problem itself
        for a string of one behavior).
    safe : str
        One of :data:`STEP_SAFE`: ``""`` when the plan met the nonlinear
        constraints (or there are none); else the plan applied in its place,
        ``"safe_plan"`` or ``"previous"``, or ``"none"`` when no plan was known
        to meet them and the least-violating one was applied (see the module
        documentation).
    constraint_violation : float
        The largest violation of the nonlinear constraints by the applied
        plan, from the step's state and time against ``env``
        (:math:`\\max(0, \\max_j h_j)` of the constraints themselves, see
        :func:`nonlinear_violation`; at most :attr:`SQPResult.constraint_violation
        <sqpbmpc.SQPResult.constraint_violation>`, which measures the KS
        aggregates; ``inf`` for a plan that
        cannot be simulated, ``0.0`` without nonlinear constraints). At most
        the controller's ``constraint_tol`` unless ``safe == "none"``.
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
    behavior_name: str = ""
    string_index: int = 0
    interval: int = 0
    plan_behaviors: tuple = ()
    problem: SwitchedProblem | None = None
    safe: str = ""
    constraint_violation: float = 0.0


#: The tail policies of :class:`MPCController` named by a string (besides a callable).
TAIL_POLICIES = {
    "repeat": "the last behavior of the problem's string runs on: element s > N is behavior N",
    "cycle": "the problem's string repeats: element s is behavior s mod (N + 1)",
}


class MPCController:
    """Receding-horizon controller over a :class:`~sqpbmpc.SwitchedProblem`.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem whose behaviors start the behavior string; every step
        solves a window of that string (see the module documentation;
        immutable: the loop state lives here).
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
        Per-step iteration budget (overrides ``options.max_iter`` and ``options.max_iter_nonlinear``).
    max_time : float, optional
        Per-step wall-time budget in seconds (overrides ``options.max_time``).
    warm_hessian : bool, default True
        Carry the BFGS matrix from step to step.
    optimizer : callable, optional
        The outer method of every step, a callable with the signature of
        :func:`~sqpbmpc.solve_sqp` without its backend:
        ``optimizer(problem, x0, t0, theta0, tau0, env, *, options, hessian,
        min_first_interval) -> SQPResult``, where ``problem`` is the step's
        window of the behavior string (:meth:`window`; the controller's problem
        itself for a string of one behavior). It must return a plan that meets the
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
    tail : {"repeat", "cycle"} or callable, default "repeat"
        The behavior string beyond the problem's own ``N + 1`` behaviors
        (:data:`TAIL_POLICIES`): ``"repeat"`` runs the last behavior on,
        ``"cycle"`` starts the problem's string over, and a callable
        ``tail(s) -> int`` returns the index (in ``problem.behaviors``) of the
        behavior of string element ``s`` (called once per element ``s > N``,
        in order, and again after :meth:`reset`). The windows that
        ``"repeat"`` and ``"cycle"`` can reach are built, and compiled by
        :meth:`warmup`, with the controller; those of a callable are built
        when first reached.
    multistart : MultiStart, optional
        Multi-start plans (:class:`~sqpbmpc.MultiStart`): every step also
        optimizes a few structured seeds (the mirrored plan, the cold plan of
        the controller's initial parameters, sampled plans screened by cost)
        and keeps the best with hysteresis. It wraps the controller's optimizer
        (``optimizer``, or the SQP with ``qp_solver``) unless it has one of its
        own; the controller works with a copy, :attr:`multistart`.
    safe_plan : callable, optional
        ``safe_plan(x, t, env) -> (theta, tau)``: a plan known to satisfy the
        nonlinear constraints, applied in place of a plan that violates them
        (see the module documentation, item 6), and the start of the restart
        of a step whose result is not certified (item 5, ``safe_restart``).
        ``theta`` holds the ``N + 1``
        parameter vectors of the step's window (:meth:`window` of
        :meth:`position_at` ``(t)``, the problem itself for a string of one
        behavior) and ``tau`` its ``N`` absolute switch times; the plan must
        meet the linear constraints exactly, and is checked (it is rejected
        otherwise, and the step reports ``"safe-plan-invalid"``). It receives
        the step's state, time and sensor data (after ``env_filter``); an
        :class:`~sqpbmpc.SQPBMPCError` it raises rejects it, other exceptions
        propagate. Called at most once a step, only at a step whose result is
        not certified or whose plan violates the constraints.
        For the navigation problem: :attr:`Scenario.safe_plan
        <sqpbmpc.problems.Scenario>` (stop, ``v = 0``).
    constraint_tol : float, optional
        The nonlinear constraints count as met by a plan to apply when its
        largest violation is at most this; default ``options.constraint_tol``,
        the SQP's own test (:attr:`SQPOptions.constraint_tol
        <sqpbmpc.SQPOptions.constraint_tol>`, ``1e-6``).
    safe_restart : bool, default True
        With nonlinear constraints and a ``safe_plan``: run the optimizer
        once more from the safe plan when a step's result is not certified
        (the module documentation, item 5). It costs a second solve in the
        steps that need it (up to 2 % of the navigation's constrained steps).

    Raises
    ------
    InvalidArgumentError
        For an invalid argument (``qp_solver`` neither a name nor a callable
        included, ``tail`` neither a policy name nor a callable, ``multistart``
        not a :class:`~sqpbmpc.MultiStart`, ``safe_plan`` not callable,
        ``constraint_tol`` not a finite number ``>= 0``);
        :class:`~sqpbmpc.UnknownSolverError` for a backend name that is not
        installed.
    ProblemDefinitionError
        If the dwell times and the first-interval minimum do not fit in the
        horizon, or the constraints do not fit a window of the string.
    """

    def __init__(self, problem: SwitchedProblem, dt: float, qp_solver: str | Callable = DEFAULT_QP_SOLVER,
                 options: SQPOptions | None = None, theta0: Sequence | None = None,
                 min_first_interval: float | None = None, max_iter: int | None = None,
                 max_time: float | None = None, warm_hessian: bool = True,
                 env_filter: Callable[[Any], tuple[Any, str]] | None = None,
                 optimizer: Callable[..., SQPResult] | None = None,
                 tail: str | Callable[[int], int] = "repeat", multistart: MultiStart | None = None,
                 safe_plan: Callable[[np.ndarray, float, Any], tuple] | None = None,
                 constraint_tol: float | None = None, safe_restart: bool = True):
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
        if max_iter is not None:  # every budget: with or without nonlinear constraints
            options = options.with_budget(max_iter)
        if max_time is not None:
            options = options.replace(max_time=max_time)
        self.options = options
        self.problem = problem
        self.dt = dt
        self.qp_solver = qp_solver
        first = dt if min_first_interval is None else finite_float(min_first_interval, "min_first_interval",
                                                                   InvalidArgumentError)
        if not (0.0 <= first <= problem.horizon):
            raise InvalidArgumentError(f"min_first_interval must lie in [0, horizon], got {first}")
        self.min_first_interval = first if problem.n_switches else 0.0
        if not (callable(tail) or (isinstance(tail, str) and tail in TAIL_POLICIES)):
            raise InvalidArgumentError(
                f"tail must be one of {', '.join(map(repr, TAIL_POLICIES))} or a callable tail(s) -> int, got {tail!r}")
        self.tail = tail
        self.env_filter = check_callable(env_filter, "env_filter", InvalidArgumentError, optional=True)
        self.safe_plan = check_callable(safe_plan, "safe_plan", InvalidArgumentError, optional=True)
        if not isinstance(safe_restart, (bool, np.bool_)):
            raise InvalidArgumentError(f"safe_restart must be True or False, got {safe_restart!r}")
        #: Whether a step whose result is not certified is optimized again from the safe plan (module docs, item 5).
        self.safe_restart = bool(safe_restart)
        #: The largest violation of the nonlinear constraints a plan may have to be applied without a fallback.
        self.constraint_tol = (self.options.constraint_tol if constraint_tol is None
                               else non_negative_float(constraint_tol, "constraint_tol", InvalidArgumentError))
        lb, ub = problem.params_lower, problem.params_upper
        both = np.isfinite(lb) & np.isfinite(ub)
        mid = np.where(both, 0.5 * (np.where(both, lb, 0.0) + np.where(both, ub, 0.0)), np.clip(0.0, lb, ub))
        start = mid if theta0 is None else np.clip(problem.validate_theta(theta0), lb, ub)
        self._theta_init = problem.layout.unpack_theta(start)
        self._cold_plans: dict[tuple, np.ndarray] = {}  # relative cold plans by (slots, min_first_interval)
        if multistart is not None and not isinstance(multistart, MultiStart):
            raise InvalidArgumentError(f"multistart must be a MultiStart, not {type(multistart).__name__}")
        #: The controller's :class:`~sqpbmpc.MultiStart` (a copy of the one given), or ``None``.
        self.multistart = None if multistart is None else multistart.bound(
            self.optimizer, lambda window, t0: self.initial_plan(t0))
        if self.multistart is not None:
            self.optimizer = self.multistart
        self.warm_hessian = bool(warm_hessian)
        self.reset()
        for _, window in self._reachable_windows():  # fails early if dwell times or constraints cannot fit
            window.feasible_set(self.min_first_interval)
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
        ``env``, in every window of the behavior string that the tail policy
        can reach (the problem itself for a string of one behavior; only the
        first window for a callable ``tail``): this compiles the kernels
        (numba) and checks the models. Then it runs the :attr:`optimizer` once
        on the first window's initial plan with a budget of two iterations and
        discards the result: this compiles the optimizer's small loops (the
        projection, the BFGS update) and makes the QP backend's first call, so
        that no control step includes JIT time. The controller's own state
        (plan, Hessian, position in the string, the :attr:`multistart`'s
        generator and counters) is not touched; an
        :class:`~sqpbmpc.SQPBMPCError` of that run is left to the steps, which
        handle it. The controller calls
        it when it is built if the problem
        declares its state length (:attr:`SwitchedProblem.state_dim
        <sqpbmpc.SwitchedProblem.state_dim>`, as the unicycle and symbolic
        behaviors do); otherwise call it with a state.

        Parameters
        ----------
        x : array_like, optional
            A state; default the generic state :math:`(0.5, 0.6, 0.7, \\dots)` of the declared
            length (a zero state is often a point of symmetry, where the optimizer would stop at once).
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
            x = 0.5 + 0.1 * np.arange(P.state_dim)  # generic: not a centre or a symmetry of the model
        tic = time.perf_counter()
        x = P.validate_state(x, "x")
        for slots, window in self._reachable_windows():
            window.validate_state(x, "x")
            theta, tau = self._initial_plan(window, slots, 0.0)
            window.evaluate(x, 0.0, np.concatenate((window.layout.pack_theta(theta), tau)), env, gradient=True)
        slots, first = self._reachable_windows()[0]
        theta, tau = self._initial_plan(first, slots, 0.0)
        try:
            self._optimize(first, x, 0.0, theta, tau, env, None, self.options.with_budget(2))
        except SQPBMPCError:
            pass
        if self.multistart is not None:  # the first step draws the seeds a step after reset() draws
            self.multistart.reset()
        self.compile_time = time.perf_counter() - tic
        return self.compile_time

    def reset(self) -> None:
        """Forget the previous plan, the curvature, the last step's time and the position in the behavior string.

        The next step starts cold, at any time, from the start of the string.
        """
        self._last_t: float | None = None
        self._theta: list | None = None
        self._tau: np.ndarray | None = None
        self._hessian: np.ndarray | None = None
        self._env: Any = None
        self._tail_answers: list[int] = []
        self._slots_at: dict[int, tuple[int, ...]] = {}  # window_slots of recent positions (they never change)
        self._position = 0
        self._window = self.problem
        self.steps = 0
        self.failures = 0
        if self.multistart is not None:
            self.multistart.reset()

    @property
    def plan(self) -> tuple[list, np.ndarray] | None:
        """The last plan ``(theta, tau)``, or ``None`` before the first step."""
        if self._theta is None or self._tau is None:  # both set by the first step
            return None
        return [th.copy() for th in self._theta], self._tau.copy()

    # ---------------------------------------------------------- the string
    @property
    def position(self) -> int:
        """The position in the behavior string of the last plan's first interval (0 before the first step)."""
        return self._position

    def _element(self, s: int) -> int:
        """The problem's behavior index of string element ``s`` (the tail policy past the problem's own)."""
        M = self.problem.n_intervals
        if s < M:
            return s
        if self.tail == "repeat":
            return M - 1
        if self.tail == "cycle":
            return s % M
        assert callable(self.tail)  # checked when the controller was built
        tail = self._tail_answers  # a callable's answers, kept: an element keeps its behavior once planned
        while len(tail) <= s - M:
            k = M + len(tail)
            j = non_negative_int(self.tail(k), f"tail({k})", InvalidArgumentError)
            if j >= M:
                raise InvalidArgumentError(
                    f"tail({k}) returned {j}; it must return an index of problem.behaviors, 0..{M - 1}")
            tail.append(j)
        return tail[s - M]

    def window_slots(self, position: int | None = None) -> tuple[int, ...]:
        """The behaviors (indices in ``problem.behaviors``) of the ``N + 1`` string elements from ``position`` on.

        ``position`` defaults to :attr:`position`.

        Raises
        ------
        InvalidArgumentError
            For a negative position, or a ``tail`` callable that returns
            something other than an index of ``problem.behaviors``.
        """
        p = self._position if position is None else non_negative_int(position, "position", InvalidArgumentError)
        slots = self._slots_at.get(p)
        if slots is None:
            if len(self._slots_at) >= 64:  # positions only grow: keep the recent ones
                self._slots_at.clear()
            slots = self._slots_at[p] = tuple(self._element(p + i) for i in range(self.problem.n_intervals))
        return slots

    def window(self, position: int | None = None) -> SwitchedProblem:
        """The problem solved at a position of the behavior string (default :attr:`position`).

        :meth:`SwitchedProblem.window <sqpbmpc.SwitchedProblem.window>` of
        :meth:`window_slots`; the controller's problem itself for a string of
        one behavior.
        """
        return self.problem.window(self.window_slots(position))

    def position_at(self, t: float) -> int:
        """The position the plan at ``t`` starts from: :attr:`position` plus the last plan's switch times ``<= t``."""
        if self._tau is None:
            return self._position
        return self._position + int(np.searchsorted(self._tau, t, side="right"))

    def _reachable_windows(self) -> list[tuple[tuple[int, ...], SwitchedProblem]]:
        """``(slots, window)`` of the distinct windows the tail policy can reach (a callable's: the first only)."""
        windows: list[tuple[tuple[int, ...], SwitchedProblem]] = []
        for p in range(self.problem.n_intervals if isinstance(self.tail, str) else 1):
            slots = self.window_slots(p)
            w = self.problem.window(slots)
            if not any(w is v for _, v in windows):
                windows.append((slots, w))
        return windows

    # ----------------------------------------------------------------- shift
    def initial_plan(self, t: float) -> tuple[list, np.ndarray]:
        """The cold-start plan at ``t``: initial parameters, switch times evenly spaced.

        Of the window the controller plans on at ``t``
        (:meth:`window` of :meth:`position_at`). Projected onto the simple
        constraints (bounds, shared parameters, ordering, the first-interval
        minimum and dwell times), so that it is a feasible plan to hold even
        before the first successful step.
        """
        slots = self.window_slots(self.position_at(t))
        return self._initial_plan(self.problem.window(slots), slots, t)

    def _initial_plan(self, window: SwitchedProblem, slots: tuple[int, ...], t: float) -> tuple[list, np.ndarray]:
        """The cold-start plan of ``window``, whose intervals are the problem's intervals ``slots``.

        Relative to ``t`` it depends on the slots and the first-interval minimum only: computed once for each.
        """
        lay = window.layout
        key = (slots, self.min_first_interval)
        z = self._cold_plans.get(key)
        if z is None:
            N = window.n_switches
            s = window.horizon * np.arange(1, N + 1) / (N + 1)
            z = self._cold_plans[key] = window.feasible_set(self.min_first_interval).project(
                np.concatenate([self._theta_init[j] for j in slots] + [s]))
        return lay.unpack_theta(z), t + z[lay.n_theta:]

    def shifted_plan(self, t: float) -> tuple[list, np.ndarray, np.ndarray | None]:
        """The previous plan moved to a horizon starting at ``t``, and the matching Hessian.

        The plan of the window at :meth:`position_at` ``(t)``: the
        intervals that ended at or before ``t`` retire (their behaviors have
        been run) and the remaining ones move up with their parameters and
        absolute switch times; the places freed at the end are new elements
        of the behavior string, zero-length intervals at the end of the
        horizon with the parameters of the previous plan's latest interval of
        the same kind (:attr:`SwitchedProblem.interval_classes
        <sqpbmpc.SwitchedProblem.interval_classes>`), or their behavior's
        initial parameters. The result is projected onto the feasible set of
        the new horizon.
        """
        return self._shift(t)[3:]

    def _shift(self, t: float) -> tuple:
        """``(position, slots, window, theta, tau, hessian)`` of the plan at ``t`` (see :meth:`shifted_plan`)."""
        if self._theta is None or self._tau is None:  # both set by the first step
            slots = self.window_slots()
            window = self.problem.window(slots)
            return (self._position, slots, window, *self._initial_plan(window, slots, t), None)
        N = self.problem.n_switches
        k = int(np.searchsorted(self._tau, t, side="right"))
        position = self._position + k
        slots = self.window_slots(position)
        window = self.problem.window(slots)
        kind, old = self.problem.interval_classes, self.window_slots()
        theta: list = []
        for i in range(N + 1):
            if i + k <= N:  # the same string element as interval i + k of the last plan
                src = self._theta[i + k]
            else:  # a new element: the last plan's latest interval of its kind, else the initial parameters
                same = [m for m in range(N + 1) if kind[old[m]] == kind[slots[i]]]
                src = self._theta[same[-1]] if same else self._theta_init[slots[i]]
            theta.append(src.copy())
        tau = np.concatenate((self._tau[k:], np.full(k, t + window.horizon)))
        z = window.feasible_set(self.min_first_interval).project(np.concatenate(theta + [tau - t]))
        B = self._shift_hessian(k, self._window, window) if self.warm_hessian else None
        lay = window.layout
        return position, slots, window, lay.unpack_theta(z), t + z[lay.n_theta:], B

    def _shift_hessian(self, k: int, old: SwitchedProblem, new: SwitchedProblem) -> np.ndarray | None:
        """The carried BFGS matrix moved with the plan by ``k`` intervals, from window ``old`` to ``new``.

        The rows and columns of the parameters and switch times that stay are
        kept; those of the new elements start from the initial scaling.
        """
        hess = self._hessian
        lo, ln = old.layout, new.layout
        if k == 0 or hess is None or hess.shape != (lo.size, lo.size):
            return hess
        N = ln.n_switches
        src = np.full(ln.size, -1)
        for i in range(N + 1 - k):  # interval i of the new plan is interval i + k of the old one
            src[ln.offsets[i]:ln.offsets[i + 1]] = np.arange(lo.offsets[i + k], lo.offsets[i + k + 1])
        for i in range(N - k):
            src[ln.n_theta + i] = lo.n_theta + i + k
        B = DampedBFGS(new.variable_scale).initial()
        keep = np.nonzero(src >= 0)[0]
        B[np.ix_(keep, keep)] = hess[np.ix_(src[keep], src[keep])]
        return B

    def plan_is_valid(self, t: float, theta, tau, problem: SwitchedProblem | None = None) -> bool:
        """Whether a plan at ``t`` is finite and meets every linear constraint.

        The test is :func:`~sqpbmpc.feasible.plan_violation` on ``problem``,
        by default the last plan's (:meth:`window`; for a shifted plan, pass
        ``window(position_at(t))``).

        No tolerance beyond the ulps of absolute time: the SQP and the shift
        produce plans that satisfy every constraint to the last bit.
        """
        P = self._window if problem is None else problem
        return plan_violation(P, t, theta, tau, self.min_first_interval) == 0.0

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
            With nonlinear constraints the plan meets them within
            ``constraint_tol`` unless ``safe == "none"`` says that no plan
            was known to (its violation is ``constraint_violation``).

        Steps come in time order: ``t`` may equal the last step's time (a
        re-plan at the same instant, warm-started from that plan) but not be
        earlier; :meth:`reset` starts over at any time.

        The plan solves the window of the behavior string at
        :meth:`position_at` ``(t)``: the switch times of the last plan that
        have come due (``<= t``) advance the position, so the plan starts with
        the behavior the last plan switched to (see the module documentation).

        Raises
        ------
        InvalidArgumentError
            For a state or time that is not finite or of the wrong shape (the
            state's length is checked against the problem's, see
            :meth:`SwitchedProblem.validate_state <sqpbmpc.SwitchedProblem.validate_state>`),
            a time before the last step's, or a ``tail`` callable that
            returns something other than an index of ``problem.behaviors``.
        ProblemDefinitionError
            For a problem found to be defined inconsistently on its first use
            (a behavior or a running cost returning the wrong shape): that is
            a programming error, not a fault to recover from.
        """
        tic = time.perf_counter()
        t = self.problem._validate_t0(t, "t")
        if self._last_t is not None and t < self._last_t:
            raise InvalidArgumentError(
                f"t = {t!r} is before the last step's time {self._last_t!r}: steps must not go back in time "
                "(reset() starts over)")
        x = self.problem.validate_state(x, "x")
        faults: list[str] = []
        notes: list[str] = []
        position, slots, P, theta_ws, tau_ws, B = self._shift(t)
        if P is not self.problem:
            P.validate_state(x, "x")  # the window's own probe (and check of its compiled model), once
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
            result = self._solve(P, slots, x, t, env, theta_ws, tau_ws, B, tic, faults, notes)
        if result is not None and not self.plan_is_valid(t, result.theta, result.tau, P):
            faults.append("invalid-plan")
            notes.append(f"the SQP returned an invalid plan (status {result.status}); discarded")
            result = None
        safe_known: tuple | None = None  # (safe plan or None, its violation) once safe_plan has been called
        if result is not None and self._restartable(P, result):
            result, safe_known = self._restart(P, x, t, env, result, tic, faults, notes)
        self.steps += 1
        sensed = env  # the step's data (the last accepted, if the filter rejected them): the safeguard's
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
        safe, violation, (theta, tau) = self._safeguard(P, x, t, sensed, (theta, tau), result is None,
                                                        (theta_ws, tau_ws), faults, notes, safe_known)
        self._theta = [np.asarray(th, dtype=float).copy() for th in theta]
        self._tau = np.asarray(tau, dtype=float).copy()
        self._position, self._window = position, P
        self._last_t = t
        elapsed = time.perf_counter() - tic
        if elapsed > self.options.max_time:
            faults.append("time-overrun")
            notes.append(f"the step took {elapsed:.3g} s, over max_time = {self.options.max_time:g} s")
        # The interval that holds t (0 unless the first one has zero length).
        active = int(np.searchsorted(self._tau, t, side="right"))
        behavior = slots[active]
        return MPCStep(theta=self._theta[active].copy(), behavior=behavior,
                       plan_theta=[th.copy() for th in self._theta], plan_tau=self._tau.copy(),
                       result=result, ok=result is not None, message="; ".join(n for n in notes if n),
                       status=status, faults=tuple(dict.fromkeys(faults)), time=elapsed, env=env,
                       behavior_name=self.problem.behaviors[behavior].name, string_index=position + active,
                       interval=active, plan_behaviors=slots, problem=P, safe=safe, constraint_violation=violation)

    def _safeguard(self, P: SwitchedProblem, x: np.ndarray, t: float, env: Any, plan: tuple, held: bool,
                   previous: tuple, faults: list, notes: list,
                   safe_known: tuple | None = None) -> tuple[str, float, tuple]:
        """``(safe, violation, plan)``: the plan to apply, checked against the nonlinear constraints.

        ``plan`` is the optimizer's or, if ``held``, the previous plan shifted,
        which ``previous`` always is; see the module documentation, item 6.
        ``safe_known`` is what :meth:`_safe_checked` returned earlier in the
        step, if it was called (the safe plan is asked for once a step).
        """
        if not P.constraints.nonlinear:
            return "", 0.0, plan
        tol = self.constraint_tol
        v = _nonlinear_violation(P, x, t, plan[0], plan[1], env)
        if v <= tol:
            return "", v, plan
        own = "the held plan" if held else "the optimizer's plan"
        faults.append("nonlinear-violation")
        notes.append(f"{own} violates the nonlinear constraints by {v:.3g} > constraint_tol = {tol:g}")
        candidates = [(v, own, plan)]
        if self.safe_plan is not None:
            safe, vs = self._safe_checked(P, x, t, env, faults, notes) if safe_known is None else safe_known
            if safe is not None:
                if vs <= tol:
                    notes.append(f"applied the safe plan (violation {vs:.3g})")
                    return "safe_plan", vs, safe
                candidates.append((vs, "the safe plan", safe))
        if not held:
            vp = _nonlinear_violation(P, x, t, previous[0], previous[1], env)
            if vp <= tol:
                notes.append(f"applied the previous plan, shifted (violation {vp:.3g})")
                return "previous", vp, previous
            candidates.append((vp, "the previous plan, shifted", previous))
        v, name, plan = min(candidates, key=lambda c: c[0])  # the first of equal ones: the step's own plan
        faults.append("no-safe-plan")
        notes.append(f"no plan is known to satisfy the nonlinear constraints; applied the least-violating, "
                     f"{name} (violation {v:.3g})")
        return "none", v, plan

    def _restartable(self, P: SwitchedProblem, result: SQPResult) -> bool:
        """Whether the step restarts from the safe plan: a result not certified (module docs, item 5)."""
        return (self.safe_restart and self.safe_plan is not None and bool(P.constraints.nonlinear)
                and not (result.success and result.constraint_violation <= self.options.constraint_tol))

    def _restart(self, P: SwitchedProblem, x: np.ndarray, t: float, env: Any, result: SQPResult, tic: float,
                 faults: list, notes: list) -> tuple[SQPResult, tuple]:
        """The restart from the safe plan (module docs, item 5): the result to apply and :meth:`_safe_checked`'s."""
        safe, vs = known = self._safe_checked(P, x, t, env, faults, notes)
        if safe is None or vs > self.constraint_tol:
            return result, known
        faults.append("safe-restart")
        try:
            again = self._optimize(P, x, t, safe[0], safe[1], env, None, self._time_left(tic))
        except ProblemDefinitionError:
            raise
        except SQPBMPCError as exc:
            notes.append(f"the restart from the safe plan raised {type(exc).__name__}: {exc}; the first plan kept")
            return result, known
        tol = self.options.constraint_tol
        usable = (again.status != SQPStatus.SIMULATION_FAILED and again.theta is not None
                  and self.plan_is_valid(t, again.theta, again.tau, P))
        certified = again.success and again.constraint_violation <= tol
        if usable and (certified or better_result(again, result, tol)):
            notes.append(f"restarted from the safe plan after the first solve ({result.message}); "
                         "the restart's result applied")
            return again, known
        notes.append(f"restarted from the safe plan ({again.message}); the first solve's plan kept")
        return result, known

    def _time_left(self, tic: float) -> SQPOptions:
        """The step's options with ``max_time`` cut to what is left of it since ``tic``."""
        opts = self.options
        if math.isfinite(opts.max_time):
            opts = opts.replace(max_time=max(opts.max_time - (time.perf_counter() - tic), 1e-9))
        return opts

    def _safe_checked(self, P: SwitchedProblem, x: np.ndarray, t: float, env: Any, faults: list,
                      notes: list) -> tuple[tuple | None, float]:
        """``(plan, violation)``: :meth:`_safe_candidate` and its nonlinear violation (``inf`` without a plan)."""
        safe = self._safe_candidate(P, x, t, env, faults, notes)
        return safe, (math.inf if safe is None else _nonlinear_violation(P, x, t, safe[0], safe[1], env))

    def _safe_candidate(self, P: SwitchedProblem, x: np.ndarray, t: float, env: Any, faults: list,
                        notes: list) -> tuple | None:
        """The plan of :attr:`safe_plan` at ``(x, t, env)`` if it meets the linear constraints exactly, else None."""
        assert self.safe_plan is not None
        try:
            out = self.safe_plan(x.copy(), t, env)
        except SQPBMPCError as exc:
            reason = f"raised {type(exc).__name__}: {exc}"
        else:
            try:
                theta, tau = out
                plan = ([np.array(th, dtype=float) for th in theta], np.array(tau, dtype=float))
            except (TypeError, ValueError):
                reason = f"returned {_short_repr(out)}, not a plan (theta, tau)"
            else:
                lin = plan_violation(P, t, *plan, self.min_first_interval)
                if lin == 0.0:
                    return plan
                reason = ("returned a malformed or non-finite plan" if lin == math.inf
                          else f"returned a plan violating the linear constraints by {lin:.3g}")
        faults.append("safe-plan-invalid")
        notes.append(f"safe_plan {reason}; rejected")
        return None

    def _optimize(self, P: SwitchedProblem, x: np.ndarray, t: float, theta, tau, env: Any,
                  hessian: np.ndarray | None, options: SQPOptions) -> SQPResult:
        """Optimize the plan of window ``P`` from ``(theta, tau)`` with the controller's :attr:`optimizer`.

        Returns a result with status :attr:`~sqpbmpc.SQPStatus.SIMULATION_FAILED` when the start cannot be simulated;
        may raise an :class:`~sqpbmpc.SQPBMPCError`.
        """
        return self.optimizer(P, x, t, theta, tau, env, options=options, hessian=hessian,
                              min_first_interval=self.min_first_interval)

    def _solve(self, P, slots, x, t, env, theta_ws, tau_ws, B, tic, faults, notes) -> SQPResult | None:
        """The warm-started optimization of window ``P``, then once more cold if it failed; ``None`` if both did."""
        result: SQPResult | None = None
        try:
            result = self._optimize(P, x, t, theta_ws, tau_ws, env, B, self.options)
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
        theta_c, tau_c = self._initial_plan(P, slots, t)
        try:
            result = self._optimize(P, x, t, theta_c, tau_c, env, None, self._time_left(tic))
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

r"""The switched problem: behaviors, costs, bounds and the horizon.

Over the horizon :math:`[t_0, t_0 + \Delta]` a string of :math:`N + 1`
behaviors runs, behavior :math:`i` on :math:`[\tau_i, \tau_{i+1})` with
:math:`\tau_0 = t_0`, :math:`\tau_{N+1} = t_0 + \Delta`. The cost is

.. math::

    J(\tau, \theta) = \sum_{i=0}^{N} \int_{\tau_i}^{\tau_{i+1}} L_i(x, \theta_i, O)\,dt
        + \sum_{i=1}^{N} \Phi_i(\theta_i, \theta_{i-1}) + \Psi(x(t_0 + \Delta), O),
    \qquad \dot x = f_i(x, \theta_i) \text{ on } [\tau_i, \tau_{i+1}),\ x(t_0) = x_0 .

A :class:`SwitchedProblem` is immutable; the receding-horizon state lives in
:class:`~sqpbmpc.MPCController`.
"""

from __future__ import annotations

import numbers
from typing import Any, Callable, Literal, Sequence

import numpy as np

from ._validation import check_callable, finite_float, float_vector, non_negative_int, positive_float, positive_int
from .adjoint import Gradient
from .compiled import CompiledModel, PythonModel, _in_place_adapters, _timed_adapters, check_model
from .constraints import ConstraintSet, compile_constraints
from .derivatives import fd_gradient, fd_jacobian
from .evaluation import Evaluation, end_costs_rows, evaluate
from .exceptions import InvalidArgumentError, ProblemDefinitionError
from .feasible import FeasibleSet
from .jit import JIT_OPTIONS, require_numba
from .layout import Layout
from .simulate import Trajectory

__all__ = [
    "Behavior",
    "RunningCost",
    "TerminalCost",
    "SwitchCost",
    "SwitchedProblem",
]


def _is_number(value) -> bool:
    """Whether a cost's return value is one real number (what the evaluation converts with ``float``)."""
    try:
        if not isinstance(value, (numbers.Real, np.generic, np.ndarray)):
            return False
        arr = np.asarray(value)
        return arr.size == 1 and arr.dtype.kind in "biuf"
    except Exception:  # an object NumPy cannot even look at
        return False


def _time_flag(time_dependent, derivative, label: str) -> bool:
    """A ``time_dependent`` argument checked: a bool, and a time derivative only with it."""
    if not isinstance(time_dependent, (bool, np.bool_)):
        raise ProblemDefinitionError(f"time_dependent must be True or False, got {time_dependent!r}")
    if derivative is not None and not time_dependent:
        raise ProblemDefinitionError(f"{label} is given but time_dependent is False: the callables take no time")
    return bool(time_dependent)


class Behavior:
    r"""A parameterized feedback behavior: closed-loop dynamics :math:`\dot x = f(x, \theta)`.

    Parameters
    ----------
    dynamics : callable
        ``f(x, theta) -> ndarray (n,)``, the closed-loop vector field of the
        plant under the behavior's feedback law :math:`u = \kappa(x, \theta)`.
    n_params : int
        Length of :math:`\theta`; may be 0 (the behavior is fixed and only its
        switch times are optimized).
    jac_x : callable, optional
        ``(x, theta) -> ndarray (n, n)``, :math:`\partial f / \partial x`.
        Central differences (:mod:`sqpbmpc.derivatives`) when omitted.
    jac_params : callable, optional
        ``(x, theta) -> ndarray (n, n_params)``, :math:`\partial f / \partial \theta`.
        Central differences when omitted.
    name : str, optional
        A label for reports and error messages.
    state_dim : int, optional
        The length ``n`` of the state the dynamics act on, when it is fixed
        (the unicycle behaviors of :mod:`sqpbmpc.behaviors` declare 3). A
        problem built from behaviors that declare it rejects a state of
        another length with an :class:`~sqpbmpc.InvalidArgumentError` that
        names the expected length, before calling any of them.
    time_dependent : bool, default False
        Whether the dynamics depend on the absolute time, :math:`f(x, \theta, t)`
        (a moving target, a time-varying reference). Then ``dynamics``,
        ``jac_x`` and ``jac_params`` take ``t`` as a last argument,
        ``f(x, theta, t)``, the simulation evaluates every RK4 stage at its
        own time, and the switch-time gradient includes the stages' times,
        which move with the switch times. This is the one way to make a plain
        behavior time-dependent (:mod:`sqpbmpc.symbolic` expressions holding
        :data:`sqpbmpc.symbolic.t` are so by themselves).
    jac_t : callable, optional
        ``(x, theta, t) -> ndarray (n,)``, :math:`\partial f/\partial t`, for a
        time-dependent behavior; central differences when omitted.

    Examples
    --------
    A unicycle steered towards a point moving along :math:`y = \sin t`:

    >>> import numpy as np
    >>> def chase(x, theta, t):
    ...     heading = np.arctan2(np.sin(t) - x[1], 1.0)
    ...     return np.array([theta[0] * np.cos(x[2]), theta[0] * np.sin(x[2]), theta[1] * (heading - x[2])])
    >>> b = Behavior(chase, 2, name="chase", time_dependent=True)
    >>> b.time_dependent, b.dynamics(np.zeros(3), np.array([1.0, 2.0]), np.pi / 2).round(6).tolist()
    (True, [1.0, 0.0, 1.570796])
    """

    __slots__ = ("_dynamics", "_n_params", "_jac_x", "_jac_params", "_name", "_state_dim", "_time", "_jac_t")

    #: For behaviors that come with generated kernels (:mod:`sqpbmpc.symbolic`):
    #: ``model_builder(behaviors, running_costs, name) -> CompiledModel | None``,
    #: which :class:`SwitchedProblem` calls when it is given no ``compiled`` model.
    model_builder: Callable | None = None

    def __init__(
        self,
        dynamics: Callable[..., np.ndarray],
        n_params: int,
        jac_x: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        jac_params: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        name: str | None = None,
        state_dim: int | None = None,
        time_dependent: bool = False,
        jac_t: Callable[[np.ndarray, np.ndarray, float], np.ndarray] | None = None,
    ):
        check_callable(dynamics, "dynamics", ProblemDefinitionError)
        check_callable(jac_x, "jac_x", ProblemDefinitionError, optional=True)
        check_callable(jac_params, "jac_params", ProblemDefinitionError, optional=True)
        check_callable(jac_t, "jac_t", ProblemDefinitionError, optional=True)
        self._time = _time_flag(time_dependent, jac_t, "jac_t")
        self._jac_t = jac_t
        self._n_params = non_negative_int(n_params, "n_params", ProblemDefinitionError)
        self._state_dim = None if state_dim is None else positive_int(state_dim, "state_dim", ProblemDefinitionError)
        self._dynamics = dynamics
        self._jac_x = jac_x
        self._jac_params = jac_params
        self._name = name if name is not None else getattr(dynamics, "__name__", "behavior")

    @property
    def n_params(self) -> int:
        """Number of parameters :math:`\\dim \\theta`."""
        return self._n_params

    @property
    def state_dim(self) -> int | None:
        """The declared length of the state, or ``None`` if the behavior did not declare one."""
        return self._state_dim

    @property
    def name(self) -> str:
        """The behavior's label."""
        return self._name

    @property
    def jac_x_supplied(self) -> bool:
        """Whether :math:`\\partial f/\\partial x` is analytic (supplied by the user)."""
        return self._jac_x is not None

    @property
    def jac_params_supplied(self) -> bool:
        """Whether :math:`\\partial f/\\partial \\theta` is analytic (supplied by the user)."""
        return self._jac_params is not None

    @property
    def time_dependent(self) -> bool:
        """Whether the dynamics take the absolute time, ``f(x, theta, t)``."""
        return self._time

    def _t(self, t: float) -> tuple:
        return (float(t),) if self._time else ()

    def dynamics(self, x: np.ndarray, theta: np.ndarray, t: float = 0.0) -> np.ndarray:
        """:math:`f(x, \\theta)`, or :math:`f(x, \\theta, t)` if :attr:`time_dependent`."""
        return self._dynamics(x, theta, *self._t(t))

    def jac_x(self, x: np.ndarray, theta: np.ndarray, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial x`, supplied or by central differences."""
        if self._jac_x is not None:
            return self._jac_x(x, theta, *self._t(t))
        return fd_jacobian(self._dynamics, x, theta, *self._t(t))

    def jac_params(self, x: np.ndarray, theta: np.ndarray, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial \\theta`, supplied or by central differences."""
        if self._jac_params is not None:
            return self._jac_params(x, theta, *self._t(t))
        return fd_jacobian(lambda p, y, *s: self._dynamics(y, p, *s), theta, x, *self._t(t))

    def jac_t(self, x: np.ndarray, theta: np.ndarray, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial t`: supplied, by central differences, or zero if not :attr:`time_dependent`."""
        if not self._time:
            return np.zeros(np.shape(x)[0])
        (s,) = self._t(t)
        if self._jac_t is not None:
            return self._jac_t(x, theta, s)
        return fd_jacobian(lambda ts, y, p: self._dynamics(y, p, ts[0]), np.array([s]), x, theta)[:, 0]

    def __repr__(self) -> str:
        return f"Behavior(name={self._name!r}, n_params={self._n_params})"


class RunningCost:
    """A running cost :math:`L(x, \\theta, O)` with optional analytic gradients.

    Parameters
    ----------
    fun : callable
        ``L(x, theta, env) -> float``.
    grad_x : callable, optional
        ``(x, theta, env) -> ndarray (n,)``; central differences when omitted.
    grad_params : callable, optional
        ``(x, theta, env) -> ndarray (n_params,)``; central differences when omitted.
    time_dependent : bool, default False
        Whether the cost depends on the absolute time, :math:`L(x, \\theta, O, t)`
        (tracking a reference :math:`r(t)`): then ``fun``, ``grad_x`` and
        ``grad_params`` take ``t`` as a last argument, ``L(x, theta, env, t)``,
        and the simulation evaluates every RK4 stage at its own time (see
        :class:`Behavior`).
    grad_t : callable, optional
        ``(x, theta, env, t) -> float``, :math:`\\partial L/\\partial t`, for a
        time-dependent cost; a central difference when omitted.

    Examples
    --------
    Tracking :math:`y_r(t) = \\sin t` with the second state:

    >>> import numpy as np
    >>> L = RunningCost(lambda x, theta, env, t: (x[1] - np.sin(t)) ** 2 + theta @ theta,
    ...                 grad_x=lambda x, theta, env, t: np.array([0.0, 2 * (x[1] - np.sin(t)), 0.0]),
    ...                 time_dependent=True)
    >>> round(L.grad_t(np.zeros(3), np.zeros(2), None, 0.0), 6)
    0.0
    >>> L.grad_x(np.zeros(3), np.zeros(2), None, np.pi / 2).tolist()
    [0.0, -2.0, 0.0]
    """

    __slots__ = ("fun", "_grad_x", "_grad_params", "_time", "_grad_t")

    def __init__(self, fun, grad_x=None, grad_params=None, time_dependent: bool = False, grad_t=None):
        check_callable(fun, "running_cost", ProblemDefinitionError)
        check_callable(grad_x, "grad_x", ProblemDefinitionError, optional=True)
        check_callable(grad_params, "grad_params", ProblemDefinitionError, optional=True)
        check_callable(grad_t, "grad_t", ProblemDefinitionError, optional=True)
        self.fun = fun
        self._grad_x = grad_x
        self._grad_params = grad_params
        self._time = _time_flag(time_dependent, grad_t, "grad_t")
        self._grad_t = grad_t

    @property
    def grad_x_supplied(self) -> bool:
        """Whether :math:`\\partial L/\\partial x` is supplied."""
        return self._grad_x is not None

    @property
    def grad_params_supplied(self) -> bool:
        """Whether :math:`\\partial L/\\partial \\theta` is supplied."""
        return self._grad_params is not None

    @property
    def time_dependent(self) -> bool:
        """Whether the cost takes the absolute time, ``L(x, theta, env, t)``."""
        return self._time

    def _t(self, t: float) -> tuple:
        return (float(t),) if self._time else ()

    def grad_x(self, x, theta, env, t: float = 0.0):
        """:math:`\\partial L/\\partial x`, supplied or by central differences."""
        if self._grad_x is not None:
            return self._grad_x(x, theta, env, *self._t(t))
        return fd_gradient(self.fun, x, theta, env, *self._t(t))

    def grad_params(self, x, theta, env, t: float = 0.0):
        """:math:`\\partial L/\\partial \\theta`, supplied or by central differences."""
        if self._grad_params is not None:
            return self._grad_params(x, theta, env, *self._t(t))
        return fd_gradient(lambda p, y, e, *s: self.fun(y, p, e, *s), theta, x, env, *self._t(t))

    def grad_t(self, x, theta, env, t: float = 0.0) -> float:
        """:math:`\\partial L/\\partial t`: supplied, by a central difference, or zero if not :attr:`time_dependent`."""
        if not self._time:
            return 0.0
        (s,) = self._t(t)
        if self._grad_t is not None:
            return float(self._grad_t(x, theta, env, s))
        return float(fd_gradient(lambda ts, y, p, e: self.fun(y, p, e, ts[0]), np.array([s]), x, theta, env)[0])


class TerminalCost:
    """A terminal cost :math:`\\Psi(x, O)` with an optional analytic gradient.

    Parameters
    ----------
    fun : callable
        ``Psi(x, env) -> float``.
    grad_x : callable, optional
        ``(x, env) -> ndarray (n,)``; central differences when omitted.
    time_dependent : bool, default False
        Whether the cost depends on the absolute time: then ``fun`` and
        ``grad_x`` take ``t`` as a last argument, ``Psi(x, env, t)``, and are
        evaluated at the end of the horizon, :math:`t = t_0 + \\Delta`.
    """

    __slots__ = ("fun", "_grad_x", "_time")

    def __init__(self, fun, grad_x=None, time_dependent: bool = False):
        check_callable(fun, "terminal_cost", ProblemDefinitionError)
        check_callable(grad_x, "grad_x", ProblemDefinitionError, optional=True)
        self.fun = fun
        self._grad_x = grad_x
        self._time = _time_flag(time_dependent, None, "")

    @property
    def grad_x_supplied(self) -> bool:
        """Whether :math:`\\partial \\Psi/\\partial x` is supplied."""
        return self._grad_x is not None

    @property
    def time_dependent(self) -> bool:
        """Whether the cost takes the absolute time, ``Psi(x, env, t)``."""
        return self._time

    def values(self, X, env, t: float = 0.0) -> np.ndarray:
        """:math:`\\Psi` at every row of ``X`` (``t``: the time a time-dependent cost is evaluated at), as floats.

        Row ``b`` gets ``float(fun(X[b], env))`` exactly; subclasses may evaluate all rows at once.
        """
        ts = (t,) if self._time else ()
        return np.array([float(self.fun(x, env, *ts)) for x in X], dtype=float)

    def grad_x(self, x, env, t: float = 0.0):
        """:math:`\\partial \\Psi/\\partial x`, supplied or by central differences."""
        ts = (float(t),) if self._time else ()
        if self._grad_x is not None:
            return self._grad_x(x, env, *ts)
        return fd_gradient(self.fun, x, env, *ts)


class SwitchCost:
    """A switch cost :math:`\\Phi(\\theta_i, \\theta_{i-1})` with an optional analytic gradient.

    Parameters
    ----------
    fun : callable
        ``Phi(theta_i, theta_prev) -> float``.
    grad : callable, optional
        ``(theta_i, theta_prev) -> (dPhi/dtheta_i, dPhi/dtheta_prev)``;
        central differences when omitted.
    """

    __slots__ = ("fun", "_grad")

    def __init__(self, fun, grad=None):
        check_callable(fun, "switch_cost", ProblemDefinitionError)
        check_callable(grad, "grad", ProblemDefinitionError, optional=True)
        self.fun = fun
        self._grad = grad

    @property
    def grad_supplied(self) -> bool:
        """Whether the gradient is supplied."""
        return self._grad is not None

    def grad(self, theta_i, theta_prev):
        """Both partial gradients, supplied or by central differences."""
        if self._grad is not None:
            return self._grad(theta_i, theta_prev)
        g_i = fd_gradient(self.fun, theta_i, theta_prev)
        g_prev = fd_gradient(lambda b, a: self.fun(a, b), theta_prev, theta_i)
        return g_i, g_prev


def _as_running_cost(obj) -> RunningCost:
    return obj if isinstance(obj, RunningCost) else RunningCost(obj)


def _no_switch_cost(theta_i, theta_prev) -> float:
    return 0.0


def _no_switch_cost_grad(theta_i, theta_prev) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(len(theta_i)), np.zeros(len(theta_prev))


#: The cost of a switch that a problem with switch costs per switch does not price (see SwitchedProblem.window).
_NO_SWITCH_COST = SwitchCost(_no_switch_cost, _no_switch_cost_grad)


def _remapped_model(model: CompiledModel, slots: tuple[int, ...]) -> CompiledModel:
    """``model`` with its interval index remapped: the new model's interval ``i`` is ``model``'s ``slots[i]``.

    The functions are brought to the kernels' timed in-place form by
    :mod:`sqpbmpc.compiled`'s own adapters and called with ``slots[i]``; the
    new model's entry points are compiled on first use.
    """
    numba = require_numba()
    rhs, jac = model.rhs, model.jac
    if not model.in_place:
        rhs, jac = _in_place_adapters(rhs, jac)
    if not model.time:
        rhs, jac = _timed_adapters(rhs, jac)
    index = np.array(slots, dtype=np.int64)

    @numba.njit(inline="always", **JIT_OPTIONS)
    def rhs_remapped(i, t, x, th, env, f):
        return rhs(index[i], t, x, th, env, f)

    @numba.njit(inline="always", **JIT_OPTIONS)
    def jac_remapped(i, t, x, th, env, fx, fp, lx, lp, ft):
        return jac(index[i], t, x, th, env, fx, fp, lx, lp, ft)

    return CompiledModel(rhs_remapped, jac_remapped, empty_env=model.empty_env, name=f"{model.name} {list(slots)}",
                         in_place=True, time=True)


class SwitchedProblem:
    r"""A string of ``N + 1`` behaviors with costs, bounds and a horizon.

    Parameters
    ----------
    behaviors : sequence of Behavior
        One behavior per interval (``N + 1`` of them; the same object may repeat).
    running_cost : callable or RunningCost, or a sequence of N + 1 of them
        :math:`L_i(x, \theta_i, O)`; one for all intervals or one per interval.
    terminal_cost : callable or TerminalCost
        :math:`\Psi(x, O)`.
    horizon : float
        :math:`\Delta > 0`.
    switch_cost : callable or SwitchCost, or a sequence of N of them, optional
        :math:`\Phi_i(\theta_i, \theta_{i-1})` for ``i = 1..N``; zero when omitted.
    params_lower, params_upper : optional
        Parameter bounds. ``None`` (unbounded), one array for every interval
        (when all intervals have the same number of parameters), all intervals'
        bounds concatenated (as :attr:`params_lower` returns them), or a
        sequence of ``N + 1`` entries, each an array of the interval's length or
        ``None``.
        Use ``-inf``/``inf`` for unbounded entries.
    steps_per_interval : int, default 25
        RK4 steps ``K`` on every interval.
    name : str, optional
        A label for reports.
    compiled : CompiledModel, False or None, optional
        The same dynamics and running costs as numba-jitted functions
        (:mod:`sqpbmpc.compiled`). :meth:`evaluate` then runs the compiled
        kernels whenever ``env`` is ``None`` or an array (see
        :meth:`CompiledModel.env_array`), and the plain path otherwise; both
        give the same numbers. The model is checked against ``behaviors`` and
        ``running_cost`` once per state dimension. A problem made of symbolic
        behaviors and running costs (:mod:`sqpbmpc.symbolic`) gets its
        generated model here when none is given; ``False`` keeps such a
        problem on the plain path (its generated NumPy functions).
    constraints : sequence, optional
        Hard constraints (:mod:`sqpbmpc.constraints`): dwell times, pinned or
        shared parameters, rate limits, general linear rows on
        ``z = (theta, tau - t0)``, terminal and path constraints.
    state_dim : int, optional
        The length of the state. Default: the one the behaviors declare
        (:attr:`Behavior.state_dim`), if any. When known, a state of another
        length is an :class:`~sqpbmpc.InvalidArgumentError` naming the expected
        length. When not, the behaviors are probed on the first state of each
        length (:meth:`validate_state`), and a length on which they fail after
        another one worked is reported the same way.

    Raises
    ------
    ProblemDefinitionError
        If any argument is inconsistent (wrong counts, ``horizon <= 0``,
        ``steps_per_interval < 1``, a lower bound above an upper bound, a NaN
        bound, behaviors declaring different state lengths, ...), or if the
        linear constraints cannot be met by any plan.
    """

    def __init__(
        self,
        behaviors: Sequence[Behavior],
        running_cost,
        terminal_cost,
        horizon: float,
        switch_cost=None,
        params_lower=None,
        params_upper=None,
        steps_per_interval: int = 25,
        name: str | None = None,
        compiled: CompiledModel | Literal[False] | None = None,
        constraints=(),
        state_dim: int | None = None,
    ):
        if isinstance(behaviors, Behavior):
            behaviors = [behaviors]
        try:
            behaviors = tuple(behaviors)
        except TypeError as exc:
            raise ProblemDefinitionError("behaviors must be a sequence of Behavior") from exc
        if not behaviors:
            raise ProblemDefinitionError("behaviors must hold at least one Behavior (N + 1 >= 1)")
        for i, b in enumerate(behaviors):
            if not isinstance(b, Behavior):
                raise ProblemDefinitionError(f"behaviors[{i}] is a {type(b).__name__}, not a Behavior")
        M = len(behaviors)
        self._behaviors = behaviors
        self._layout = Layout(tuple(b.n_params for b in behaviors))

        if isinstance(running_cost, (list, tuple)):
            if len(running_cost) != M:
                raise ProblemDefinitionError(
                    f"running_cost has {len(running_cost)} entries; expected one or {M} (one per interval)"
                )
            self._running = tuple(_as_running_cost(c) for c in running_cost)
        else:
            rc = _as_running_cost(running_cost)
            self._running = (rc,) * M
        self._terminal = terminal_cost if isinstance(terminal_cost, TerminalCost) else TerminalCost(terminal_cost)

        if switch_cost is None:
            self._switch: tuple[SwitchCost, ...] = ()
        elif isinstance(switch_cost, (list, tuple)):
            if len(switch_cost) != M - 1:
                raise ProblemDefinitionError(
                    f"switch_cost has {len(switch_cost)} entries; expected one or N = {M - 1}"
                )
            self._switch = tuple(c if isinstance(c, SwitchCost) else SwitchCost(c) for c in switch_cost)
        else:
            sc = switch_cost if isinstance(switch_cost, SwitchCost) else SwitchCost(switch_cost)
            self._switch = (sc,) * (M - 1)

        self._horizon = horizon = positive_float(horizon, "horizon", ProblemDefinitionError)
        self._K = positive_int(steps_per_interval, "steps_per_interval", ProblemDefinitionError)
        self._state_dim, self._state_dim_source = self._declared_state_dim(state_dim)
        # The step index of every grid node within its interval, and its interval.
        self._grid_k = np.tile(np.arange(self._K, dtype=float), M)
        self._grid_interval = np.minimum(np.arange(M * self._K + 1) // self._K, M - 1)
        self._lb = self._bounds(params_lower, "params_lower", -np.inf)
        self._ub = self._bounds(params_upper, "params_upper", np.inf)
        bad = np.nonzero(self._lb > self._ub)[0]
        if bad.size:
            j = int(bad[0])
            i = int(np.searchsorted(self._layout.offsets, j, side="right") - 1)
            k = j - int(self._layout.offsets[i])
            raise ProblemDefinitionError(
                f"params_lower[{i}][{k}] = {self._lb[j]} is above params_upper[{i}][{k}] = {self._ub[j]}"
            )
        self._name = name or "switched problem"
        if compiled is not None and compiled is not False and not isinstance(compiled, CompiledModel):
            raise ProblemDefinitionError(
                f"compiled must be a CompiledModel, False or None, got {type(compiled).__name__}"
            )
        if compiled is None and behaviors[0].model_builder is not None:
            compiled = behaviors[0].model_builder(behaviors, self._running, name)
        self._compiled = compiled or None
        self._python_model = PythonModel(self._behaviors, self._running)
        try:
            constraints = tuple(constraints)
        except TypeError as exc:
            raise ProblemDefinitionError("constraints must be a sequence of constraint objects") from exc
        self._declared = (self._lb, self._ub)  # the bounds as given, before pinned parameters (for window)
        self._cons = compile_constraints(constraints, self._layout, self._lb, self._ub, self._horizon)
        self._lb, self._ub = self._cons.lower, self._cons.upper
        self._constraint_list = constraints
        self._off = self._layout.offsets
        self._probed: set[int] = set()
        self._costs_probed: set[int] = set()
        self._feasible_sets: dict = {}
        self._windows: dict = {}
        self._window_of: dict = {}  # window(slots) by the validated slots, for repeated requests
        lb, ub = self._declared
        kinds: dict = {}
        self._classes = tuple(kinds.setdefault((b, c, lb[o:e].tobytes(), ub[o:e].tobytes()), i) for i, (b, c, o, e)
                              in enumerate(zip(self._behaviors, self._running, self._off[:-1], self._off[1:])))
        self._lb.setflags(write=False)
        self._ub.setflags(write=False)
        rng = self._ub - self._lb
        self._zscale = np.concatenate((np.where(np.isfinite(rng) & (rng > 0), rng, 1.0),
                                       np.full(self.n_switches, self._horizon)))
        self._zscale.setflags(write=False)

    # ------------------------------------------------------------------ set-up
    def _declared_state_dim(self, state_dim) -> tuple[int | None, str]:
        """The state length given or declared by the behaviors, and who declared it."""
        if state_dim is not None:
            n = positive_int(state_dim, "state_dim", ProblemDefinitionError)
            for i, b in enumerate(self._behaviors):
                if b.state_dim is not None and b.state_dim != n:
                    raise ProblemDefinitionError(
                        f"state_dim = {n}, but behavior {i} ({b.name}) declares state_dim = {b.state_dim}")
            return n, "state_dim"
        declared = {b.state_dim for b in self._behaviors} - {None}
        if len(declared) > 1:
            listed = ", ".join(f"{i} ({b.name}): {b.state_dim}" for i, b in enumerate(self._behaviors)
                               if b.state_dim is not None)
            raise ProblemDefinitionError(f"the behaviors declare different state lengths: {listed}")
        return (declared.pop(), "behaviors") if declared else (None, "")

    def _bounds(self, spec, name: str, fill: float) -> np.ndarray:
        sizes = self._layout.n_params
        if spec is None:
            return np.full(self._layout.n_theta, fill)
        try:
            arr = np.asarray(spec, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim == 1 and (
                (len(set(sizes)) == 1 and arr.shape == (sizes[0],)) or arr.shape == (self._layout.n_theta,)):
            nan = np.isnan(arr)
            if not nan.any():
                return np.tile(arr, len(sizes)) if arr.shape != (self._layout.n_theta,) else arr.copy()
            # A NaN that is not a None entry (None means an unbounded interval, below) is an error.
            if not any(e is None for e in np.asarray(spec, dtype=object).reshape(-1)):
                raise ProblemDefinitionError(
                    f"{name} contains NaN at position {int(np.argmax(nan))}; use -inf or inf for an unbounded entry")
        try:
            entries = list(spec)
        except TypeError as exc:
            raise ProblemDefinitionError(f"{name} must be None, an array, or one entry per interval") from exc
        if len(entries) != len(sizes):
            raise ProblemDefinitionError(
                f"{name} has {len(entries)} entries; expected {len(sizes)} (one per interval)"
            )
        parts = []
        for i, (e, p) in enumerate(zip(entries, sizes)):
            if e is None:
                parts.append(np.full(p, fill))
                continue
            try:
                arr = np.atleast_1d(np.asarray(e, dtype=float))
            except (TypeError, ValueError) as exc:
                raise ProblemDefinitionError(f"{name}[{i}] must be an array of numbers") from exc
            if arr.shape != (p,):
                raise ProblemDefinitionError(f"{name}[{i}] has shape {arr.shape}; interval {i} expects ({p},)")
            if np.any(np.isnan(arr)):
                raise ProblemDefinitionError(
                    f"{name}[{i}] contains NaN; use -inf or inf for an unbounded entry")
            parts.append(arr)
        return np.concatenate(parts) if parts else np.zeros(0)

    # ------------------------------------------------------------- properties
    @property
    def behaviors(self) -> tuple[Behavior, ...]:
        """The behavior of each interval."""
        return self._behaviors

    @property
    def running_costs(self) -> tuple[RunningCost, ...]:
        """The running cost of each interval."""
        return self._running

    @property
    def terminal_cost(self) -> TerminalCost:
        """The terminal cost."""
        return self._terminal

    @property
    def switch_costs(self) -> tuple[SwitchCost, ...]:
        """The switch costs :math:`\\Phi_1..\\Phi_N` (empty if there are none)."""
        return self._switch

    @property
    def horizon(self) -> float:
        """:math:`\\Delta`."""
        return self._horizon

    @property
    def steps_per_interval(self) -> int:
        """RK4 steps per interval."""
        return self._K

    @property
    def n_switches(self) -> int:
        """Number of switch times ``N``."""
        return self._layout.n_switches

    @property
    def n_intervals(self) -> int:
        """Number of intervals ``N + 1``."""
        return self._layout.n_intervals

    @property
    def layout(self) -> Layout:
        """Layout of the decision vector ``z``."""
        return self._layout

    @property
    def params_lower(self) -> np.ndarray:
        """Lower parameter bounds, concatenated over intervals (read-only)."""
        return self._lb

    @property
    def params_upper(self) -> np.ndarray:
        """Upper parameter bounds, concatenated over intervals (read-only)."""
        return self._ub

    @property
    def variable_scale(self) -> np.ndarray:
        """Typical magnitude :math:`D_j` of each component of ``z = (theta, tau - t0)`` (read-only).

        A parameter's bound range (1 where a bound is infinite or the range is
        zero), the horizon for switch times. The optimizers scale their
        Hessian approximation, stopping tests and step checks by it.
        """
        return self._zscale

    @property
    def name(self) -> str:
        """The problem's label."""
        return self._name

    def with_constraints(self, *constraints) -> "SwitchedProblem":
        """A copy of this problem with further constraints (the problem itself is immutable).

        Raises
        ------
        ProblemDefinitionError
            If the combined constraints are malformed or cannot be met.
        """
        return SwitchedProblem(self._behaviors, list(self._running), self._terminal, self._horizon,
                               switch_cost=list(self._switch) or None, params_lower=self._lb,
                               params_upper=self._ub, steps_per_interval=self._K, name=self._name,
                               compiled=self._compiled or False, constraints=self._constraint_list + tuple(constraints),
                               state_dim=self._state_dim if self._state_dim_source == "state_dim" else None)

    @property
    def interval_classes(self) -> tuple[int, ...]:
        """For each interval, the first interval interchangeable with it.

        Intervals are interchangeable when they have the same behavior and the
        same running cost (the same objects) and the same declared parameter
        bounds: a string of one behavior repeated has ``(0, 0, ..., 0)``, the
        string ``[a, b, a]`` has ``(0, 1, 0)``. :meth:`window` and the
        controller's warm start use it.
        """
        return self._classes

    def window(self, slots: Sequence[int]) -> "SwitchedProblem":
        r"""The problem over another string of this problem's intervals: interval ``i`` is interval ``slots[i]``.

        The receding-horizon controller solves, at every step, the window of
        its behavior string that starts at the behavior it applies
        (:class:`~sqpbmpc.MPCController`, option ``tail``). Interval ``i`` of
        the window has the behavior, the running cost and the declared
        parameter bounds of this problem's interval :math:`s_i` = ``slots[i]``,
        and the switch into it costs :math:`\Phi_{s_i}`, what the switch into
        interval :math:`s_i` costs here: a switch cost given once costs every
        switch; given per switch, the switch into interval 0 (which this
        string never makes) costs nothing. The terminal cost, the horizon, the
        integration steps, the name, the state length and the constraints are
        this problem's; constraints keep their positions in the horizon
        (``pinned(1, k, v)`` pins interval 1 of every window).

        Windows are cached per string: asking again returns the same object,
        with the kernels it compiled. A window whose intervals are
        interchangeable, place by place, with this problem's
        (:attr:`interval_classes`, and the same switch costs) is this problem
        itself; so is every window of a string of one behavior.

        Compiled kernels: a window of symbolic behaviors gets the generated
        model of its string (:mod:`sqpbmpc.symbolic`, memoized per string and
        cached on disk); a hand-written :class:`~sqpbmpc.CompiledModel` is
        reused with its interval index remapped, ``i`` to ``slots[i]`` (its
        kernels are compiled once per window); a problem on the plain path
        stays on it.

        Parameters
        ----------
        slots : sequence of N + 1 int
            For each interval of the window, the index of one of this problem's intervals.

        Returns
        -------
        SwitchedProblem

        Raises
        ------
        InvalidArgumentError
            If ``slots`` is not a sequence of N + 1 indices in ``0..N``.
        ProblemDefinitionError
            If the constraints do not fit the window's intervals (a pinned or
            shared index beyond an interval's parameters, a general row of
            another width).
        """
        if type(slots) is tuple and all(type(s) is int for s in slots):
            hit = self._window_of.get(slots)
            if hit is not None:
                return hit
        M = self.n_intervals
        try:
            slots = tuple(slots)
        except TypeError as exc:
            raise InvalidArgumentError(f"slots must be a sequence of {M} interval indices") from exc
        if len(slots) != M:
            raise InvalidArgumentError(f"slots has {len(slots)} entries; the problem has {M} intervals")
        slots = tuple(non_negative_int(s, f"slots[{i}]", InvalidArgumentError) for i, s in enumerate(slots))
        if max(slots) >= M:
            raise InvalidArgumentError(f"slots must be interval indices in 0..{M - 1}, got {list(slots)}")
        key = self._window_key(slots)
        win: SwitchedProblem | None = self if key == self._window_key(range(M)) else self._windows.get(key)
        if win is None:
            win = self._windows[key] = self._make_window(slots)
        self._window_of[slots] = win
        return win

    def _switch_into(self, j: int) -> SwitchCost | None:
        """The switch cost of a switch into interval ``j`` (see :meth:`window`); ``None`` for none."""
        if not self._switch:
            return None
        if j >= 1:
            return self._switch[j - 1]
        first = self._switch[0]
        return first if all(c is first for c in self._switch) else None

    def _window_key(self, slots) -> tuple:
        """What makes two windows the same problem: the intervals' classes and the switch costs into them."""
        cls = self._classes
        slots = tuple(slots)
        return (cls[slots[0]],) + tuple((cls[s], self._switch_into(s)) for s in slots[1:])

    def _make_window(self, slots: tuple[int, ...]) -> "SwitchedProblem":
        lb, ub = self._declared
        off = self._off
        behaviors = [self._behaviors[s] for s in slots]
        switch = [self._switch_into(s) or _NO_SWITCH_COST for s in slots[1:]] if self._switch else None
        compiled: CompiledModel | Literal[False] | None
        if self._compiled is None:
            compiled = False  # plain path, by choice or for want of numba
        elif behaviors[0].model_builder is not None:
            compiled = None  # the generated model of the window's string
        else:
            compiled = _remapped_model(self._compiled, slots)
        return SwitchedProblem(behaviors, [self._running[s] for s in slots], self._terminal, self._horizon,
                               switch_cost=switch, params_lower=[lb[off[s]:off[s + 1]] for s in slots],
                               params_upper=[ub[off[s]:off[s + 1]] for s in slots], steps_per_interval=self._K,
                               name=self._name, compiled=compiled, constraints=self._constraint_list,
                               state_dim=self._state_dim if self._state_dim_source == "state_dim" else None)

    @property
    def constraints(self) -> ConstraintSet:
        """The problem's constraints, sorted by how they are enforced."""
        return self._cons

    @property
    def constraint_list(self) -> tuple:
        """The constraint objects as declared."""
        return self._constraint_list

    def feasible_set(self, min_first_interval: float = 0.0):
        """The simple constraints (bounds, groups, ordering, dwell times) as a :class:`~sqpbmpc.feasible.FeasibleSet`.

        The set is built once per ``min_first_interval`` and shared (it is not
        modified by its users).

        Raises
        ------
        ProblemDefinitionError
            If the dwell times and ``min_first_interval`` do not fit in the horizon.
        """
        key = float(min_first_interval)
        fs = self._feasible_sets.get(key)
        if fs is None:
            fs = FeasibleSet(self._lb, self._ub, self.n_switches, key, self._horizon,
                             self._cons.groups, self._cons.min_lengths)
            if len(self._feasible_sets) < 16:
                self._feasible_sets[key] = fs
        return fs

    @property
    def compiled(self) -> CompiledModel | None:
        """The compiled model used by :meth:`evaluate`, if any."""
        return self._compiled

    def __repr__(self) -> str:
        return (
            f"SwitchedProblem(name={self._name!r}, N={self.n_switches}, horizon={self._horizon}, "
            f"n_params={self._layout.n_params}, steps_per_interval={self._K})"
        )

    # ------------------------------------------------------------ validation
    def validate_state(self, x0, name: str = "x0") -> np.ndarray:
        """``x0`` as a finite float vector of the problem's state length.

        The first state of each length is also the probe of the behaviors
        (:meth:`_probe`): each is called once on it, and must return arrays of
        the right shapes.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The state.
        name : str, default "x0"
            How messages name it (``"x"`` for :meth:`MPCController.step <sqpbmpc.MPCController.step>`).

        Raises
        ------
        InvalidArgumentError
            If ``x0`` is not a finite vector, or its length is not the
            declared :attr:`state_dim`, or the behaviors fail on its length
            after another length worked.
        ProblemDefinitionError
            If a behavior fails or returns a wrong shape on the first state
            the problem sees (nothing tells whether the state or the behavior
            is wrong then; declare ``state_dim`` to have the state checked).
        """
        x = float_vector(x0, name, InvalidArgumentError)
        n = x.shape[0]
        if n == 0:
            raise InvalidArgumentError(f"{name} must have at least one component")
        if self._state_dim is not None and n != self._state_dim:
            expect = ("the problem's behaviors expect" if self._state_dim_source == "behaviors"
                      else "the problem's state_dim is")
            raise InvalidArgumentError(f"{name} has {n} components; {expect} {self._state_dim}")
        self._probe(x, name)
        return x

    def validate_tau(self, tau, t0: float) -> np.ndarray:
        """Relative switch times ``s = tau - t0`` after checking order and range.

        Values within ``1e-10 (1 + |t0| + horizon)`` of the feasible set are
        accepted and clipped onto it; anything further is an error.
        """
        N = self.n_switches
        try:
            arr = np.atleast_1d(np.asarray(tau, dtype=float)) if N or np.size(tau) else np.zeros(0)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError("tau must be an array of switch times") from exc
        if arr.shape != (N,):
            raise InvalidArgumentError(f"tau has shape {arr.shape}; the problem has N = {N} switch times")
        if not np.all(np.isfinite(arr)):
            raise InvalidArgumentError(f"tau contains non-finite values: {arr}")
        slack = 1e-10 * (1.0 + abs(t0) + self._horizon)
        s = arr - t0
        if N:
            if s[0] < -slack or s[-1] > self._horizon + slack:
                raise InvalidArgumentError(
                    f"tau must lie in the horizon [t0, t0 + horizon] = [{t0}, {t0 + self._horizon}], got {arr}"
                )
            if np.any(np.diff(s) < -slack):
                raise InvalidArgumentError(f"tau must be non-decreasing, got {arr}")
        return np.clip(np.maximum.accumulate(s) if N else s, 0.0, self._horizon)

    def validate_theta(self, theta) -> np.ndarray:
        """Concatenated parameters after checking the count, the shapes and finiteness."""
        return self._layout.pack_theta(theta)

    def _validate_t0(self, t0, name: str = "t0") -> float:
        return finite_float(t0, name, InvalidArgumentError)

    @property
    def state_dim(self) -> int | None:
        """The declared length of the state (``state_dim``, or the behaviors' own), or ``None``."""
        return self._state_dim

    def _probe(self, x: np.ndarray, name: str = "x0") -> None:
        """Check once per state length that the behaviors (and a compiled model) return the right shapes.

        When they fail on a length after another length worked, the state is
        what is wrong: an :class:`InvalidArgumentError` naming the lengths that work.
        """
        n = x.shape[0]
        if n in self._probed:
            return
        try:
            self._probe_behaviors(x, name)
        except ProblemDefinitionError as exc:
            if not self._probed:
                raise
            known = " or ".join(str(k) for k in sorted(self._probed))
            raise InvalidArgumentError(f"{name} has {n} components; the problem's behaviors expect {known}") from exc
        if self._compiled is not None:
            check_model(self._compiled, self, x)
        self._probed.add(n)

    def _probe_behaviors(self, x: np.ndarray, name: str) -> None:
        n = x.shape[0]
        for i, b in enumerate(self._behaviors):
            th = np.clip(np.zeros(b.n_params), self._lb[self._off[i] : self._off[i + 1]],
                         self._ub[self._off[i] : self._off[i + 1]])
            try:
                f = np.asarray(b.dynamics(x, th), dtype=float)
            except Exception as exc:  # a user callable: report which one failed
                raise ProblemDefinitionError(
                    f"behavior {i} ({b.name}) failed on a state of dimension {n} ({name}): {exc}"
                ) from exc
            if f.shape != (n,):
                raise ProblemDefinitionError(
                    f"behavior {i} ({b.name}) returned shape {f.shape}; expected ({n},) for the state {name}"
                )
            for label, fun, shape in (
                ("jac_x", b.jac_x, (n, n)),
                ("jac_params", b.jac_params, (n, b.n_params)),
            ):
                try:
                    val = fun(x, th)
                except Exception as exc:
                    raise ProblemDefinitionError(
                        f"behavior {i} ({b.name}) {label} failed on a state of dimension {n} ({name}): {exc}"
                    ) from exc
                if np.shape(val) != shape:
                    raise ProblemDefinitionError(
                        f"behavior {i} ({b.name}) {label} returned shape {np.shape(val)}; expected {shape}"
                    )

    def _probe_costs(self, x0: np.ndarray, t0: float, z: np.ndarray, env: Any) -> None:
        """Check once per state length that the running, terminal and switch costs return numbers.

        Run by :meth:`evaluate` on its first call for each state length, with
        that call's ``env`` (the costs may need it), at ``x0`` and the
        parameters in ``z`` (costs that are ``time_dependent`` get the time
        the evaluation gives them: ``t0``, and ``t0 + horizon`` for the
        terminal cost). A cost that raises here is left to the evaluation,
        which reports it as it always does.
        """
        off = self._off
        theta = [z[off[i] : off[i + 1]] for i in range(len(self._behaviors))]

        def timed(cost, t):
            return (t,) if getattr(cost, "time_dependent", False) else ()

        checks = [(f"the running cost of interval {i}", c.fun, (x0, theta[i], env) + timed(c, t0))
                  for i, c in enumerate(self._running)]
        checks.append(("the terminal cost", self._terminal.fun,
                       (x0, env) + timed(self._terminal, t0 + self._horizon)))
        checks += [(f"the switch cost of switch {i + 1}", c.fun, (theta[i + 1], theta[i]))
                   for i, c in enumerate(self._switch)]
        for what, fun, args in checks:
            try:
                val = fun(*args)
            except Exception:  # not this check's business: the evaluation reports it
                continue
            if not _is_number(val):
                got = f"an array of shape {np.shape(val)}" if isinstance(val, (np.ndarray, list, tuple)) \
                    else f"a {type(val).__name__}"
                fun_name = getattr(fun, "__name__", type(fun).__name__)
                raise ProblemDefinitionError(f"{what} ({fun_name}) returned {got}; it must return a number")
        self._costs_probed.add(len(x0))

    # ------------------------------------------------------------ evaluation
    @property
    def python_model(self) -> PythonModel:
        """The behaviors and running costs as the kernels' plain (interpreted) model."""
        return self._python_model

    def evaluate(self, x0: np.ndarray, t0: float, z: np.ndarray, env: Any = None,
                 gradient: bool = False) -> Evaluation:
        """:func:`sqpbmpc.evaluation.evaluate` of this problem: cost, and optionally gradient, at ``z`` (no validation).

        ``z = (theta, tau - t0)`` is the relative decision vector; see
        :func:`~sqpbmpc.evaluation.evaluate` for what it must satisfy.

        Raises
        ------
        SimulationError
            If a state or cost becomes non-finite.
        ProblemDefinitionError
            On the first call for a state length, if a running, terminal or
            switch cost returns something other than a number (:meth:`_probe_costs`).
        """
        if len(x0) not in self._costs_probed:
            self._probe_costs(x0, t0, z, env)
        return evaluate(self, x0, t0, z, env, gradient)

    def costs(self, x0: np.ndarray, t0: float, Z, env: Any = None) -> np.ndarray:
        r"""The costs of many plans from the same state, in one batched call on the compiled path.

        Row ``b`` of ``Z`` is a relative decision vector ``z = (theta, tau - t0)``
        (as for :meth:`evaluate`); its cost is the one :meth:`evaluate` gives,
        :math:`J = \sum_i \int L_i + \sum_i \Phi_i + \Psi`, and ``inf`` for a
        plan whose simulation becomes non-finite (instead of an error: the
        caller screens plans, e.g. :class:`~sqpbmpc.MultiStart`). The forward
        sweeps of all plans run in one compiled call
        (:func:`~sqpbmpc.simulate.rk4_forward_batch`) when the problem has a
        compiled model and ``env`` suits it, else one by one on the plain path;
        the switch costs come from the Python objects and the terminal costs from one
        :meth:`TerminalCost.values` call for all plans.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
            State at ``t0``.
        t0 : float
            Start of the horizon.
        Z : array_like, shape (B, n_theta + N)
            The plans, one per row, each feasible (switch times ordered in
            ``[0, horizon]``: not checked).
        env : object, optional
            Environment data :math:`O(t_0)`.

        Returns
        -------
        ndarray, shape (B,)
        """
        Z = np.atleast_2d(np.asarray(Z, dtype=float))
        lay = self._layout
        if Z.shape[1] != lay.size:
            raise InvalidArgumentError(f"the plans must have {lay.size} entries each, got {Z.shape[1]}")
        off = lay.offsets
        s = Z[:, lay.n_theta:]
        edges = np.concatenate((np.zeros((Z.shape[0], 1)), s, np.full((Z.shape[0], 1), self._horizon)), axis=1)
        durs = np.diff(edges, axis=1)
        starts = t0 + edges[:, :-1]
        compiled = self._compiled
        env_k = None if compiled is None else compiled.env_array(env)
        if env_k is not None and compiled is not None:
            lint, x_end, bad = compiled.forward_batch(x0, durs, self._K, Z[:, : lay.n_theta], off, env_k, starts)
        else:
            lint, x_end, bad = self._python_model.forward_batch(x0, durs, self._K, Z[:, : lay.n_theta], off, env,
                                                                starts)
        out = np.full(Z.shape[0], np.inf)
        ok = np.nonzero(bad < 0)[0]
        if ok.size:
            phi, psi = end_costs_rows(self, Z[ok, : lay.n_theta], x_end[ok], env, t0)
            J = lint[ok].sum(axis=1) + phi + psi
            out[ok] = np.where(np.isfinite(J), J, np.inf)
        return out

    def _prepare(self, x0, t0, theta, tau) -> tuple[np.ndarray, float, np.ndarray]:
        t0 = self._validate_t0(t0)
        x = self.validate_state(x0)
        z = np.concatenate((self.validate_theta(theta), self.validate_tau(tau, t0)))
        return x, t0, z

    def cost(self, x0, t0, theta, tau, env: Any = None) -> float:
        """The cost :math:`J(\\tau, \\theta)` of a plan.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            State at the start of the horizon.
        t0 : float
            Start of the horizon.
        theta : sequence of N + 1 array_like
            Parameters of each interval.
        tau : array_like, shape (N,)
            Absolute switch times, ``t0 <= tau_1 <= ... <= tau_N <= t0 + horizon``.
        env : object, optional
            Environment data :math:`O(t_0)` handed to the costs.

        Returns
        -------
        float
            The cost as integrated on the aligned RK4 grid.

        Raises
        ------
        InvalidArgumentError
            For wrong shapes or counts, non-finite values, or switch times
            outside the horizon or out of order.
        SimulationError
            If the simulation becomes non-finite.
        """
        x, t0, z = self._prepare(x0, t0, theta, tau)
        return self.evaluate(x, t0, z, env).fun

    def gradient(self, x0, t0, theta, tau, env: Any = None) -> tuple[float, Gradient]:
        """The cost and its exact gradient, from one forward and one backward sweep.

        Parameters are those of :meth:`cost`.

        Returns
        -------
        J : float
            The cost.
        grad : Gradient
            ``grad.theta`` (one array per interval), ``grad.tau`` (shape (N,)),
            and the adjoint quantities (durations' derivatives, costates).
        """
        x, t0, z = self._prepare(x0, t0, theta, tau)
        ev = self.evaluate(x, t0, z, env, gradient=True)
        assert ev.gradient is not None  # evaluated with its gradient
        return ev.fun, ev.gradient

    def simulate(self, x0, t0, theta, tau, env: Any = None) -> Trajectory:
        """Simulate a plan and return its trajectory on the integration grid."""
        x, t0, z = self._prepare(x0, t0, theta, tau)
        return self.evaluate(x, t0, z, env).trajectory

r"""One evaluation of a plan: the forward simulation, and the gradient from its adjoint sweep.

:func:`evaluate` runs the stages of the data flow for one point of the
relative decision vector :math:`z = (\theta, \tau - t_0)`:

1. the forward simulation (:mod:`sqpbmpc.simulate`) on grids aligned with the
   switch times, by the problem's compiled model when it has one and the
   environment is an array (:meth:`CompiledModel.env_array
   <sqpbmpc.compiled.CompiledModel.env_array>`), else by its Python model;
   the switch and terminal costs always come from the Python objects (a
   terminal cost that depends on time, ``time_dependent``, is evaluated at
   :math:`t_0 + \Delta`);
2. if asked, or later through :meth:`Evaluation.with_gradient`, the backward
   sweep of :mod:`sqpbmpc.adjoint` over the same stored simulation, which
   gives :math:`\nabla_z J` at the price of about one more simulation.

A line search evaluates trial points without the gradient and adds it to the
accepted one only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .adjoint import Gradient, cost_gradient
from .exceptions import InvalidArgumentError, SimulationError
from .jit import small_kernel
from .simulate import ForwardSweep, Trajectory

__all__ = ["Evaluation", "evaluate"]


@dataclass(frozen=True)
class Evaluation:
    """Cost (and optionally gradient) at one point of the relative decision vector.

    Attributes
    ----------
    fun : float
        The cost :math:`J`.
    grad : ndarray or None
        :math:`\\nabla_z J` over ``z = (theta, tau - t0)``, if requested.
    trajectory : Trajectory
        The simulated plan.
    gradient : Gradient or None
        The structured gradient with costates, if requested.
    time_forward, time_backward : float
        Seconds spent in the forward simulation and in the adjoint sweep.
    sweep : ForwardSweep
        The stored forward simulation, for further adjoint sweeps
        (:meth:`with_gradient`, :func:`~sqpbmpc.adjoint.nonlinear_constraints`).
    """

    fun: float
    grad: np.ndarray | None
    trajectory: Trajectory
    gradient: Gradient | None
    time_forward: float = 0.0
    time_backward: float = 0.0
    sweep: ForwardSweep | None = None

    def with_gradient(self) -> "Evaluation":
        """The same evaluation with its gradient, from the stored forward sweep (no new simulation).

        Raises
        ------
        SimulationError
            If the adjoint sweep produces a non-finite gradient.
        """
        if self.grad is not None:
            return self
        if self.sweep is None:
            raise InvalidArgumentError("this evaluation kept no forward sweep to differentiate")
        t_back = time.perf_counter()
        grad, structured = cost_gradient(self.sweep)
        return Evaluation(self.fun, grad, self.trajectory, structured, self.time_forward,
                          time.perf_counter() - t_back, self.sweep)


@small_kernel
def _interval_grid(z, n_theta, horizon, t0):
    r"""The edges :math:`(0, s_1..s_N, \Delta)` of the intervals of ``z = (theta, s)``, their durations and starts.

    Durations :math:`h_i = e_{i+1} - e_i` and absolute starts :math:`t_0 + e_i`, elementwise as NumPy's
    ``edges[1:] - edges[:-1]`` and ``t0 + edges[:-1]``.
    """
    N = z.shape[0] - n_theta
    edges = np.empty(N + 2)
    edges[0] = 0.0
    for i in range(N):
        edges[i + 1] = z[n_theta + i]
    edges[N + 1] = horizon
    dur = np.empty(N + 1)
    starts = np.empty(N + 1)
    for i in range(N + 1):
        dur[i] = edges[i + 1] - edges[i]
        starts[i] = t0 + edges[i]
    return edges, dur, starts


def _switch_sum(problem, thetas) -> float:
    """:math:`\\sum_i \\Phi_i(\\theta_{i+1}, \\theta_i)` of one plan (``thetas``: one array per interval)."""
    return sum(float(c.fun(thetas[i + 1], thetas[i])) for i, c in enumerate(problem.switch_costs))


def end_costs(problem, th: np.ndarray, x_end: np.ndarray, env: Any, t0: float) -> tuple[float, float]:
    r"""The switch costs :math:`\sum_i \Phi_i(\theta_{i+1}, \theta_i)` and the terminal cost :math:`\Psi`.

    ``th`` holds all parameters, concatenated (split into intervals only if
    there are switch costs). :math:`\Psi` is evaluated at the plan's final
    state :math:`x(t_0 + \Delta)`.

    A terminal cost that is ``time_dependent`` gets the end of the horizon,
    :math:`t_0 + \Delta`. Used by :func:`evaluate`; :func:`end_costs_rows` is
    the same for many plans.
    """
    phi = _switch_sum(problem, problem.layout.theta_views(th)) if problem.switch_costs else 0
    terminal = problem.terminal_cost
    if getattr(terminal, "time_dependent", False):
        return phi, float(terminal.fun(x_end, env, t0 + problem.horizon))
    return phi, float(terminal.fun(x_end, env))


def end_costs_rows(problem, Theta: np.ndarray, X_end: np.ndarray, env: Any, t0: float) -> tuple:
    r""":func:`end_costs` of many plans at once: row ``b`` of ``Theta`` (packed parameters) and of ``X_end``.

    Returns the switch-cost sums (``0`` without switch costs) and the terminal
    costs, each row's numbers exactly those of :func:`end_costs`; the terminal
    costs come from one :meth:`TerminalCost.values <sqpbmpc.TerminalCost.values>` call.
    Used by :meth:`SwitchedProblem.costs <sqpbmpc.SwitchedProblem.costs>`.
    """
    terminal = problem.terminal_cost
    timed = getattr(terminal, "time_dependent", False)
    psi = terminal.values(X_end, env, t0 + problem.horizon if timed else 0.0)
    if not problem.switch_costs:
        return 0, psi
    lay = problem.layout
    phi = np.array([_switch_sum(problem, lay.theta_views(th)) for th in Theta], dtype=float)
    return phi, psi


def evaluate(problem, x0: np.ndarray, t0: float, z: np.ndarray, env: Any = None,
             gradient: bool = False) -> Evaluation:
    r"""Cost, and optionally gradient, of a problem at a relative decision vector (no validation).

    The fast entry point of the optimizers: ``x0`` must be a finite float
    vector and ``z = (theta, tau - t0)`` a float vector of length
    :attr:`layout.size <sqpbmpc.Layout.size>` whose switch part is ordered in
    :math:`[0, \Delta]`. Negative durations are integrated backwards (the
    smooth extension of the cost), which finite-difference checks may use.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem.
    x0 : ndarray
        State at ``t0``.
    t0 : float
        Start of the horizon.
    z : ndarray
        The relative decision vector.
    env : object, optional
        Environment data :math:`O(t_0)`.
    gradient : bool, default False
        Also run the adjoint sweep. Without it the forward sweep is kept, so
        that :meth:`Evaluation.with_gradient` can add the gradient later.

    Returns
    -------
    Evaluation

    Raises
    ------
    SimulationError
        If a state or cost becomes non-finite; the message names the interval
        and the time.
    """
    lay = problem.layout
    off = lay.offsets
    z = np.ascontiguousarray(z, dtype=float)
    th = z[: lay.n_theta]
    H = problem.horizon
    # (0, s, H), the durations and the absolute start of each interval (for models that depend on time)
    edges, dur, starts = _interval_grid(z, lay.n_theta, float(H), float(t0))
    K = problem.steps_per_interval
    t_start = time.perf_counter()
    compiled = problem.compiled
    env_k = None if compiled is None else compiled.env_array(env)
    model = compiled if env_k is not None else problem.python_model
    if env_k is None:
        env_k = env
    xs, stages, kf, kl, lint, bad = model.forward(x0, dur, K, th, off, env_k, starts)
    behaviors = problem.behaviors
    if bad >= 0:
        i, k = divmod(bad, K)
        t_bad = t0 + edges[i] + k * dur[i] / K
        raise SimulationError(
            f"the simulation became non-finite in interval {i} ({behaviors[i].name}) "
            f"in the step starting at t = {t_bad:.6g}",
            interval=i,
            time=t_bad,
        )
    phi, psi = end_costs(problem, th, xs[-1], env, t0)
    if not (math.isfinite(phi) and math.isfinite(psi)):
        raise SimulationError(
            f"the {'switch' if not math.isfinite(phi) else 'terminal'} cost is not finite",
            interval=lay.n_intervals - 1,
            time=t0 + H,
        )
    grid_k, grid_interval = problem._grid_k, problem._grid_interval

    def times():
        return t0 + np.append(np.repeat(edges[:-1], K) + np.repeat(dur, K) * grid_k / K, edges[-1])

    traj = Trajectory(times, xs, grid_interval.copy(), lint, phi, psi)
    sweep = ForwardSweep(problem, model, env, env_k, x0, th, dur, stages, kf, kl, traj, t0, starts)
    ev = Evaluation(traj.cost, None, traj, None, time.perf_counter() - t_start, 0.0, sweep)
    return ev.with_gradient() if gradient else ev

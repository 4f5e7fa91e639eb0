r"""Forward simulation of a string of behaviors on grids aligned with the switch times.

Interval :math:`i` of duration :math:`h_i = \tau_{i+1} - \tau_i` is integrated
with ``K`` classical Runge--Kutta (RK4) steps of size :math:`\delta_i = h_i / K`.
This is the time-scaled form of the method (:math:`s \in [0, 1]`,
:math:`dx/ds = h_i f_i(x, \theta_i)`): the grid moves with the switch times, so
the computed cost is a smooth function of :math:`\tau` and zero-length intervals
are simply steps of size zero. The running cost is integrated by the same
scheme on the augmented state :math:`(x, q)`, :math:`\dot q = L_i(x, \theta_i)`:

.. math::

    X_1 = x_k,\quad X_j = x_k + c_j \delta_i\, k_{j-1},\quad
    (k_j, \ell_j) = (f_i(X_j, \theta_i), L_i(X_j, \theta_i)),

    x_{k+1} = x_k + \delta_i \sum_j b_j k_j,\qquad
    q_{k+1} = q_k + \delta_i \sum_j b_j \ell_j,

with :math:`c = (0, \tfrac12, \tfrac12, 1)` and
:math:`b = (\tfrac16, \tfrac13, \tfrac13, \tfrac16)`.

Each stage is evaluated at its absolute time

.. math::

    t_{k,j} = t_0 + e_i + (k + c_j)\, \delta_i, \qquad e_i = \sum_{l < i} h_l,

so that dynamics and costs may depend on :math:`t` (a reference to track);
the adjoint (:mod:`sqpbmpc.adjoint`) differentiates through these times.

The kernel below is plain loops over preallocated arrays calling one narrow
interface, ``rhs(i, t, x, theta_i, env, f_out) -> L_i``, which writes
:math:`f_i` at time ``t`` into the (zero-filled) stage slot ``f_out``, so the
same source runs in the interpreter or compiled, and allocates nothing per
stage. (Models written without time are adapted to it by
:mod:`sqpbmpc.compiled`.)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Trajectory", "ForwardSweep", "rk4_forward", "rk4_forward_batch", "rk4_step", "RK4_B", "RK4_C"]

#: RK4 weights ``b_j``.
RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)
#: RK4 nodes ``c_j``.
RK4_C = (0.0, 0.5, 0.5, 1.0)


def rk4_step(f, x, h, t=None):
    r"""One classical RK4 step of :math:`\dot x = f(x)` (or :math:`f(t, x)`): the scheme of :func:`rk4_forward`.

    .. math::

        k_1 = f(x),\ k_2 = f(x + \tfrac h2 k_1),\ k_3 = f(x + \tfrac h2 k_2),\ k_4 = f(x + h k_3),
        \qquad x^+ = x + \tfrac h6 (k_1 + 2 k_2 + 2 k_3 + k_4).

    With ``t`` given, ``f`` is called as ``f(s, x)`` at the stage times
    :math:`s = t, t + h/2, t + h/2, t + h`. Only arithmetic, so ``x`` may be a
    NumPy array or a symbolic vector (CasADi). The closed-loop plant
    (:func:`~sqpbmpc.simulate_closed_loop`) and the CasADi baseline use it.
    """
    if t is None:
        def g(c, y):
            return f(y)
    else:
        def g(c, y):
            return f(t + c * h, y)
    k1 = g(0.0, x)
    k2 = g(0.5, x + 0.5 * h * k1)
    k3 = g(0.5, x + 0.5 * h * k2)
    k4 = g(1.0, x + h * k3)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_forward(x0, dur, K, th, off, env, rhs, t_start):
    """Integrate the augmented system over all intervals and keep what the adjoint needs.

    Parameters
    ----------
    x0 : ndarray, shape (n,)
        Initial state.
    dur : ndarray, shape (M,)
        Interval durations :math:`h_i \\ge 0`.
    K : int
        Steps per interval.
    th : ndarray
        All parameters, concatenated; interval ``i`` uses ``th[off[i]:off[i + 1]]``.
    off : ndarray of int, shape (M + 1,)
        Parameter offsets.
    env : object
        Environment data handed to ``rhs``.
    rhs : callable
        ``rhs(i, t, x, theta_i, env, f_out) -> L``: writes :math:`f_i(x, \\theta_i, t)`
        into ``f_out`` (shape ``(n,)``, zero-filled on entry) and returns
        :math:`L_i(x, \\theta_i, O, t)`; it must not modify its other arguments
        (``x`` is a view of ``stages``).
    t_start : ndarray, shape (M,)
        Absolute start time :math:`t_0 + e_i` of each interval; stage ``j``
        of step ``k`` runs at ``t_start[i] + (k + c_j) h_i / K``.

    Returns
    -------
    xs : ndarray, shape (M K + 1, n)
        States at the grid nodes; node ``i K + k`` is step ``k`` of interval ``i``.
    stages : ndarray, shape (M K, 4, n)
        The stage states :math:`X_j` of every step.
    kf : ndarray, shape (M K, 4, n)
        The stage derivatives :math:`k_j`.
    kl : ndarray, shape (M K, 4)
        The stage running costs :math:`\\ell_j`.
    lint : ndarray, shape (M,)
        The running-cost integral of each interval.
    bad : int
        ``-1`` if every value stayed finite, else the index of the first step
        that produced a non-finite state or cost (the arrays are then filled
        only up to it).
    """
    M = dur.shape[0]
    n = x0.shape[0]
    S = M * K
    xs = np.empty((S + 1, n))
    stages = np.empty((S, 4, n))
    kf = np.empty((S, 4, n))
    kl = np.empty((S, 4))
    lint = np.zeros(M)
    xs[0] = x0
    # Element loops rather than array expressions: each temporary array would
    # cost an allocation in the compiled kernel (see sqpbmpc.compiled).
    for i in range(M):
        dt = dur[i] / K
        ti = t_start[i]
        thi = th[off[i] : off[i + 1]]
        for k in range(K):
            s = i * K + k
            x = xs[s]
            qinc = 0.0
            for j in range(4):
                xj = stages[s, j]  # X_j = x_k + c_j dt k_{j-1}
                for m in range(n):
                    xj[m] = x[m] if j == 0 else x[m] + (RK4_C[j] * dt) * kf[s, j - 1, m]
                fj = kf[s, j]
                for m in range(n):
                    fj[m] = 0.0
                lj = rhs(i, ti + (k + RK4_C[j]) * dt, xj, thi, env, fj)
                kl[s, j] = lj
                qinc += RK4_B[j] * lj
            xnew = xs[s + 1]  # x_{k+1} = x_k + dt sum_j b_j k_j
            finite = np.isfinite(qinc)
            for m in range(n):
                v = x[m]
                for j in range(4):
                    v += (RK4_B[j] * dt) * kf[s, j, m]
                xnew[m] = v
                finite = finite and np.isfinite(v)
            lint[i] += dt * qinc
            if not finite:
                return xs, stages, kf, kl, lint, s
    return xs, stages, kf, kl, lint, -1


def rk4_forward_batch(x0, durs, K, ths, off, env, rhs, t_starts, forward):
    """``forward`` (:func:`rk4_forward`) of many plans from the same state, keeping only what their costs need.

    Parameters
    ----------
    x0 : ndarray, shape (n,)
        Initial state.
    durs : ndarray, shape (B, M)
        The interval durations of each plan.
    K, off, env, rhs :
        As for :func:`rk4_forward`.
    ths : ndarray, shape (B, n_theta)
        The parameters of each plan.
    t_starts : ndarray, shape (B, M)
        The intervals' absolute start times of each plan.
    forward : callable
        :func:`rk4_forward` itself, or its compiled form in the kernels (an
        argument, so that the loop compiles with it inlined).

    Returns
    -------
    lint : ndarray, shape (B, M)
        The running-cost integral of each interval of each plan.
    x_end : ndarray, shape (B, n)
        The final state of each plan.
    bad : ndarray of int, shape (B,)
        ``-1`` for a plan that stayed finite, else its first non-finite step.
    """
    B = durs.shape[0]
    n = x0.shape[0]
    lint = np.zeros((B, durs.shape[1]))
    x_end = np.zeros((B, n))
    bad = np.full(B, -1)
    for b in range(B):
        xs, _, _, _, lb, fail = forward(x0, durs[b], K, ths[b], off, env, rhs, t_starts[b])
        lint[b] = lb
        x_end[b] = xs[-1]
        bad[b] = fail
    return lint, x_end, bad


class Trajectory:
    """A simulated plan: the grid, the states on it, and the parts of the cost.

    Attributes
    ----------
    t : ndarray, shape (M K + 1,)
        Absolute time of each grid node (nodes of a zero-length interval share a time).
    x : ndarray, shape (M K + 1, n)
        State at each node.
    interval : ndarray of int, shape (M K + 1,)
        Interval whose behavior drives the step that starts at the node (the
        last node belongs to the last interval).
    running_cost : ndarray, shape (M,)
        :math:`\\int_{\\tau_i}^{\\tau_{i+1}} L_i\\,dt` for each interval, as integrated.
    switch_cost : float
        :math:`\\sum_i \\Phi_i(\\theta_i, \\theta_{i-1})`.
    terminal_cost : float
        :math:`\\Psi(x(t_0 + \\Delta))`.

    Notes
    -----
    ``t`` may be given as a zero-argument function instead of an array: the
    optimizers simulate many plans whose grid nobody reads, so the
    simulation passes the grid's formula and ``t`` is computed on first access.
    """

    __slots__ = ("_t", "x", "interval", "running_cost", "switch_cost", "terminal_cost")

    def __init__(self, t, x: np.ndarray, interval: np.ndarray, running_cost: np.ndarray, switch_cost: float,
                 terminal_cost: float):
        self._t = t
        self.x = x
        self.interval = interval
        self.running_cost = running_cost
        self.switch_cost = switch_cost
        self.terminal_cost = terminal_cost

    @property
    def t(self) -> np.ndarray:
        """Absolute time of each grid node."""
        if callable(self._t):
            self._t = self._t()
        return self._t

    def __repr__(self) -> str:
        return (f"Trajectory(nodes={self.x.shape[0]}, intervals={self.running_cost.shape[0]}, "
                f"cost={self.cost:.6g})")

    @property
    def cost(self) -> float:
        """The total cost :math:`J`."""
        return float(np.add.reduce(self.running_cost) + self.switch_cost + self.terminal_cost)  # = .sum(), sooner


@dataclass(frozen=True, eq=False)
class ForwardSweep:
    """One forward simulation of a plan, with everything its adjoint sweeps need.

    Made by :func:`sqpbmpc.evaluation.evaluate`; read by the backward sweeps of
    :mod:`sqpbmpc.adjoint`. Nothing in it is modified after the simulation.

    Attributes
    ----------
    problem : SwitchedProblem
        The simulated problem.
    model : PythonModel or CompiledModel
        The kernels that ran (:mod:`sqpbmpc.compiled`); the adjoint runs the same.
    env : object
        The environment data :math:`O(t_0)` as given (for the terminal, switch
        and constraint functions).
    env_kernel : object
        The environment as the model's kernels take it.
    x0 : ndarray
        Initial state.
    th : ndarray
        All parameters, concatenated.
    thetas : list of ndarray
        Views of ``th``, one per interval (made on first access).
    dur : ndarray, shape (N + 1,)
        Interval durations.
    stages, kf, kl : ndarray
        The stage states, derivatives and running costs of :func:`rk4_forward`.
    trajectory : Trajectory
        The simulated plan.
    t0 : float
        Start of the horizon.
    t_start : ndarray, shape (N + 1,)
        Absolute start time of each interval, as the simulation used it.
    """

    problem: Any
    model: Any
    env: Any
    env_kernel: Any
    x0: np.ndarray
    th: np.ndarray
    dur: np.ndarray
    stages: np.ndarray
    kf: np.ndarray
    kl: np.ndarray
    trajectory: Trajectory
    t0: float = 0.0
    t_start: np.ndarray | None = None

    @functools.cached_property
    def thetas(self) -> list:
        """Views of :attr:`th`, one per interval."""
        return self.problem.layout.theta_views(self.th)

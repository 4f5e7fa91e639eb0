r"""The backward sweep: the discrete adjoint of the RK4 simulation.

For each step of :func:`~sqpbmpc.simulate.rk4_forward`, with costate
:math:`a = \bar x_{k+1}` and :math:`\bar q = 1`, reverse-mode differentiation
of the step gives the stage adjoints

.. math::

    \bar k_j = \delta\, b_j\, a + c_{j+1} \delta\, \bar X_{j+1}, \qquad
    \bar X_j = \Big(\frac{\partial f_i}{\partial x}\Big)^{\!T}\!(X_j)\, \bar k_j
             + \delta\, b_j \Big(\frac{\partial L_i}{\partial x}\Big)^{\!T}\!(X_j),

(for :math:`j = 4, 3, 2, 1`, with :math:`\bar X_5 = 0`), and then

.. math::

    \bar x_k = a + \sum_j \bar X_j, \qquad
    \bar\theta_i \mathrel{+}= \sum_j \Big(\frac{\partial f_i}{\partial \theta_i}\Big)^{\!T} \bar k_j
               + \delta\, b_j \Big(\frac{\partial L_i}{\partial \theta_i}\Big)^{\!T},

    \bar\delta = a^T \sum_j b_j k_j + \sum_j b_j \ell_j
               + \sum_{j \ge 2} c_j\, k_{j-1}^T \bar X_j .

The node costates :math:`\bar x_k` are the discrete costates :math:`\lambda(t_k)`
(Theorem 2.1 in the limit of a fine grid), the sums
:math:`\bar\theta_i` are the parameter costates :math:`\rho_i(\tau_i)`, and
:math:`\partial J/\partial h_i = \sum_k \bar\delta_k / K` is the derivative with
respect to the interval's duration, which tends to the interval's
Hamiltonian :math:`H_i = L_i + \lambda^T f_i` (constant along an autonomous
interval). The switch-time gradient follows as
:math:`\partial J/\partial \tau_i = \partial J/\partial h_{i-1} - \partial J/\partial h_i`,
the jump of the Hamiltonian. Because this is the exact derivative of the
computed cost, line searches and quasi-Newton updates see a consistent gradient.

With stages at absolute times :math:`t_{k,j} = t_0 + e_i + (k + c_j)\,h_i/K`
(:mod:`sqpbmpc.simulate`, :math:`e_i = \sum_{l<i} h_l`), a time-dependent model
adds the adjoint of each stage's time,

.. math::

    \bar t_{k,j} = \bar k_j^T \frac{\partial f_i}{\partial t}(X_j, t_{k,j})
                 + \delta\, b_j \frac{\partial L_i}{\partial t}(X_j, t_{k,j}),

to the derivative with respect to the interval's own duration, weighted by
:math:`\partial t_{k,j}/\partial h_i = (k + c_j)/K`, and, whole, to those of
all earlier intervals (:math:`\partial t_{k,j}/\partial h_l = 1` for
:math:`l < i`: they shift its start), so that the gradient stays the exact
gradient of the computed cost. For a model without time these terms are zero
and are not computed.

On top of the kernel, :func:`backward` runs the sweep over a stored forward
simulation (:class:`~sqpbmpc.simulate.ForwardSweep`), :func:`cost_gradient`
assembles :math:`\nabla_z J` (with the switch costs' gradients) and
:func:`nonlinear_constraints` the Jacobians of the terminal and path
constraints, each one more sweep of the same simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constraints import TerminalConstraint
from .exceptions import InvalidArgumentError, SimulationError
from .jit import small_kernel
from .simulate import RK4_B, RK4_C

__all__ = ["Gradient", "rk4_adjoint", "backward", "cost_gradient", "nonlinear_constraints"]


def rk4_adjoint(stages, kf, kl, dur, K, th, off, env, jac, lam_end, cost_weight, node_src, t_start, timed):
    """Sweep backwards through the stored RK4 steps.

    The same sweep differentiates the cost and, with ``cost_weight = 0`` and
    costate sources at the nodes, any function of the grid states (a terminal
    constraint: ``lam_end`` its gradient; a path constraint: ``node_src`` the
    gradients of its node terms), which :mod:`sqpbmpc.constraints` uses.

    Parameters
    ----------
    stages, kf, kl : ndarray
        Stored stage states, stage derivatives and stage running costs from
        :func:`~sqpbmpc.simulate.rk4_forward`.
    dur, K, th, off, env
        As for :func:`~sqpbmpc.simulate.rk4_forward`.
    jac : callable
        ``jac(i, t, x, theta_i, env, fx, fp, lx, lp, ft) -> L_t``: writes
        :math:`\\partial f_i/\\partial x` into ``fx`` ``(n, n)``,
        :math:`\\partial f_i/\\partial \\theta_i` into ``fp`` ``(n, p_i)``,
        :math:`\\partial L_i/\\partial x` into ``lx`` ``(n,)``,
        :math:`\\partial L_i/\\partial \\theta_i` into ``lp`` ``(p_i,)`` and
        :math:`\\partial f_i/\\partial t` into ``ft`` ``(n,)``, all
        zero-filled on entry (so it writes only the nonzero entries), and
        returns :math:`\\partial L_i/\\partial t`, at time ``t``.
    lam_end : ndarray, shape (n,)
        :math:`\\lambda(t_0 + \\Delta) = \\nabla \\Psi`.
    cost_weight : float
        Weight of the running cost (1 for the cost's gradient, 0 for a constraint's).
    node_src : ndarray, shape (M K + 1, n) or (0, n)
        Derivatives of node terms with respect to the node states, added to the
        costate at each node (an empty array for none).
    t_start : ndarray, shape (M,)
        The intervals' absolute start times, as in the forward simulation.
    timed : bool
        Whether the model depends on time: only then are ``ft`` and ``L_t``
        read, and the stage times differentiated.

    Returns
    -------
    lam : ndarray, shape (M K + 1, n)
        Discrete costates at the grid nodes.
    gth : ndarray
        :math:`\\partial J / \\partial \\theta` from the running costs (all intervals, concatenated).
    gdur : ndarray, shape (M,)
        :math:`\\partial J / \\partial h_i`.
    """
    M = dur.shape[0]
    S = stages.shape[0]
    n = stages.shape[2]
    lam = np.empty((S + 1, n))
    lam[S] = lam_end
    src = node_src.shape[0] > 0
    if src:
        for m in range(n):
            lam[S, m] += node_src[S, m]
    gth = np.zeros(th.shape[0])
    gdur = np.zeros(M)
    bk = np.empty((4, n))
    fx = np.empty((n, n))
    lx = np.empty(n)
    ft = np.empty(n)
    t_later = 0.0  # sum of the stage-time adjoints of the intervals after i
    # Element loops rather than matrix products and array expressions: in the
    # compiled kernel (see sqpbmpc.compiled) ``fx.T @ v`` would call BLAS on
    # 3 x 3 matrices and every temporary would cost an allocation.
    for i in range(M - 1, -1, -1):
        dt = dur[i] / K
        lo = off[i]
        hi = off[i + 1]
        thi = th[lo:hi]
        fp = np.empty((n, hi - lo))
        lp = np.empty(hi - lo)
        gsum = 0.0
        t_sum = 0.0  # sum over the interval's stages of tbar
        t_own = 0.0  # ... of tbar (k + c_j)
        for k in range(K - 1, -1, -1):
            s = i * K + k
            a = lam[s + 1]
            anew = lam[s]
            gdt = 0.0
            for j in range(4):  # bk_j = dt b_j a;  gdt += b_j (a . k_j + l_j)
                akj = 0.0
                for m in range(n):
                    bk[j, m] = (RK4_B[j] * dt) * a[m]
                    akj += a[m] * kf[s, j, m]
                gdt += RK4_B[j] * (akj + cost_weight * kl[s, j])
            for m in range(n):
                anew[m] = a[m]
            for j in range(3, -1, -1):
                fx[:] = 0.0
                fp[:] = 0.0
                lx[:] = 0.0
                lp[:] = 0.0
                if timed:
                    ft[:] = 0.0
                lt = jac(i, t_start[i] + (k + RK4_C[j]) * dt, stages[s, j], thi, env, fx, fp, lx, lp, ft)
                wl = RK4_B[j] * dt * cost_weight
                if timed:  # tbar = bk_j . f_t + wl L_t (bk_j is complete: stages j+1.. are done)
                    tb = wl * lt
                    for m in range(n):
                        tb += bk[j, m] * ft[m]
                    t_sum += tb
                    t_own += (k + RK4_C[j]) * tb
                # bX = fx^T bk_j + wl lx;  a_new += bX;  bk_{j-1} += c_j dt bX;  gdt += c_j k_{j-1} . bX
                kbx = 0.0
                for m in range(n):
                    bx = 0.0
                    for r in range(n):
                        bx += fx[r, m] * bk[j, r]
                    bx += wl * lx[m]
                    anew[m] += bx
                    if j > 0:
                        bk[j - 1, m] += (RK4_C[j] * dt) * bx
                        kbx += kf[s, j - 1, m] * bx
                gdt += RK4_C[j] * kbx
                for m in range(hi - lo):  # gth_i += fp^T bk_j + wl lp
                    g = 0.0
                    for r in range(n):
                        g += fp[r, m] * bk[j, r]
                    gth[lo + m] += g + wl * lp[m]
            if src:
                for m in range(n):
                    anew[m] += node_src[s, m]
            gsum += gdt
        gdur[i] = gsum / K
        if timed:
            gdur[i] += t_own / K + t_later
            t_later += t_sum
    return lam, gth, gdur


@dataclass(frozen=True)
class Gradient:
    """The gradient of the cost, and the adjoint quantities behind it.

    Attributes
    ----------
    theta : list of ndarray
        :math:`\\partial J / \\partial \\theta_i` for each interval.
    tau : ndarray, shape (N,)
        :math:`\\partial J / \\partial \\tau_i` (the jump of the Hamiltonian).
    duration : ndarray, shape (N + 1,)
        :math:`\\partial J / \\partial h_i`, the derivative with respect to each
        interval's duration (tends to the interval's Hamiltonian :math:`H_i`).
    costate : ndarray, shape (M K + 1, n)
        Discrete costates :math:`\\lambda` at the grid nodes of the trajectory.
    """

    theta: list
    tau: np.ndarray
    duration: np.ndarray
    costate: np.ndarray


def backward(sweep, lam_end: np.ndarray, cost_weight: float = 1.0, node_src: np.ndarray | None = None):
    """The adjoint sweep over a stored forward simulation, by the model that ran it.

    Parameters
    ----------
    sweep : ForwardSweep
        The forward simulation.
    lam_end : ndarray, shape (n,)
        The costate at the end of the horizon.
    cost_weight : float, default 1
        Weight of the running cost (0 differentiates a function of the states only).
    node_src : ndarray, shape (M K + 1, n), optional
        Sources added to the node costates (the gradients of a function of the node states).

    Returns
    -------
    lam : ndarray, shape (M K + 1, n)
        The node costates.
    gth : ndarray
        The derivative with respect to all parameters, concatenated.
    gdur : ndarray, shape (N + 1,)
        The derivative with respect to each interval's duration.
    """
    P = sweep.problem
    if node_src is None:
        node_src = np.zeros((0, sweep.x0.shape[0]))
    return sweep.model.adjoint(sweep.stages, sweep.kf, sweep.kl, sweep.dur, P.steps_per_interval, sweep.th,
                               P.layout.offsets, sweep.env_kernel, lam_end, cost_weight, node_src, sweep.t_start)


def cost_gradient(sweep) -> tuple[np.ndarray, Gradient]:
    r"""The gradient of the cost over :math:`z = (\theta, s)`, and its structured form.

    The costate starts from :math:`\nabla \Psi(x(t_0 + \Delta))`; the switch
    costs add :math:`\partial \Phi_i/\partial \theta_i` and
    :math:`\partial \Phi_i/\partial \theta_{i-1}`; the switch times get
    :math:`\partial J/\partial s_i = \partial J/\partial h_{i-1} - \partial J/\partial h_i`.

    Raises
    ------
    SimulationError
        If the gradient is not finite.
    """
    P = sweep.problem
    lay = P.layout
    off = lay.offsets
    traj = sweep.trajectory
    psi = P.terminal_cost
    if getattr(psi, "time_dependent", False):
        lam_end = np.asarray(psi.grad_x(traj.x[-1], sweep.env, sweep.t0 + P.horizon), dtype=float)
    else:
        lam_end = np.asarray(psi.grad_x(traj.x[-1], sweep.env), dtype=float)
    lam, gth, gdur = backward(sweep, lam_end)
    if P.switch_costs:
        thetas = sweep.thetas
        for i, c in enumerate(P.switch_costs):
            g_cur, g_prev = c.grad(thetas[i + 1], thetas[i])
            gth[off[i + 1] : off[i + 2]] += g_cur
            gth[off[i] : off[i + 1]] += g_prev
    grad, gs, finite = _gradient_vector(gth, gdur)
    if not finite:
        raise SimulationError("the adjoint sweep produced a non-finite gradient")
    # grad is a copy: the structured form may keep views of gth and gs, which nothing else holds.
    return grad, Gradient(lay.theta_views(gth), gs, gdur, lam)


@small_kernel
def _gradient_vector(gth, gdur):
    r"""``grad = (gth, gs)``, :math:`\partial J/\partial s_i = \partial J/\partial h_{i-1} - \partial J/\partial h_i`.

    Returns ``(grad, gs, finite)``: ``grad`` a new array, ``gs`` another, each entry as NumPy's
    ``gdur[:-1] - gdur[1:]``, and whether every entry of ``grad`` is finite.
    """
    nt = gth.shape[0]
    N = gdur.shape[0] - 1
    grad = np.empty(nt + N)
    gs = np.empty(N)
    finite = True
    for j in range(nt):
        grad[j] = gth[j]
        finite = finite and np.isfinite(gth[j])
    for i in range(N):
        v = gdur[i] - gdur[i + 1]
        gs[i] = v
        grad[nt + i] = v
        finite = finite and np.isfinite(v)
    return grad, gs, finite


def nonlinear_constraints(evaluation, jacobian: bool = False,
                          aggregate: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    r"""Values (and Jacobian over ``z``) of a problem's nonlinear constraints at an evaluated plan.

    Terminal constraints contribute their components :math:`g_j(x(t_0 + \Delta))`;
    each path constraint one value, the KS aggregate of its values
    :math:`c_k` at the grid nodes after :math:`t_0` (each node's components
    counted apart; :math:`K` values in all, see :mod:`sqpbmpc.constraints`),

    .. math::

        \mathrm{KS}(c) = c_{\max} + \frac{1}{\rho} \log \sum_k e^{\rho (c_k - c_{\max})}
        \in \Big[c_{\max},\ c_{\max} + \frac{\log K}{\rho}\Big]

    (smooth: what the SQP linearizes), or with ``aggregate=False`` their
    largest, :math:`c_{\max}`: the constraint itself, whose violation the
    aggregate overstates by up to :math:`\log K / \rho`. Jacobian rows come from adjoint sweeps
    of the evaluation's own simulation: the costate starts from
    :math:`\nabla g_j` (terminal) or collects the KS-weighted node gradients
    (path), with the running cost switched off.

    Parameters
    ----------
    evaluation : Evaluation
        An evaluated plan (:func:`~sqpbmpc.evaluation.evaluate`); its
        environment data are those the constraints see.
    jacobian : bool, default False
        Also compute :math:`\partial h / \partial z` (of the aggregates).
    aggregate : bool, default True
        A path constraint's value is its KS aggregate; ``False``: its largest
        node value (no Jacobian).

    Returns
    -------
    h : ndarray, shape (m,)
        Constraint values; the plan satisfies them when ``h <= 0``.
    jac : ndarray, shape (m, dim z) or None
        :math:`\partial h / \partial z`, if requested.

    Raises
    ------
    SimulationError
        If a constraint value is not finite.
    InvalidArgumentError
        For ``jacobian`` without ``aggregate`` (the largest node value is not differentiable).
    """
    if jacobian and not aggregate:
        raise InvalidArgumentError("the Jacobian is that of the KS aggregates: jacobian=True needs aggregate=True")
    sweep = evaluation.sweep
    P = sweep.problem
    env = sweep.env
    traj = evaluation.trajectory
    lay = P.layout
    off = lay.offsets
    vals: list[float] = []
    rows: list[np.ndarray] = []
    n = traj.x.shape[1]
    for c in P.constraints.nonlinear:
        if isinstance(c, TerminalConstraint):
            g = c.values(traj.x[-1], env)
            vals.extend(g)
            if jacobian:
                G = c.jacobian(traj.x[-1], env).reshape(g.size, n)
                for gj in G:
                    _, gth, gdur = backward(sweep, gj, 0.0)
                    rows.append(np.concatenate((gth, gdur[:-1] - gdur[1:])))
            continue
        X, iv = traj.x[1:], traj.interval[1:]  # the nodes after t0
        cv = c.node_values(X, sweep.thetas, iv, env)
        cmax = float(cv.max())
        if not aggregate:
            vals.append(cmax)
            continue
        w = np.exp(c.rho * (cv - cmax))
        total = w.sum()
        vals.append(cmax + np.log(total) / c.rho)
        if jacobian:
            w /= total
            Jx, Jp = c.node_jacobians(X, sweep.thetas, iv, env)
            # Node k's source sum_j w_kj dc_kj/dx: one (1, m) @ (m, n) product per node, as stacked matmul
            # (the same product whatever the number of nodes); the direct theta terms summed node by node.
            src = np.zeros((traj.x.shape[0], n))
            src[1:] = np.matmul(w[:, None, :], Jx)[:, 0, :]
            gth_direct = np.zeros(lay.n_theta)
            for i, Jpi in enumerate(Jp):
                if lay.n_params[i] and Jpi.any():  # (a constraint of the state alone has none)
                    gth_direct[off[i]:off[i + 1]] = np.matmul(w[iv == i][:, None, :], Jpi)[:, 0, :].sum(axis=0)
            _, gth, gdur = backward(sweep, np.zeros(n), 0.0, src)
            rows.append(np.concatenate((gth + gth_direct, gdur[:-1] - gdur[1:])))
    h = np.array(vals, dtype=float)
    if not np.all(np.isfinite(h)):
        raise SimulationError("a nonlinear constraint is not finite at this plan")
    return h, (np.array(rows).reshape(h.size, lay.size) if jacobian else None)

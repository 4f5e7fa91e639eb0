r"""The orbit problem: follow an adapted limit-cycle field onto a circle (paper Section III).

Behavior: the unicycle following the field of eq. (25),
:math:`\theta = (g_s, g_c, \omega, r)`; costs

.. math::

    L = \tfrac{\rho_1}{2}(v - v_d)^2 + \tfrac{\rho_2}{2}\omega^2
        + \tfrac{\rho_r}{2}(|p - c| - r_d)^2, \qquad
    \Psi = \tfrac{\rho_3}{2}(|p(t_0 + \Delta) - c| - r_d)^2 .

With :math:`\rho_r = 0` this is the paper's cost exactly.

The problem carries two descriptions of the same behavior and running cost:
the Python objects built from :mod:`sqpbmpc.behaviors` (the reference, and the
plain path) and a numba :class:`~sqpbmpc.CompiledModel` (:func:`orbit_model`)
that writes the same formulas out in scalar form for the compiled kernels.
The problem checks that the two agree when it first sees a state, and the
tests compare them at random points.
"""

from __future__ import annotations

import functools

import numpy as np

from sqpbmpc import CompiledModel, InvalidArgumentError, RunningCost, SwitchedProblem, TerminalCost
from sqpbmpc._validation import non_negative_int
from sqpbmpc.behaviors import orbit_field, unicycle_behavior, vector_field_law
from sqpbmpc.jit import use_compiled

from .common import Scenario, settings

__all__ = ["orbit_problem", "orbit_model", "ORBIT_DEFAULTS"]

#: Defaults of ``spec/problems.md``, section 1.
ORBIT_DEFAULTS = dict(
    center=(0.0, 0.0),
    r_d=2.0,
    v_d=1.0,
    rho1=1.0,
    rho2=0.5,
    rho3=10.0,
    rho_r=1.0,
    steps_per_interval=25,
    horizon=4.0,
    dt=0.1,
    duration=20.0,
    x0=(-4.0, -3.0, 0.0),
    theta_lower=(0.1, 0.0, -3.0, 0.5),
    theta_upper=(3.0, 3.0, 3.0, 5.0),
    theta_init=(1.0, 1.0, 0.5, 2.0),
)


@functools.lru_cache(maxsize=None)
def orbit_model(center=(0.0, 0.0), r_d=2.0, v_d=1.0, rho1=1.0, rho2=0.5, rho_r=1.0) -> CompiledModel:
    r"""The compiled model of the orbit behavior and running cost (memoized by its numbers).

    With :math:`\tilde x = p - c`, :math:`\varrho = |\tilde x|`,
    :math:`\gamma = g_c (r - \varrho)`, :math:`h = (\cos x_3, \sin x_3)`:

    .. math::

        u = g_s (\gamma \tilde x + \omega R \tilde x), \quad
        v = u \cdot h, \quad w = h_1 u_2 - h_2 u_1, \quad
        f = (v h_1, v h_2, w),

    the formulas of :func:`~sqpbmpc.behaviors.orbit_field`,
    :func:`~sqpbmpc.behaviors.vector_field_law` and
    :func:`~sqpbmpc.behaviors.unicycle_behavior`, with their chain-rule
    Jacobians, and the running cost of the module docstring. The environment
    is unused (``env=None`` becomes an empty ``(0, 2)`` array).
    """
    import numba

    cx, cy = (float(v) for v in center)
    r_d, v_d, rho1, rho2, rho_r = float(r_d), float(v_d), float(rho1), float(rho2), float(rho_r)
    jit = numba.njit(cache=False, error_model="numpy")

    @jit
    def controls(x, th):
        gs, gc, w, r = th[0], th[1], th[2], th[3]
        d0 = x[0] - cx
        d1 = x[1] - cy
        rho = np.hypot(d0, d1)
        gam = gc * (r - rho)
        u0 = gs * (gam * d0 + w * d1)
        u1 = gs * (-w * d0 + gam * d1)
        c = np.cos(x[2])
        s = np.sin(x[2])
        return u0, u1, u0 * c + u1 * s, c * u1 - s * u0, c, s, d0, d1, rho

    @jit
    def rhs(i, x, th, env, f):
        u0, u1, v, w, c, s, d0, d1, rho = controls(x, th)
        f[0] = v * c
        f[1] = v * s
        f[2] = w
        e = rho - r_d
        return 0.5 * rho1 * (v - v_d) ** 2 + 0.5 * rho2 * w**2 + 0.5 * rho_r * e**2

    @jit
    def chain(F, L, m, q0, q1, c, s, a, b):
        # Column m of the behavior's (F) and the cost's (L) derivative from the field's
        # column (q0, q1): the law maps it to (dv, dw), the unicycle to f_u (dv, dw).
        dv = c * q0 + s * q1
        dw = c * q1 - s * q0
        F[0, m] = c * dv
        F[1, m] = s * dv
        F[2, m] = dw
        L[m] = a * dv + b * dw

    @jit
    def jac(i, x, th, env, fx, fp, lx, lp):
        gs, gc, w_f, r = th[0], th[1], th[2], th[3]
        u0, u1, v, w, c, s, d0, d1, rho = controls(x, th)
        gam = gc * (r - rho)
        k = gs * gc / rho if rho > 0.0 else 0.0
        a = rho1 * (v - v_d)
        b = rho2 * w
        # position: u_p = gs (gam I + w R) - (gs gc / rho) d d^T, R = ((0, 1), (-1, 0))
        chain(fx, lx, 0, gs * gam - k * d0 * d0, -gs * w_f - k * d1 * d0, c, s, a, b)
        chain(fx, lx, 1, gs * w_f - k * d0 * d1, gs * gam - k * d1 * d1, c, s, a, b)
        # heading: (dv, dw)/dx3 = (-s u0 + c u1, -v), the image of (u1, -u0)
        chain(fx, lx, 2, u1, -u0, c, s, a, b)
        fx[0, 2] += -v * s
        fx[1, 2] += v * c
        if rho > 0.0:
            q = rho_r * (rho - r_d) / rho
            lx[0] += q * d0
            lx[1] += q * d1
        # parameters: u_theta = (gam d + w R d, gs (r - rho) d, gs R d, gs gc d)
        chain(fp, lp, 0, gam * d0 + w_f * d1, gam * d1 - w_f * d0, c, s, a, b)
        chain(fp, lp, 1, gs * (r - rho) * d0, gs * (r - rho) * d1, c, s, a, b)
        chain(fp, lp, 2, gs * d1, -gs * d0, c, s, a, b)
        chain(fp, lp, 3, gs * gc * d0, gs * gc * d1, c, s, a, b)

    return CompiledModel(rhs, jac, empty_env=np.zeros((0, 2)), name="orbit field follower", in_place=True)


def orbit_problem(n_switches: int = 2, compiled: bool | None = None, **overrides) -> Scenario:
    """Build the orbit scenario.

    Parameters
    ----------
    n_switches : int, default 2
        ``N``, the number of switch times in the horizon.
    compiled : bool or None, default None
        Give the problem its :func:`orbit_model` (numba) for the compiled
        kernels: ``True``, ``False`` (plain path only), or ``None``: when
        numba is installed. Both paths give the same numbers.
    **overrides
        Any key of :data:`ORBIT_DEFAULTS` (e.g. ``rho_r=0.0`` for the paper's cost).

    Returns
    -------
    Scenario
        The problem, initial state and plan, and the closed-loop settings.
    """
    unknown = set(overrides) - set(ORBIT_DEFAULTS)
    if unknown:
        raise InvalidArgumentError(f"unknown orbit setting(s): {sorted(unknown)}")
    n_switches = non_negative_int(n_switches, "n_switches", InvalidArgumentError)
    p = settings("orbit", ORBIT_DEFAULTS, overrides)
    c = np.asarray(p["center"], dtype=float)
    r_d, v_d = float(p["r_d"]), float(p["v_d"])
    rho1, rho2, rho3, rho_r = (float(p[k]) for k in ("rho1", "rho2", "rho3", "rho_r"))
    law = vector_field_law(orbit_field(c))
    behavior = unicycle_behavior(law, name="orbit field follower")

    def running(x, theta, env):
        v, w = law.control(x, theta)
        e = np.hypot(x[0] - c[0], x[1] - c[1]) - r_d
        return 0.5 * rho1 * (v - v_d) ** 2 + 0.5 * rho2 * w**2 + 0.5 * rho_r * e**2

    def running_grad_x(x, theta, env):
        u, ux, _ = law.jacobians(x, theta)
        g = rho1 * (u[0] - v_d) * ux[0] + rho2 * u[1] * ux[1]
        d = x[:2] - c
        rho = np.hypot(d[0], d[1])
        if rho > 0.0:
            g[:2] += rho_r * (rho - r_d) * d / rho
        return g

    def running_grad_params(x, theta, env):
        u, _, ut = law.jacobians(x, theta)
        return rho1 * (u[0] - v_d) * ut[0] + rho2 * u[1] * ut[1]

    def terminal(x, env):
        return 0.5 * rho3 * (np.hypot(x[0] - c[0], x[1] - c[1]) - r_d) ** 2

    def terminal_grad(x, env):
        d = x[:2] - c
        rho = np.hypot(d[0], d[1])
        g = np.zeros(x.shape[0])
        if rho > 0.0:
            g[:2] = rho3 * (rho - r_d) * d / rho
        return g

    problem = SwitchedProblem(
        [behavior] * (n_switches + 1),
        RunningCost(running, running_grad_x, running_grad_params),
        TerminalCost(terminal, terminal_grad),
        horizon=p["horizon"],
        params_lower=np.asarray(p["theta_lower"], dtype=float),
        params_upper=np.asarray(p["theta_upper"], dtype=float),
        steps_per_interval=int(p["steps_per_interval"]),
        name=f"orbit (N={n_switches})",
        compiled=(
            orbit_model((float(c[0]), float(c[1])), r_d, v_d, rho1, rho2, rho_r) if use_compiled(compiled) else None
        ),
    )
    theta0 = [np.asarray(p["theta_init"], dtype=float) for _ in range(n_switches + 1)]
    v_star = rho1 / (rho1 + rho2 / r_d**2)
    return Scenario(
        name="orbit",
        problem=problem,
        x0=np.asarray(p["x0"], dtype=float),
        theta0=theta0,
        dt=float(p["dt"]),
        duration=float(p["duration"]),
        sense=lambda x: None,
        controls=law.control,
        params={**p, "v_star": v_star},
    )

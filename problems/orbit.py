r"""The orbit problem: follow an adapted limit-cycle field onto a circle (paper Section III).

Behavior: the unicycle following the field of eq. (25),
:math:`\theta = (g_s, g_c, \omega, r)`; costs

.. math::

    L = \tfrac{\rho_1}{2}(v - v_d)^2 + \tfrac{\rho_2}{2}\omega^2
        + \tfrac{\rho_r}{2}(|p - c| - r_d)^2, \qquad
    \Psi = \tfrac{\rho_3}{2}(|p(t_0 + \Delta) - c| - r_d)^2 .

With :math:`\rho_r = 0` this is the paper's cost exactly.
"""

from __future__ import annotations

import numpy as np

from sqpbmpc import RunningCost, SwitchedProblem, TerminalCost
from sqpbmpc.behaviors import orbit_field, unicycle_behavior, vector_field_law

from .common import Scenario

__all__ = ["orbit_problem", "ORBIT_DEFAULTS"]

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


def orbit_problem(n_switches: int = 2, **overrides) -> Scenario:
    """Build the orbit scenario.

    Parameters
    ----------
    n_switches : int, default 2
        ``N``, the number of switch times in the horizon.
    **overrides
        Any key of :data:`ORBIT_DEFAULTS` (e.g. ``rho_r=0.0`` for the paper's cost).

    Returns
    -------
    Scenario
        The problem, initial state and plan, and the closed-loop settings.
    """
    unknown = set(overrides) - set(ORBIT_DEFAULTS)
    if unknown:
        from sqpbmpc import InvalidArgumentError

        raise InvalidArgumentError(f"unknown orbit setting(s): {sorted(unknown)}")
    if isinstance(n_switches, bool) or not isinstance(n_switches, (int, np.integer)) or n_switches < 0:
        from sqpbmpc import InvalidArgumentError

        raise InvalidArgumentError(f"n_switches must be a non-negative integer, got {n_switches!r}")
    p = {**ORBIT_DEFAULTS, **overrides}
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

"""Helpers shared by the tests: finite differences and random feasible plans."""

from __future__ import annotations

import numpy as np

from sqpbmpc import SimulationError, SwitchedProblem


def central_fd(fun, z, h=1e-6, lower=None, upper=None):
    """Finite-difference gradient of ``fun`` at ``z``.

    Central differences where ``z +- h`` stays inside ``[lower, upper]``, else
    the second-order one-sided formula ``(-3 f(z) + 4 f(z + h) - f(z + 2h)) / 2h``
    pointing into the feasible set.
    """
    g = np.zeros_like(z)
    f0 = None
    for j in range(z.size):
        lo = -np.inf if lower is None else lower[j]
        hi = np.inf if upper is None else upper[j]
        e = np.zeros_like(z)
        e[j] = h
        if z[j] - h >= lo and z[j] + h <= hi:
            g[j] = (fun(z + e) - fun(z - e)) / (2 * h)
        else:
            sgn = 1.0 if z[j] + 2 * h <= hi else -1.0
            if f0 is None:
                f0 = fun(z)
            g[j] = sgn * (-3 * f0 + 4 * fun(z + sgn * e) - fun(z + 2 * sgn * e)) / (2 * h)
    return g


def random_plan(scenario, rng, t0=0.0, special=None, env=None):
    """A random feasible (theta, tau) for a scenario whose simulation stays finite.

    ``special`` may be ``"zero"`` (two equal switch times), ``"start"`` (tau_1 = t0)
    or ``"end"`` (tau_N = t0 + horizon). Strong fields inside the bounds can make
    the coarse grid blow up or sit at the edge of RK4's stability region (see
    the spec), where the computed cost is not a smooth function of the plan.
    Draws that the grid does not resolve (cost off by more than 5% from the
    cost on a grid twice as fine) are rejected and redrawn.
    """
    for _ in range(100):
        theta, tau = _draw_plan(scenario, rng, t0, special)
        try:
            J = scenario.problem.cost(scenario.x0, t0, theta, tau, env)
            J2 = _refined(scenario.problem).cost(scenario.x0, t0, theta, tau, env)
        except SimulationError:
            continue
        if abs(J - J2) <= 0.05 * abs(J2):
            return theta, tau
    raise AssertionError("no finite random plan found in 100 draws")


def _draw_plan(scenario, rng, t0, special):
    P = scenario.problem
    lb = np.where(np.isfinite(P.params_lower), P.params_lower, -2.0)
    ub = np.where(np.isfinite(P.params_upper), P.params_upper, 2.0)
    th = rng.uniform(lb, ub)
    theta = P.layout.unpack_theta(th)
    N = P.n_switches
    tau = t0 + np.sort(rng.uniform(0.0, P.horizon, N))
    if N and special == "zero" and N >= 2:
        tau[1] = tau[0]
    elif N and special == "start":
        tau[0] = t0
    elif N and special == "end":
        tau[-1] = t0 + P.horizon
    return theta, tau


def _refined(problem):
    return SwitchedProblem(problem.behaviors, list(problem.running_costs), problem.terminal_cost,
                           problem.horizon, steps_per_interval=2 * problem.steps_per_interval)

r"""The orbit problem: follow an adapted limit-cycle field onto a circle (paper Section III).

Behavior: the unicycle following the field of eq. (25),
:math:`\theta = (g_s, g_c, \omega, r)`. With :math:`\tilde x = p - c`,
:math:`\varrho = |\tilde x|`, :math:`\gamma = g_c (r - \varrho)` and the
heading :math:`h = (\cos x_3, \sin x_3)`:

.. math::

    u = g_s (\gamma \tilde x + \omega R \tilde x), \quad R = \begin{pmatrix} 0 & 1 \\ -1 & 0 \end{pmatrix},
    \quad v = u \cdot h, \quad \omega_u = h_1 u_2 - h_2 u_1, \quad
    f = (v h_1, v h_2, \omega_u);

costs

.. math::

    L = \tfrac{\rho_1}{2}(v - v_d)^2 + \tfrac{\rho_2}{2}\omega_u^2
        + \tfrac{\rho_r}{2}(\varrho - r_d)^2, \qquad
    \Psi = \tfrac{\rho_3}{2}(|p(t_0 + \Delta) - c| - r_d)^2 .

With :math:`\rho_r = 0` this is the paper's cost exactly.

The model is written once, as the SymPy expressions of :func:`orbit_expressions`;
:mod:`sqpbmpc.symbolic` derives their exact Jacobians and generates from them
the plain NumPy functions, the compiled kernels (``problem.compiled``) and,
for the CasADi baseline, the CasADi expressions
(:mod:`sqpbmpc.experiments.casadi_baseline`). The distance
:math:`\varrho` is written as ``Piecewise((sqrt(q), q > 0), (0, True))`` with
:math:`q = |\tilde x|^2`, so that at the centre, where :math:`|\tilde x|`
has no derivative, its derivative is taken as zero (a subgradient) rather
than :math:`0/0`.
"""

from __future__ import annotations

import functools

import numpy as np
import sympy as sp

from sqpbmpc import InvalidArgumentError, SwitchedProblem, symbolic
from sqpbmpc._validation import non_negative_int
from sqpbmpc.jit import use_compiled

from .common import Scenario, settings

__all__ = ["orbit_problem", "orbit_expressions", "orbit_parts", "ORBIT_DEFAULTS", "STATE", "PARAMS"]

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

#: The state symbols: position :math:`(x_1, x_2)` and heading :math:`x_3`.
STATE = sp.symbols("x1 x2 x3", real=True)
#: The behavior's parameter symbols :math:`(g_s, g_c, \omega, r)`.
PARAMS = sp.symbols("g_s g_c omega r", real=True)


def orbit_expressions(center=(0.0, 0.0), r_d=2.0, v_d=1.0, rho1=1.0, rho2=0.5, rho3=10.0,
                      rho_r=1.0) -> dict[str, sp.Expr | tuple]:
    r"""The orbit model's SymPy expressions in :data:`STATE` and :data:`PARAMS` (the module formulas).

    Returns
    -------
    dict
        ``"controls"``: the unicycle input :math:`(v, \omega_u)`; ``"dynamics"``:
        :math:`f`; ``"running"``: :math:`L`; ``"terminal"``: :math:`\Psi`;
        ``"offset"``: the signed distance from the orbit, :math:`\varrho - r_d`
        (the goal region of :mod:`sqpbmpc.experiments.variants` bounds it).
    """
    x1, x2, x3 = STATE
    gs, gc, om, r = PARAMS
    d0, d1 = x1 - float(center[0]), x2 - float(center[1])
    q = d0**2 + d1**2
    rho = sp.Piecewise((sp.sqrt(q), q > 0), (0, True))
    gam = gc * (r - rho)
    u0 = gs * (gam * d0 + om * d1)
    u1 = gs * (-om * d0 + gam * d1)
    c, s = sp.cos(x3), sp.sin(x3)
    v = u0 * c + u1 * s
    w = c * u1 - s * u0
    e = rho - float(r_d)
    return {
        "controls": (v, w),
        "dynamics": (v * c, v * s, w),
        "running": float(rho1) / 2 * (v - float(v_d)) ** 2 + float(rho2) / 2 * w**2 + float(rho_r) / 2 * e**2,
        "terminal": float(rho3) / 2 * e**2,
        "offset": e,
    }


@functools.lru_cache(maxsize=None)
def orbit_parts(center=(0.0, 0.0), r_d=2.0, v_d=1.0, rho1=1.0, rho2=0.5, rho3=10.0, rho_r=1.0) -> tuple:
    """The symbolic behavior, running and terminal cost and the controls function (memoized by the numbers).

    Returns
    -------
    behavior : SymbolicBehavior
    running : SymbolicRunningCost
    terminal : SymbolicTerminalCost
    controls : callable
        ``controls(x, theta) -> ndarray (2,)``, the input :math:`(v, \\omega_u)`
        the behavior applies (for logs and plots), generated from the same
        expressions.
    """
    ex = orbit_expressions(center, r_d, v_d, rho1, rho2, rho3, rho_r)
    behavior = symbolic.behavior(STATE, PARAMS, ex["dynamics"], name="orbit field follower")
    running = symbolic.running_cost(STATE, PARAMS, ex["running"])
    terminal = symbolic.terminal_cost(STATE, ex["terminal"])
    control_fun = sp.lambdify((STATE, PARAMS), ex["controls"], modules="numpy")

    def controls(x, theta) -> np.ndarray:
        return np.array(control_fun(np.asarray(x, dtype=float), np.asarray(theta, dtype=float)), dtype=float)

    return behavior, running, terminal, controls


def orbit_problem(n_switches: int = 2, compiled: bool | None = None, **overrides) -> Scenario:
    """Build the orbit scenario.

    Parameters
    ----------
    n_switches : int, default 2
        ``N``, the number of switch times in the horizon.
    compiled : bool or None, default None
        Run the generated numba kernels (``True``), the generated NumPy
        functions only (``False``), or ``None``: the kernels when numba is
        installed. Both paths give the same numbers to rounding.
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
    c = tuple(float(v) for v in p["center"])
    r_d = float(p["r_d"])
    rho1, rho2 = float(p["rho1"]), float(p["rho2"])
    behavior, running, terminal, controls = orbit_parts(
        c, r_d, float(p["v_d"]), rho1, rho2, float(p["rho3"]), float(p["rho_r"])
    )
    problem = SwitchedProblem(
        [behavior] * (n_switches + 1),
        running,
        terminal,
        horizon=p["horizon"],
        params_lower=np.asarray(p["theta_lower"], dtype=float),
        params_upper=np.asarray(p["theta_upper"], dtype=float),
        steps_per_interval=int(p["steps_per_interval"]),
        name=f"orbit (N={n_switches})",
        compiled=None if use_compiled(compiled) else False,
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
        controls=controls,
        params={**p, "v_star": v_star},
    )

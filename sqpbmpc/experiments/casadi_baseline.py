r"""A baseline outside this library: the same MPC step transcribed to CasADi and solved by IPOPT.

The reference problems (:mod:`sqpbmpc.problems.orbit`, :mod:`sqpbmpc.problems.navigation`) are
written again as CasADi expressions (:func:`casadi_model`), from the numbers
their scenario was built with, and each MPC step is the same
single-shooting NLP as the SQP's:

.. math::

    \min_{z = (\theta, s)} J(z) \quad\text{s.t.}\quad
    \theta_{lb} \le \theta \le \theta_{ub},\quad
    s_{\min} \le s_i \le \Delta,\quad s_i - s_{i+1} \le 0,

with :math:`J` integrated as :mod:`sqpbmpc.simulate` does: interval
:math:`i` of duration :math:`h_i = s_{i+1} - s_i` (``s_0 = 0``,
``s_{N+1} = Delta``) in ``K`` steps of size :math:`h_i / K` of the library's
own RK4 step (:func:`sqpbmpc.simulate.rk4_step`, pure arithmetic, so it runs
on CasADi symbols) on the augmented state :math:`(x, q)`,
:math:`\dot q = L_i`. CasADi differentiates the unrolled integrator (exact
gradient and Hessian of the same discrete cost), and IPOPT solves the NLP
from the same warm start the other methods get
(:meth:`~sqpbmpc.MPCController.shifted_plan`), primal only.

The NLP is built once per problem, first interval and options
(:class:`CasadiStepSolver`) and reused at every step with the state and the
sensor scan as parameters; the navigation scan enters as ``n_rays`` points
with a 0/1 mask, so that the NLP keeps its size whatever the number of hits.
Building takes a second or so.

:class:`CasadiIpopt` is the optimizer of an :class:`~sqpbmpc.MPCController`
(``MPCController(problem, dt, optimizer=CasadiIpopt(scenario))``), for closed
loops, comparisons and benchmarks; :func:`solve_mpc_step` solves one step on
its own. Needs the ``casadi`` extra (``pip install 'sqpbmpc[casadi]'``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from ..exceptions import InvalidArgumentError, SQPBMPCError
from ..options import SQPOptions
from ..result import SQPResult, SQPStatus
from ..simulate import rk4_step
from .outer import OuterMethod, StepProblem

__all__ = ["casadi_available", "CasadiModel", "casadi_model", "CasadiStepSolver", "CasadiSolution",
           "CasadiIpopt", "solve_mpc_step"]


def casadi_available() -> bool:
    """Whether CasADi can be imported."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def _casadi():
    try:
        import casadi
    except ImportError as exc:
        raise SQPBMPCError("the CasADi baseline needs casadi: pip install 'sqpbmpc[casadi]'") from exc
    return casadi


@dataclass(frozen=True)
class CasadiModel:
    """A reference problem's behavior and costs as CasADi expressions.

    Attributes
    ----------
    n_state : int
        State dimension.
    n_env : int
        Length of the parameter vector that carries the environment data.
    rhs : callable
        ``rhs(x, theta, envp) -> (f, L)``: closed-loop dynamics and running cost (CasADi SX).
    terminal : callable
        ``terminal(x, envp) -> Psi``.
    encode_env : callable
        ``encode_env(env) -> ndarray (n_env,)``: the numeric parameter for the environment data
        the problem's own costs receive.
    """

    n_state: int
    n_env: int
    rhs: Callable
    terminal: Callable
    encode_env: Callable[[Any], np.ndarray]


def casadi_model(scenario) -> CasadiModel:
    r"""The CasADi form of a reference scenario (``orbit`` or ``navigation``), from its numbers.

    Orbit (spec, section 1): with :math:`\tilde x = p - c`,
    :math:`\gamma = g_c (r - |\tilde x|)`,
    :math:`u = g_s (\gamma \tilde x_1 + \omega \tilde x_2, -\omega \tilde x_1 + \gamma \tilde x_2)`,
    :math:`v = u \cdot h`, :math:`w = h_1 u_2 - h_2 u_1`. Navigation (section 2):
    :math:`\theta = (v, \omega)`, the scan points weighted by their mask.

    Raises
    ------
    InvalidArgumentError
        For a scenario that is neither.
    """
    ca = _casadi()
    p = scenario.params
    if scenario.name == "orbit":
        cx, cy = (float(v) for v in p["center"])
        r_d, v_d = float(p["r_d"]), float(p["v_d"])
        rho1, rho2, rho3, rho_r = (float(p[k]) for k in ("rho1", "rho2", "rho3", "rho_r"))

        def rhs(x, th, envp):
            gs, gc, w_f, r = th[0], th[1], th[2], th[3]
            d0, d1 = x[0] - cx, x[1] - cy
            rho = ca.sqrt(d0 * d0 + d1 * d1)
            gam = gc * (r - rho)
            u0 = gs * (gam * d0 + w_f * d1)
            u1 = gs * (-w_f * d0 + gam * d1)
            c, s = ca.cos(x[2]), ca.sin(x[2])
            v = u0 * c + u1 * s
            w = c * u1 - s * u0
            L = 0.5 * rho1 * (v - v_d) ** 2 + 0.5 * rho2 * w ** 2 + 0.5 * rho_r * (rho - r_d) ** 2
            return ca.vertcat(v * c, v * s, w), L

        def terminal(x, envp):
            return 0.5 * rho3 * (ca.sqrt((x[0] - cx) ** 2 + (x[1] - cy) ** 2) - r_d) ** 2

        return CasadiModel(3, 0, rhs, terminal, lambda env: np.zeros(0))
    if scenario.name == "navigation":
        v_d = float(p["v_d"])
        rho1, rho2, rho3, rho4, rho5 = (float(p[f"rho{k}"]) for k in range(1, 6))
        gx, gy = (float(v) for v in p["goal"])
        m = int(p["n_rays"])

        def rhs(x, th, envp):
            v, w = th[0], th[1]
            bumps = 0
            for k in range(m):
                d0 = x[0] - envp[2 * k]
                d1 = x[1] - envp[2 * k + 1]
                bumps += envp[2 * m + k] * ca.exp(-rho4 * (d0 * d0 + d1 * d1))
            L = 0.5 * rho1 * (v - v_d) ** 2 + 0.5 * rho2 * w ** 2 + rho3 * bumps
            return ca.vertcat(v * ca.cos(x[2]), v * ca.sin(x[2]), w), L

        def terminal(x, envp):
            return 0.5 * rho5 * ((x[0] - gx) ** 2 + (x[1] - gy) ** 2)

        def encode(env):
            pts = np.zeros((0, 2)) if env is None else np.asarray(env, dtype=float).reshape(-1, 2)
            if pts.shape[0] > m:
                raise InvalidArgumentError(f"the scan has {pts.shape[0]} points; the NLP holds {m}")
            out = np.zeros(3 * m)
            out[: 2 * pts.shape[0]] = pts.ravel()
            out[2 * m: 2 * m + pts.shape[0]] = 1.0
            return out

        return CasadiModel(3, 3 * m, rhs, terminal, encode)
    raise InvalidArgumentError(f"no CasADi model for the scenario {scenario.name!r}")


@dataclass(frozen=True)
class CasadiSolution:
    """What IPOPT returned for one step.

    Attributes
    ----------
    z : ndarray
        The returned point ``(theta, tau - t0)`` (before any projection).
    fun : float
        IPOPT's cost at ``z``.
    success : bool
        Whether IPOPT reported convergence (``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``).
    return_status : str
        IPOPT's status.
    iterations : int
        IPOPT iterations.
    nfev, njev : int
        IPOPT's cost and gradient evaluations.
    time : float
        Wall time of the solve (s).
    """

    z: np.ndarray
    fun: float
    success: bool
    return_status: str
    iterations: int
    nfev: int
    njev: int
    time: float


class CasadiStepSolver:
    """The NLP of one MPC step of a reference scenario, built once, solved by IPOPT at every step.

    Parameters
    ----------
    scenario : sqpbmpc.problems.Scenario
        The scenario (its problem fixes ``N``, ``K``, the horizon and the bounds).
    min_first_interval : float
        :math:`s_{\\min}`, the smallest first interval.
    options : SQPOptions, optional
        ``tol``, ``max_iter`` and ``max_time`` become IPOPT's ``tol``, ``max_iter`` and
        ``max_wall_time``.
    ipopt_options : mapping, optional
        Further IPOPT options (they override the defaults), e.g.
        ``{"hessian_approximation": "limited-memory"}``.
    """

    def __init__(self, scenario, min_first_interval: float = 0.0, options: SQPOptions | None = None,
                 ipopt_options: Mapping[str, Any] | None = None):
        ca = _casadi()
        options = SQPOptions() if options is None else options
        P = scenario.problem
        self.problem = P
        self.model = casadi_model(scenario)
        lay = P.layout
        nt, N, n, H = lay.n_theta, P.n_switches, lay.size, P.horizon
        self.min_first_interval = float(min_first_interval) if N else 0.0
        self.max_iter = int(options.max_iter)
        z = ca.SX.sym("z", n)
        x0 = ca.SX.sym("x0", self.model.n_state)
        envp = ca.SX.sym("env", self.model.n_env)
        J = self._cost_expr(ca, z, x0, envp)
        g = z[nt:n - 1] - z[nt + 1:n] if N > 1 else ca.SX(0, 1)
        par = ca.vertcat(x0, envp)
        self._cost = ca.Function("J", [z, par], [J])
        ipopt = {"print_level": 0, "sb": "yes", "tol": float(options.tol), "max_iter": int(options.max_iter)}
        if math.isfinite(options.max_time):
            ipopt["max_wall_time"] = float(options.max_time)
        ipopt.update(dict(ipopt_options or {}))
        self.ipopt_options = dict(ipopt)
        tic = time.perf_counter()
        self._nlp = ca.nlpsol("step", "ipopt", {"x": z, "p": par, "f": J, "g": g},
                              {"ipopt": ipopt, "print_time": False, "error_on_fail": False})
        self.build_time = time.perf_counter() - tic
        self.lbx = np.concatenate((P.params_lower, np.full(N, self.min_first_interval)))
        self.ubx = np.concatenate((P.params_upper, np.full(N, H)))
        self.n_g = max(N - 1, 0)

    def _cost_expr(self, ca, z, x0, envp):
        """The discrete cost of :mod:`sqpbmpc.simulate`, unrolled: the library's RK4 step on ``(x, q)``."""
        P = self.problem
        lay = P.layout
        off = lay.offsets
        nt, N, H, K = lay.n_theta, P.n_switches, P.horizon, P.steps_per_interval
        n = self.model.n_state
        edges = [0] + [z[nt + i] for i in range(N)] + [H]
        y = ca.vertcat(x0, 0)
        for i in range(N + 1):
            th = z[int(off[i]):int(off[i + 1])]
            h = (edges[i + 1] - edges[i]) / K

            def f(y, th=th):
                dx, L = self.model.rhs(y[:n], th, envp)
                return ca.vertcat(dx, L)

            for _ in range(K):
                y = rk4_step(f, y, h)
        return y[n] + self.model.terminal(y[:n], envp)

    def _par(self, x0, env) -> np.ndarray:
        return np.concatenate((np.asarray(x0, dtype=float), self.model.encode_env(env)))

    def cost(self, x0, z, env: Any = None) -> float:
        """The transcribed cost at ``z = (theta, tau - t0)`` (to check it against the problem's)."""
        return float(self._cost(np.asarray(z, dtype=float), self._par(x0, env)))

    def solve(self, x0, z0, env: Any = None) -> CasadiSolution:
        """Solve one step from the initial point ``z0 = (theta, tau - t0)``."""
        tic = time.perf_counter()
        sol = self._nlp(x0=np.asarray(z0, dtype=float), p=self._par(x0, env), lbx=self.lbx, ubx=self.ubx,
                        lbg=-np.inf * np.ones(self.n_g), ubg=np.zeros(self.n_g))
        elapsed = time.perf_counter() - tic
        st = self._nlp.stats()
        status = str(st.get("return_status", "unknown"))
        return CasadiSolution(
            z=np.asarray(sol["x"], dtype=float).reshape(-1), fun=float(sol["f"]),
            success=bool(st.get("success", False)) or status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"),
            return_status=status, iterations=int(st.get("iter_count", 0)),
            nfev=int(st.get("n_call_nlp_f", 0)), njev=int(st.get("n_call_nlp_grad_f", 0)), time=elapsed)


class CasadiIpopt(OuterMethod):
    """IPOPT on the CasADi transcription of a reference scenario, as an optimizer of the controller.

    Parameters
    ----------
    scenario : sqpbmpc.problems.Scenario
        The reference scenario whose problem the controller solves.
    options : SQPOptions, optional
        Tolerance and budgets of IPOPT (see :class:`CasadiStepSolver`); by
        default those the controller passes at the first call.
    ipopt_options : mapping, optional
        Further IPOPT options.

    Notes
    -----
    Every step warm-starts IPOPT from the controller's shifted plan, projects
    IPOPT's point onto the feasible set (its violation before the projection
    is reported as ``max_qp_violation``), and evaluates the projected plan
    with the problem's own simulation and adjoint (one evaluation, part of
    the step), so that ``fun`` and ``kkt_residual`` are measured as for every
    other method. ``nfev`` and ``njev`` count IPOPT's evaluations plus that
    one. The NLP is built at the first call (with that call's options unless
    ``options`` is given) and kept per first-interval length and options:
    IPOPT's options are fixed when it is built.

    Examples
    --------
    >>> import sqpbmpc
    >>> from sqpbmpc.problems import orbit_problem
    >>> sc = orbit_problem(2)
    >>> ctl = sqpbmpc.MPCController(sc.problem, sc.dt, optimizer=CasadiIpopt(sc), warm_hessian=False)
    >>> ctl.step(sc.x0, 0.0).result.message.startswith("casadi-ipopt")  # doctest: +SKIP
    True
    """

    method = "casadi-ipopt"

    def __init__(self, scenario, options: SQPOptions | None = None,
                 ipopt_options: Mapping[str, Any] | None = None):
        if scenario.problem.constraint_list:
            raise InvalidArgumentError("the CasADi transcription holds the bounds and the order of the switch "
                                       "times only, not the problem's further constraints")
        self.scenario = scenario
        self.options = options
        self.ipopt_options = dict(ipopt_options or {})
        self._solvers: dict[tuple, CasadiStepSolver] = {}

    def __repr__(self) -> str:
        return f"CasadiIpopt({self.scenario.name!r})"

    def solver(self, min_first_interval: float, options: SQPOptions | None = None) -> CasadiStepSolver:
        """The NLP of a step with this first-interval minimum (built at the first request)."""
        opt = self.options or options or SQPOptions.for_mpc()
        key = (float(min_first_interval), opt.tol, opt.max_iter, opt.max_time)
        solver = self._solvers.get(key)
        if solver is None:
            solver = self._solvers[key] = CasadiStepSolver(self.scenario, min_first_interval, opt,
                                                           self.ipopt_options)
        return solver

    def solve(self, step: StepProblem, theta0, tau0) -> SQPResult:
        """Solve one step's NLP with IPOPT from the warm start and return the projected, re-evaluated plan."""
        nlp = self.solver(step.min_first_interval, step.options)
        obj = step.objective
        z0 = step.start(theta0, tau0)
        sol = nlp.solve(step.x, z0, step.env)
        obj.nfev += sol.nfev
        obj.njev += sol.njev
        if not np.all(np.isfinite(sol.z)):
            return self.result(step, z0, None, SQPStatus.SIMULATION_FAILED, sol.iterations,
                               f"IPOPT: {sol.return_status}")
        if sol.iterations >= nlp.max_iter:
            status = SQPStatus.MAX_ITER
        elif "Time" in sol.return_status:
            status = SQPStatus.MAX_TIME
        else:
            status = SQPStatus.NO_DESCENT
        return self.finish(step, sol.z, status, sol.iterations, f"IPOPT: {sol.return_status}",
                           own_success=sol.success)


def solve_mpc_step(scenario, x0, t0: float, theta0, tau0, env: Any = None, options: SQPOptions | None = None,
                   min_first_interval: float | None = None,
                   ipopt_options: Mapping[str, Any] | None = None) -> SQPResult:
    """Solve one MPC step of a reference scenario with IPOPT (building the NLP for this call).

    Parameters
    ----------
    scenario : sqpbmpc.problems.Scenario
        The reference scenario.
    x0, t0 : array_like, float
        State and start of the horizon.
    theta0, tau0 : sequence, array_like
        The initial plan (absolute switch times).
    env : object, optional
        Sensor data (the navigation scan).
    options : SQPOptions, optional
        Tolerance and budgets (default :meth:`SQPOptions.for_mpc <sqpbmpc.SQPOptions.for_mpc>`).
    min_first_interval : float or None
        ``None``: the scenario's control period.
    ipopt_options : mapping, optional
        Further IPOPT options.

    Returns
    -------
    SQPResult
        The projected plan, evaluated with the problem's own simulation and adjoint.
    """
    P = scenario.problem
    first = scenario.dt if min_first_interval is None else float(min_first_interval)
    options = SQPOptions.for_mpc() if options is None else options
    x = P.validate_state(x0)
    return CasadiIpopt(scenario, ipopt_options=ipopt_options)(
        P, x, float(t0), list(theta0), np.asarray(tau0, dtype=float), env, options=options,
        min_first_interval=first if P.n_switches else 0.0)

r"""A baseline outside this library: the same MPC step transcribed to CasADi and solved by IPOPT.

The problem's model is not written again: :func:`casadi_model` translates the
SymPy expressions of its :mod:`sqpbmpc.symbolic` parts (those of the
reference problems, :func:`sqpbmpc.problems.orbit.orbit_expressions` and
:func:`sqpbmpc.problems.navigation.navigation_expressions`) node by node into
CasADi expressions, and each MPC step is the same single-shooting NLP as the
SQP's:

.. math::

    \min_{z = (\theta, s)} J(z) \quad\text{s.t.}\quad
    \theta_{lb} \le \theta \le \theta_{ub},\quad
    \delta_0 \le s_i \le \Delta - \delta_N,\quad s_i - s_{i+1} \le -\delta_i,\quad
    \theta_{i,k} = \theta_{j,k}\ \text{(shared)},\quad r_l \le A z \le r_u,\quad
    h(z) \le 0,

with the problem's own constraints (:mod:`sqpbmpc.constraints`, through
:meth:`~sqpbmpc.SwitchedProblem.feasible_set` and its
:class:`~sqpbmpc.constraints.ConstraintSet`): the bounds with pinned
parameters, the minimum interval lengths :math:`\delta_i` (the
first-interval minimum :math:`s_{\min}` and the dwell times), the shared
parameters, the general rows (rate limits, user rows), and the nonlinear
constraints :math:`h`, each terminal constraint's components and each path
constraint's KS aggregate over the grid nodes, translated from their SymPy
expressions as the model is (:func:`casadi_model`); IPOPT's
``constr_viol_tol`` is then the SQP's ``constraint_tol``. Without further
constraints only the bounds :math:`s_{\min} \le s_i \le \Delta` and the order
remain. The cost :math:`J` is
integrated as :mod:`sqpbmpc.simulate` does: interval
:math:`i` of duration :math:`h_i = s_{i+1} - s_i` (``s_0 = 0``,
``s_{N+1} = Delta``) in ``K`` steps of size :math:`h_i / K` of the library's
own RK4 step (:func:`sqpbmpc.simulate.rk4_step`, pure arithmetic, so it runs
on CasADi symbols; the stage times are :math:`t_0 + s_i + (k + c_j) h_i / K`)
on the augmented state :math:`(x, q)`, :math:`\dot q = L_i`. CasADi
differentiates the unrolled integrator (exact gradient and Hessian of the
same discrete cost), and IPOPT solves the NLP from the same warm start the
other methods get (:meth:`~sqpbmpc.MPCController.shifted_plan`), primal only.

The NLP is built once per problem, first interval and options
(:class:`CasadiStepSolver`) and reused at every step with the state, the
start time and the environment as parameters; the navigation scan enters as
``n_rays`` points with a 0/1 mask, and the rows a path constraint prepares
from it (the scan's segments, for the hard clearance) as the most slots it
can need, with their own mask, so that the NLP keeps its size whatever the
number of hits.
Building takes one to a few seconds (most with a hard clearance beside the
obstacle cost).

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


_CA_FUNCTIONS = {"exp": "exp", "log": "log", "sin": "sin", "cos": "cos", "tan": "tan", "asin": "asin",
                 "acos": "acos", "atan": "atan", "sinh": "sinh", "cosh": "cosh", "tanh": "tanh", "asinh": "asinh",
                 "acosh": "acosh", "atanh": "atanh", "Abs": "fabs", "sign": "sign", "atan2": "atan2"}


class _SympyToCasadi:
    r"""SymPy expressions of :mod:`sqpbmpc.symbolic` as CasADi ``SX`` expressions, node by node.

    ``values`` maps SymPy symbols to CasADi expressions; an
    :class:`~sqpbmpc.symbolic.EnvSum` becomes :math:`\sum_k \mu_k g(O_{k,:})`
    over the ``rows`` (CasADi expressions of the environment's rows) weighted
    by their 0/1 ``mask``. Subexpressions are translated once (memoized), so
    the CasADi graph shares them as the SymPy tree does.
    """

    def __init__(self, ca, values: dict, rows=(), mask=()):
        self.ca, self.values, self.rows, self.mask = ca, values, rows, mask
        self._memo: dict = {}

    def __call__(self, expr):
        import sympy as sp

        from ..symbolic import EnvSum

        hit = self._memo.get(expr)
        if hit is not None:
            return hit
        ca = self.ca
        if expr in self.values:
            out = self.values[expr]
        elif isinstance(expr, EnvSum):
            out = 0
            for row, mu in zip(self.rows, self.mask):
                inner = _SympyToCasadi(ca, {**self.values, **dict(zip(expr.row_symbols, row))})
                out = out + mu * inner(expr.inner)
        elif expr.is_Number or expr in (sp.pi, sp.E):
            out = float(expr)
        elif expr is sp.true or expr is sp.false:
            out = 1.0 if expr is sp.true else 0.0
        elif isinstance(expr, sp.Add):
            out = self._fold(expr.args, lambda a, b: a + b)
        elif isinstance(expr, sp.Mul):
            out = self._fold(expr.args, lambda a, b: a * b)
        elif isinstance(expr, sp.Pow):
            base, ex = expr.args
            out = ca.sqrt(self(base)) if ex == sp.Rational(1, 2) else self(base) ** (
                int(ex) if ex.is_Integer else self(ex))
        elif isinstance(expr, (sp.Min, sp.Max)):
            out = self._fold(expr.args, ca.fmin if isinstance(expr, sp.Min) else ca.fmax)
        elif isinstance(expr, sp.Heaviside):
            a = self(expr.args[0])
            h0 = self(expr.args[1]) if len(expr.args) > 1 else 0.5
            out = ca.if_else(a > 0, 1.0, ca.if_else(a == 0, h0, 0.0))
        elif isinstance(expr, sp.Piecewise):
            out = float("nan")
            for e, c in reversed(expr.args):
                out = self(e) if c is sp.true else ca.if_else(self(c), self(e), out)
        elif isinstance(expr, sp.core.relational.Relational):
            ops = {"<": ca.lt, "<=": ca.le, ">": ca.gt, ">=": ca.ge, "==": ca.eq, "!=": ca.ne}
            out = ops[expr.rel_op](self(expr.lhs), self(expr.rhs))
        elif isinstance(expr, (sp.And, sp.Or)):
            out = self._fold(expr.args, ca.logic_and if isinstance(expr, sp.And) else ca.logic_or)
        elif isinstance(expr, sp.Not):
            out = ca.logic_not(self(expr.args[0]))
        elif isinstance(expr, sp.Function) and type(expr).__name__ in _CA_FUNCTIONS:
            out = getattr(ca, _CA_FUNCTIONS[type(expr).__name__])(*(self(a) for a in expr.args))
        else:
            raise InvalidArgumentError(f"no CasADi translation for {type(expr).__name__} ({expr})")
        self._memo[expr] = out
        return out

    def _fold(self, args, op):
        out = self(args[0])
        for a in args[1:]:
            out = op(out, self(a))
        return out


@dataclass(frozen=True)
class CasadiModel:
    """A symbolic problem's behaviors, costs and nonlinear constraints as CasADi expressions.

    Generated from the SymPy expressions of its :mod:`sqpbmpc.symbolic` parts.

    Attributes
    ----------
    n_state : int
        State dimension.
    n_env : int
        Length of the parameter vector that carries the environment data
        (the costs' rows and each path constraint's rows).
    rhs : callable
        ``rhs(i, x, theta, envp, t) -> (f, L)``: the dynamics and running cost
        of interval ``i`` (CasADi SX).
    terminal : callable
        ``terminal(x, envp, t) -> Psi``.
    constraints : callable
        ``constraints(nodes, envp) -> list of SX``: the values of the
        problem's nonlinear constraints, in the order of
        :func:`sqpbmpc.adjoint.nonlinear_constraints` (each terminal
        constraint's components, each path constraint's KS aggregate), from
        ``nodes``, the ``(x, theta)`` of every grid node after :math:`t_0`
        (the last is the end of the horizon).
    encode_env : callable
        ``encode_env(env) -> ndarray (n_env,)``: the numeric parameter for the environment data
        the problem's own costs and constraints receive.
    """

    n_state: int
    n_env: int
    rhs: Callable
    terminal: Callable
    constraints: Callable
    encode_env: Callable[[Any], np.ndarray]


#: The value standing in for an inactive term of a KS aggregate: its weight is exactly zero.
_INACTIVE = -1e30


def _ks(ca, terms, rho: float):
    r"""The KS aggregate :math:`c_{\max} + \frac1\rho \log \sum e^{\rho (c - c_{\max})}` of the active terms.

    ``terms`` are ``(c, active)`` pairs (``active`` a 0/1 expression); an
    inactive term becomes :data:`_INACTIVE` and adds exactly zero, so the
    aggregate is that of :func:`sqpbmpc.adjoint.nonlinear_constraints` over
    the active terms.
    """
    v = ca.vertcat(*(ca.if_else(a > 0.5, c, _INACTIVE) for c, a in terms))
    vmax = ca.mmax(v)
    return vmax + ca.log(ca.sum1(ca.exp(rho * (v - vmax)))) / rho


def casadi_model(scenario, max_env_rows: int | None = None) -> CasadiModel:
    r"""The CasADi form of a scenario whose problem is made of :mod:`sqpbmpc.symbolic` parts.

    Each behavior's dynamics, each running cost, the terminal cost and each
    nonlinear constraint are translated from the very SymPy expressions the
    library's kernels and functions are generated from (so each model and
    each constraint exists exactly once), with the absolute time
    :data:`sqpbmpc.symbolic.t` as the stage time. Terms summed over the
    environment's rows (:func:`sqpbmpc.symbolic.env_sum`) become a sum over
    ``max_env_rows`` rows with a 0/1 mask, so that the NLP keeps its size
    whatever the number of rows (the navigation scan's hits).

    A :class:`~sqpbmpc.symbolic.SymbolicTerminalConstraint` gives its
    components at the end of the horizon. A
    :class:`~sqpbmpc.symbolic.SymbolicPathConstraint` gives the KS aggregate
    (:mod:`sqpbmpc.constraints`) of :math:`c(x_k, \theta_{i(k)}, R_r)` over the
    grid nodes :math:`k` after :math:`t_0` and the rows :math:`R_r` that its
    own ``rows`` function prepares from the environment
    (:meth:`~sqpbmpc.symbolic.SymbolicPathConstraint.rows`, e.g. the scan's
    segments), held in :meth:`~sqpbmpc.symbolic.SymbolicPathConstraint.max_rows`
    slots with a 0/1 mask, plus one term per node, the constraint's ``empty``
    value, active only when there are no rows: the same aggregate as the
    SQP's, term for term.

    Parameters
    ----------
    scenario : sqpbmpc.problems.Scenario
        The scenario (its problem's parts and nonlinear constraints must be symbolic).
    max_env_rows : int, optional
        The most rows the environment may have; default the scenario's
        ``n_rays`` setting when the costs or a path constraint read the environment.

    Raises
    ------
    InvalidArgumentError
        For a problem with a part or a nonlinear constraint that is not
        symbolic, or environment rows without a known maximum.
    """
    from .. import symbolic

    ca = _casadi()
    P = scenario.problem
    parts = list(P.behaviors) + list(P.running_costs) + [P.terminal_cost]
    kinds = (symbolic.SymbolicBehavior, symbolic.SymbolicRunningCost, symbolic.SymbolicTerminalCost)
    plain = sorted({type(q).__name__ for q in parts if not isinstance(q, kinds)})
    if plain:
        raise InvalidArgumentError(f"the CasADi baseline needs a problem of sqpbmpc.symbolic parts; "
                                   f"{P.name!r} has parts of type {', '.join(plain)}")
    nonlinear = P.constraints.nonlinear
    plain = [repr(c.name) for c in nonlinear
             if not isinstance(c, (symbolic.SymbolicTerminalConstraint, symbolic.SymbolicPathConstraint))]
    if plain:
        raise InvalidArgumentError("the CasADi baseline needs nonlinear constraints of sqpbmpc.symbolic "
                                   f"(terminal_constraint, path_constraint); {', '.join(plain)} not")
    paths = [c for c in nonlinear if isinstance(c, symbolic.SymbolicPathConstraint)]
    width = max([c.env_width for c in P.running_costs] + [P.terminal_cost.env_width])
    if (width or any(c.row for c in paths)) and max_env_rows is None:
        max_env_rows = scenario.params.get("n_rays")
        if max_env_rows is None:
            raise InvalidArgumentError("the costs or constraints read environment rows: give max_env_rows")
    m = int(max_env_rows or 0) if width else 0
    n = P.behaviors[0].n_state
    # The parameter vector: the costs' rows and mask, then per path constraint its rows, mask and empty flag.
    slots, size = [], (width + 1) * m
    for c in paths:
        cap, d = (c.max_rows(int(max_env_rows or 0)), len(c.row)) if c.row else (0, 0)
        slots.append((size, cap, d))
        size += (d + 1) * cap + 1

    def translator(state_syms, x, param_syms, th, envp, t):
        rows = [[envp[width * k + j] for j in range(width)] for k in range(m)]
        mask = [envp[width * m + k] for k in range(m)]
        values = {**dict(zip(state_syms, (x[j] for j in range(n)))),
                  **dict(zip(param_syms, (th[j] for j in range(len(param_syms))))), symbolic.t: t}
        return _SympyToCasadi(ca, values, rows, mask)

    def rhs(i, x, th, envp, t):
        b, c = P.behaviors[i], P.running_costs[i]
        tb = translator(b.state, x, b.params, th, envp, t)
        tc = translator(c.state, x, c.params, th, envp, t)
        return ca.vertcat(*(tb(e) for e in b.expressions)), tc(c.expression)

    def terminal(x, envp, t):
        T = P.terminal_cost
        return translator(T.state, x, (), (), envp, t)(T.expression)

    def node_function(c):
        """``c(x, theta, o)`` of a path constraint as a CasADi function (translated once, called per node and row)."""
        xs, ps, os = ca.SX.sym("x", n), ca.SX.sym("th", len(c.params)), ca.SX.sym("o", len(c.row))
        values = {**dict(zip(c.state, (xs[j] for j in range(n)))),
                  **dict(zip(c.params, (ps[j] for j in range(len(c.params))))),
                  **dict(zip(c.row, (os[j] for j in range(len(c.row)))))}
        return ca.Function("c", [xs, ps, os], [_SympyToCasadi(ca, values)(c.expression)])

    functions = [node_function(c) for c in paths]

    def constraints(nodes, envp):
        out, k = [], 0
        for c in nonlinear:
            if isinstance(c, symbolic.SymbolicTerminalConstraint):
                tr = translator(c.state, nodes[-1][0], (), (), envp, 0.0)
                out += [tr(e) for e in c.expressions]
                continue
            (first, cap, d), f = slots[k], functions[k]
            k += 1
            if not c.row:
                terms = [(f(x, th, ca.SX(0, 1)), 1.0) for x, th in nodes]
            else:
                R = [envp[first + d * r:first + d * (r + 1)] for r in range(cap)]
                terms = [(f(x, th, R[r]), envp[first + d * cap + r]) for x, th in nodes for r in range(cap)]
                terms += [(c.empty, envp[first + (d + 1) * cap])] * len(nodes)
            out.append(_ks(ca, terms, c.rho))
        return out

    def encode(env):
        out = np.zeros(size)
        if width:
            rows = np.zeros((0, width)) if env is None else np.asarray(env, dtype=float).reshape(-1, width)
            if rows.shape[0] > m:
                raise InvalidArgumentError(f"the environment has {rows.shape[0]} rows; the NLP holds {m}")
            out[: width * rows.shape[0]] = rows.ravel()
            out[width * m: width * m + rows.shape[0]] = 1.0
        for c, (first, cap, d) in zip(paths, slots):
            if not c.row:
                continue
            R = c.rows(env)
            if R.shape[0] > cap:
                raise InvalidArgumentError(f"path constraint {c.name!r}: the environment gives {R.shape[0]} "
                                           f"rows; the NLP holds {cap}")
            out[first: first + d * R.shape[0]] = R.ravel()
            out[first + d * cap: first + d * cap + R.shape[0]] = 1.0
            out[first + (d + 1) * cap] = float(R.shape[0] == 0)
        return out

    return CasadiModel(n, size, rhs, terminal, constraints, encode)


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
        ``tol``, the iteration budget (:meth:`~sqpbmpc.SQPOptions.iteration_budget`: ``max_iter``, or
        ``max_iter_nonlinear`` with nonlinear constraints) and ``max_time`` become IPOPT's ``tol``,
        ``max_iter`` and ``max_wall_time``.
    ipopt_options : mapping, optional
        Further IPOPT options (they override the defaults), e.g.
        ``{"hessian_approximation": "limited-memory"}``.
    max_env_rows : int, optional
        The most environment rows (see :func:`casadi_model`).
    """

    def __init__(self, scenario, min_first_interval: float = 0.0, options: SQPOptions | None = None,
                 ipopt_options: Mapping[str, Any] | None = None, max_env_rows: int | None = None):
        ca = _casadi()
        options = SQPOptions() if options is None else options
        P = scenario.problem
        self.problem = P
        self.model = casadi_model(scenario, max_env_rows)
        lay = P.layout
        nt, N, n, H = lay.n_theta, P.n_switches, lay.size, P.horizon
        self.min_first_interval = float(min_first_interval) if N else 0.0
        self.max_iter = int(options.iteration_budget(bool(P.constraints.nonlinear)))
        z = ca.SX.sym("z", n)
        x0 = ca.SX.sym("x0", self.model.n_state)
        t0 = ca.SX.sym("t0")
        envp = ca.SX.sym("env", self.model.n_env)
        J, nodes = self._rollout(ca, z, x0, t0, envp)
        fs = P.feasible_set(self.min_first_interval)
        cs = P.constraints
        rows, lo, hi = [], [], []
        for i in range(1, N):  # order and dwell times: s_i - s_{i+1} <= -delta_i
            rows.append(z[nt + i - 1] - z[nt + i])
            lo.append(-np.inf)
            hi.append(-fs.gaps[i])
        for grp in fs.groups:  # shared parameters
            for j in grp[1:]:
                rows.append(z[int(grp[0])] - z[int(j)])
                lo.append(0.0)
                hi.append(0.0)
        for a, rl, ru in zip(cs.A, cs.row_lower, cs.row_upper):  # the general rows
            rows.append(ca.dot(ca.DM(a), z))
            lo.append(rl)
            hi.append(ru)
        self.n_linear = len(rows)
        h = self.model.constraints(nodes, envp) if cs.nonlinear else []
        g = ca.vertcat(*rows, *h) if rows or h else ca.SX(0, 1)
        par = ca.vertcat(x0, t0, envp)
        self._cost = ca.Function("J", [z, par], [J])
        self._nonlinear = ca.Function("h", [z, par], [ca.vertcat(*h) if h else ca.SX(0, 1)])
        ipopt = {"print_level": 0, "sb": "yes", "tol": float(options.tol), "max_iter": self.max_iter}
        if math.isfinite(options.max_time):
            ipopt["max_wall_time"] = float(options.max_time)
        if cs.nonlinear:
            ipopt["constr_viol_tol"] = float(options.constraint_tol)
        ipopt.update(dict(ipopt_options or {}))
        self.ipopt_options = dict(ipopt)
        tic = time.perf_counter()
        self._nlp = ca.nlpsol("step", "ipopt", {"x": z, "p": par, "f": J, "g": g},
                              {"ipopt": ipopt, "print_time": False, "error_on_fail": False})
        self.build_time = time.perf_counter() - tic
        self.lbx = np.concatenate((fs.lb, np.full(N, fs.s_lo)))
        self.ubx = np.concatenate((fs.ub, np.full(N, H - (fs.gaps[-1] if N else 0.0))))
        self.lbg = np.concatenate((lo, np.full(len(h), -np.inf)))
        self.ubg = np.concatenate((hi, np.zeros(len(h))))

    def _rollout(self, ca, z, x0, t0, envp):
        """The discrete cost of :mod:`sqpbmpc.simulate`, unrolled (the library's RK4 step on ``(x, q)``), and the nodes.

        The nodes are the ``(x, theta)`` of every grid node after :math:`t_0`:
        node :math:`iK + k` starts step :math:`k` of interval :math:`i`, whose
        parameters it takes (the last node, the end of the horizon, those of
        the last interval), as in :class:`~sqpbmpc.simulate.Trajectory`.
        """
        P = self.problem
        lay = P.layout
        off = lay.offsets
        nt, N, H, K = lay.n_theta, P.n_switches, P.horizon, P.steps_per_interval
        n = self.model.n_state
        edges = [0] + [z[nt + i] for i in range(N)] + [H]
        thetas = [z[int(off[i]):int(off[i + 1])] for i in range(N + 1)]
        y = ca.vertcat(x0, 0)
        nodes = []
        for i in range(N + 1):
            h = (edges[i + 1] - edges[i]) / K

            def f(t, y, i=i):
                dx, L = self.model.rhs(i, y[:n], thetas[i], envp, t)
                return ca.vertcat(dx, L)

            for k in range(K):
                y = rk4_step(f, y, h, t0 + edges[i] + k * h)
                nodes.append((y[:n], thetas[min(i + (k + 1) // K, N)]))
        return y[n] + self.model.terminal(y[:n], envp, t0 + H), nodes

    def _par(self, x0, t0, env) -> np.ndarray:
        return np.concatenate((np.asarray(x0, dtype=float), [float(t0)], self.model.encode_env(env)))

    def cost(self, x0, z, env: Any = None, t0: float = 0.0) -> float:
        """The transcribed cost at ``z = (theta, tau - t0)`` (to check it against the problem's)."""
        return float(self._cost(np.asarray(z, dtype=float), self._par(x0, t0, env)))

    def constraint_values(self, x0, z, env: Any = None, t0: float = 0.0) -> np.ndarray:
        """The transcribed nonlinear constraints at ``z`` (those of :func:`sqpbmpc.adjoint.nonlinear_constraints`)."""
        return np.asarray(self._nonlinear(np.asarray(z, dtype=float), self._par(x0, t0, env)),
                          dtype=float).reshape(-1)

    def solve(self, x0, z0, env: Any = None, t0: float = 0.0) -> CasadiSolution:
        """Solve one step from the initial point ``z0 = (theta, tau - t0)`` of the horizon starting at ``t0``."""
        tic = time.perf_counter()
        sol = self._nlp(x0=np.asarray(z0, dtype=float), p=self._par(x0, t0, env), lbx=self.lbx, ubx=self.ubx,
                        lbg=self.lbg, ubg=self.ubg)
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
        self.scenario = scenario
        self.options = options
        self.ipopt_options = dict(ipopt_options or {})
        self._solvers: dict[tuple, CasadiStepSolver] = {}

    def __repr__(self) -> str:
        return f"CasadiIpopt({self.scenario.name!r})"

    def solver(self, min_first_interval: float, options: SQPOptions | None = None) -> CasadiStepSolver:
        """The NLP of a step with this first-interval minimum (built at the first request)."""
        opt = self.options or options or SQPOptions.for_mpc()
        key = (float(min_first_interval), opt.tol, opt.max_iter, opt.max_iter_nonlinear, opt.max_time)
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
        sol = nlp.solve(step.x, z0, step.env, step.t)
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

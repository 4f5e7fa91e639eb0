"""``sqpbmpc bench``: the performance report, with every target and whether it is met.

Timings are taken in one process, one after the other, so that figures that are
compared (plain against compiled, one backend against another, sqpbmpc against
CasADi + IPOPT) are ratios measured under the same load. Each figure is the
best of several repeats unless it says median or p90. The closed loops are
cases of the one runner (:func:`~sqpbmpc.experiments.runner.run_case`), the
evaluation timings come from :func:`~sqpbmpc.timing.time_evaluations`,
and the report is written by the one report writer
(:class:`~sqpbmpc.experiments.report.Report`).
"""

from __future__ import annotations

import dataclasses
import functools
import platform
import time
from typing import Any, Callable

import numpy as np
import qpsolvers

from .. import __version__
from ..closedloop import simulate_closed_loop
from ..mpc import MPCController
from ..options import SQPOptions
from ..qp import DEFAULT_QP_SOLVER, available_qp_solvers, tolerance_options
from ..result import SQPResult
from ..sqp import SQPOptimizer, solve_sqp
from ..timing import time_evaluations
from .cases import Case
from .report import Report, fmt
from .runner import run_case

__all__ = ["run_benchmarks", "BenchReport", "SideBySide", "same_step_controller", "TARGETS", "target_met"]

#: The performance targets of the project (issues 7 and 15), as (key, description, limit, at_least): met when
#: the figure is at least the limit (``at_least``) or at most it.
TARGETS = (
    ("orbit_step_median_ms", "MPC step, orbit N=2 warm: median <= 5 ms", 5.0, False),
    ("orbit_step_p90_ms", "MPC step, orbit N=2 warm: p90 <= 15 ms", 15.0, False),
    ("navigation_step_median_ms", "MPC step, navigation N=2: median <= 3 ms", 3.0, False),
    ("gradient_over_cost", "one gradient <= 4 cost evaluations (orbit N=2)", 4.0, False),
    ("casadi_speedup_orbit", "at least 10x faster per MPC step than CasADi + IPOPT, closed loops (orbit N=2)", 10.0,
     True),
    ("casadi_speedup_navigation",
     "at least 10x faster per MPC step than CasADi + IPOPT, closed loops (navigation N=2)", 10.0, True),
    ("same_state_speedup_orbit",
     "at least 10x faster per MPC step than CasADi + IPOPT, same steps back to back (orbit N=2)", 10.0, True),
    ("same_state_speedup_navigation",
     "at least 10x faster per MPC step than CasADi + IPOPT, same steps back to back (navigation N=2)", 10.0, True),
    ("symbolic_speedup", "symbolic model >= 30x faster per open-loop solve than plain callables (issue 15 example)",
     30.0, True),
    ("cache_speedup_orbit", "second process builds and solves >= 3x faster than the first (disk cache, orbit N=2)",
     3.0, True),
    ("jit_free_steps_orbit", "no MPC step pays the compile: compile time / slowest step >= 10 (fresh process, orbit)",
     10.0, True),
)


def target_met(value: float, limit: float, at_least: bool) -> bool:
    """Whether a measured figure meets its target: ``value >= limit`` if ``at_least``, else ``value <= limit``."""
    return value >= limit if at_least else value <= limit


class BenchReport(Report):
    """The performance report: its markdown (:attr:`text`) and the measured figures by key.

    Attributes
    ----------
    figures : dict
        Every measured figure (the targets' keys among them); ``bench --out`` writes it as ``bench.json``.
    """

    def __init__(self, title: str | None = None):
        super().__init__(title)
        self.figures: dict = {}


def _scenarios(N: int, env: str = "forest", **over):
    from sqpbmpc.problems import navigation_problem, orbit_problem

    return orbit_problem(N, **over), navigation_problem(env, N)


def _plan(sc):
    tau = sc.initial_tau(0.0)
    return sc.x0, sc.theta0, tau, sc.sense(sc.x0)


def _bench_evaluations(rep: BenchReport, quick: bool) -> None:
    from sqpbmpc.problems import navigation_problem, orbit_problem

    rep.heading("Cost and gradient evaluation")
    rows = []
    for label, build in (("orbit N=2", lambda c: orbit_problem(2, compiled=c)),
                         ("navigation forest N=2", lambda c: navigation_problem("forest", 2, compiled=c,
                                                                                 x0=(4.0, 0.0, 0.0)))):
        res = {}
        for compiled in (False, True):
            sc = build(compiled)
            x0, th, tau, env = _plan(sc)
            res[compiled] = time_evaluations(sc.problem, x0, 0.0, th, tau, env, repeat=3 if quick else 7)
        p, c = res[False], res[True]
        rows.append([label, "plain", fmt(p["cost_s"], ".0f", scale=1e6), fmt(p["gradient_s"], ".0f", scale=1e6),
                     fmt(p["gradient_over_cost"], ".2f"), "-"])
        rows.append([label, "compiled", fmt(c["cost_s"], ".0f", scale=1e6), fmt(c["gradient_s"], ".0f", scale=1e6),
                     fmt(c["gradient_over_cost"], ".2f"), fmt(p["gradient_s"] / c["gradient_s"], ".0f") + "x"])
        if label.startswith("orbit"):
            rep.figures["gradient_over_cost"] = c["gradient_over_cost"]
    rep.table(["problem", "path", "cost (us)", "gradient (us)", "gradient / cost", "compiled speed-up"], rows)
    _bench_clearance(rep, quick)


def _bench_clearance(rep: BenchReport, quick: bool) -> None:
    """The hard clearance's values and Jacobian over z at a plan: generated NumPy functions against numba loops."""
    from sqpbmpc.adjoint import nonlinear_constraints
    from sqpbmpc.problems import navigation_problem
    from sqpbmpc.problems.navigation import clearance_constraint
    from sqpbmpc.timing import _best_per_call

    sc = navigation_problem("forest", 2, x0=(4.0, 0.0, 0.0))
    x0, th, tau, env = _plan(sc)
    best, rows = {}, []
    for compiled in (False, True):
        P = sc.problem.with_constraints(clearance_constraint(0.45, compiled=compiled))
        ev = P.evaluate(x0, 0.0, np.concatenate((P.validate_theta(th), P.validate_tau(tau, 0.0))), env)
        times = [_best_per_call(functools.partial(nonlinear_constraints, ev, jac), 200, 3 if quick else 7)[0]
                 for jac in (False, True)]
        best[compiled] = times
        rows.append(["compiled (numba loops)" if compiled else "plain (NumPy expressions)",
                     fmt(times[0], ".0f", scale=1e6), fmt(times[1], ".0f", scale=1e6)])
    rep.figures["clearance_compiled_speedup"] = best[False][1] / best[True][1]
    rows[1].append(fmt(rep.figures["clearance_compiled_speedup"], ".1f") + "x")
    rows[0].append("-")
    rep.table([f"hard clearance 0.45 m, navigation forest N=2 ({len(env)} scan points)",
               "values (us)", "values + Jacobian (us)", "compiled speed-up"], rows)


#: A fresh process builds the orbit controller (compiling or loading its kernels) and runs 2 s of closed loop.
_FRESH_PROCESS = """
import json, time
tic = time.perf_counter()
import numpy as np
import sqpbmpc
from sqpbmpc.problems import orbit_problem
imported = time.perf_counter()
sc = orbit_problem(2)
ctl = sqpbmpc.MPCController(sc.problem, sc.dt, theta0=sc.theta0)
built = time.perf_counter()
log = sqpbmpc.simulate_closed_loop(ctl, sc.x0, 0.0, 2.0, sc.sense, keep_plans=False)
st = np.asarray(log.column("solve_time"))
print(json.dumps(dict(import_s=imported - tic, build_s=built - imported, compile_s=ctl.compile_time,
                      first_step_s=float(st[0]), max_step_s=float(st.max()), median_step_s=float(np.median(st)))))
"""


def _fresh_process(cache: str) -> dict:
    """Run :data:`_FRESH_PROCESS` in a new interpreter with the disk cache in ``cache``; its figures."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "SQPBMPC_CACHE_DIR": cache, "NUMBA_CACHE_DIR": os.path.join(cache, "numba")}
    out = subprocess.run([sys.executable, "-c", _FRESH_PROCESS], env=env, capture_output=True, text=True,
                         check=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _issue15_problems():
    """The example of issue 15 twice: on :mod:`sqpbmpc.symbolic`, and as plain callables with analytic derivatives."""
    import math

    import sympy as sp

    from .. import symbolic
    from ..problem import Behavior, RunningCost, SwitchedProblem, TerminalCost

    x, y, h, v, w = sp.symbols("x y h v w")
    arc = symbolic.behavior([x, y, h], [v, w], [v * sp.cos(h), v * sp.sin(h), w], name="arc")
    L = symbolic.running_cost([x, y, h], [v, w], (v - 1) ** 2 + w**2 / 2 + (y - sp.sin(symbolic.t)) ** 2)
    phi = symbolic.terminal_cost([x, y, h], 10 * (x - 5) ** 2)
    kw: dict[str, Any] = dict(horizon=3.0, params_lower=[0.0, -2.0], params_upper=[2.0, 2.0])

    def f(X, th, t):
        return np.array([th[0] * math.cos(X[2]), th[0] * math.sin(X[2]), th[1]])

    def fx(X, th, t):
        return np.array([[0.0, 0.0, -th[0] * math.sin(X[2])], [0.0, 0.0, th[0] * math.cos(X[2])], [0.0, 0.0, 0.0]])

    def fp(X, th, t):
        return np.array([[math.cos(X[2]), 0.0], [math.sin(X[2]), 0.0], [0.0, 1.0]])

    plain = SwitchedProblem(
        [Behavior(f, 2, jac_x=fx, jac_params=fp, name="arc", time_dependent=True,
                  jac_t=lambda X, th, t: np.zeros(3))] * 3,
        RunningCost(lambda X, th, e, t: (th[0] - 1) ** 2 + th[1] ** 2 / 2 + (X[1] - math.sin(t)) ** 2,
                    grad_x=lambda X, th, e, t: np.array([0.0, 2.0 * (X[1] - math.sin(t)), 0.0]),
                    grad_params=lambda X, th, e, t: np.array([2.0 * (th[0] - 1), th[1]]), time_dependent=True,
                    grad_t=lambda X, th, e, t: -2.0 * (X[1] - math.sin(t)) * math.cos(t)),
        TerminalCost(lambda X, e: 10 * (X[0] - 5) ** 2, grad_x=lambda X, e: np.array([20 * (X[0] - 5), 0.0, 0.0])),
        **kw)
    return SwitchedProblem([arc] * 3, L, phi, **kw), plain


def _bench_symbolic(rep: BenchReport, quick: bool) -> None:
    import tempfile

    rep.heading("Symbolic models: generated kernels, disk cache, compile time")
    sym, plain = _issue15_problems()
    args = (np.zeros(3), 0.0, [np.array([1.0, 0.0])] * 3, [1.0, 2.0])
    solve_sqp(sym, *args)  # compile (or load) outside the timing
    best = {}
    for label, P in (("symbolic (generated kernels)", sym), ("plain callables, analytic derivatives", plain)):
        times = []
        for _ in range(1 if quick else 3):
            tic = time.perf_counter()
            res = solve_sqp(P, *args)
            times.append(time.perf_counter() - tic)
        best[label] = (min(times), res)
    rows = [[label, fmt(t, ".1f", scale=1e3), r.nit, fmt(r.fun, ".10f")] for label, (t, r) in best.items()]
    rep.table(["issue 15 example (open-loop solve)", "time (ms)", "SQP iterations", "cost"], rows)
    rep.figures["symbolic_speedup"] = best["plain callables, analytic derivatives"][0] / best[
        "symbolic (generated kernels)"][0]
    with tempfile.TemporaryDirectory() as cache:
        cold, warm = _fresh_process(cache), _fresh_process(cache)
    rows = [[label, fmt(r["import_s"], ".2f"), fmt(r["build_s"], ".2f"), fmt(r["compile_s"], ".2f"),
             fmt(r["first_step_s"], ".1f", scale=1e3), fmt(r["median_step_s"], ".2f", scale=1e3),
             fmt(r["max_step_s"], ".1f", scale=1e3)] for label, r in (("first (empty cache)", cold),
                                                                      ("second (cache filled)", warm))]
    rep.table(["fresh process, orbit N=2", "import (s)", "build problem + controller (s)",
               "of which compile/load (s)", "first step (ms)", "median step (ms)", "slowest step (ms)"], rows)
    rep.figures["cache_speedup_orbit"] = ((cold["build_s"] + cold["first_step_s"])
                                          / (warm["build_s"] + warm["first_step_s"]))
    rep.figures["jit_free_steps_orbit"] = cold["compile_s"] / cold["max_step_s"]
    rep.figures["compile_s_orbit"] = cold["compile_s"]
    rep.paragraph("Compile time is reported on its own row, never as step time: the controller compiles (or loads "
                  "from the disk cache) when it is built. The generated reference kernels replaced hand-written "
                  "numba ones; measured in one run before those were removed (2-core VM, 2026-12-16): cost + "
                  "gradient evaluation 1.21x (orbit N=2) and 1.05-1.06x (navigation N=2) of the hand-written "
                  "kernels' time, median MPC step 1.05x (orbit) and 0.79-1.05x (navigation, whose iteration "
                  "counts differ); see docs/performance.rst.")


def _fit(xs, ys):
    A = np.vstack((xs, np.ones_like(xs))).T
    coef, *_ = np.linalg.lstsq(A, ys, rcond=None)
    pred = A @ coef
    r2 = 1.0 - np.sum((ys - pred) ** 2) / max(np.sum((ys - ys.mean()) ** 2), 1e-300)
    return coef, r2


def _bench_scaling(rep: BenchReport, quick: bool) -> None:
    from sqpbmpc.problems import orbit_problem

    rep.heading("Cost growth of one gradient (orbit, compiled)")
    Ks = np.array([10, 20, 40, 80] if not quick else [10, 40])
    tK = []
    for K in Ks:
        sc = orbit_problem(2, steps_per_interval=int(K))
        x0, th, tau, env = _plan(sc)
        tK.append(time_evaluations(sc.problem, x0, 0.0, th, tau, env, repeat=3)["gradient_s"])
    Ns = np.array([0, 1, 2, 3, 4] if not quick else [0, 4])
    tN = []
    for N in Ns:
        sc = orbit_problem(int(N))
        x0, th, tau, env = _plan(sc)
        tN.append(time_evaluations(sc.problem, x0, 0.0, th, tau, env, repeat=3)["gradient_s"])
    (sK, cK), r2K = _fit(Ks * 3.0, np.array(tK))
    (sN, cN), r2N = _fit(Ns + 1.0, np.array(tN))
    rows = [[f"K = {k} (N = 2)", fmt(t, ".0f", scale=1e6)] for k, t in zip(Ks, tK)]
    rows += [[f"N = {n} (K = 25)", fmt(t, ".0f", scale=1e6)] for n, t in zip(Ns, tN)]
    rep.table(["grid", "gradient (us)"], rows)
    rep.paragraph(f"Linear fits: {fmt(sK, '.2f', scale=1e6)} us per RK4 step + {fmt(cK, '.0f', scale=1e6)} us "
                  f"(R^2 = {fmt(r2K, '.4f')}); {fmt(sN, '.1f', scale=1e6)} us per interval + "
                  f"{fmt(cN, '.0f', scale=1e6)} us (R^2 = {fmt(r2N, '.4f')}).")
    rep.figures.update(slope_per_step_us=1e6 * sK, slope_per_interval_us=1e6 * sN, r2_steps=r2K, r2_intervals=r2N)


class _Recorder:
    """A backend that solves with quadprog and keeps every QP it sees."""

    __name__ = "recorder"

    def __init__(self):
        self.problems = []

    def __call__(self, problem):
        self.problems.append(problem)
        return qpsolvers.solve_problem(problem, solver="quadprog")


def _bench_qp(rep: BenchReport, quick: bool) -> dict:
    import scipy.sparse as sp

    rep.heading("QP solve per backend (the QPs of real SQP solves)")
    orbit, nav = _scenarios(2)
    qps = []
    for sc in (orbit, nav):
        rec = _Recorder()
        x0, th, tau, env = _plan(sc)
        solve_sqp(sc.problem, x0, 0.0, th, tau, env, qp_solver=rec, options=SQPOptions(max_iter=15))
        qps += rec.problems
    rows, per = [], {}
    for name in available_qp_solvers():
        sparse = name in qpsolvers.sparse_solvers and name not in qpsolvers.dense_solvers
        opts = tolerance_options(name, 1e-10)
        times, fails, errs = [], 0, []
        for prob in qps:
            P = sp.csc_matrix(prob.P) if sparse else prob.P
            G = (sp.csc_matrix(prob.G) if sparse else prob.G) if prob.G is not None else None
            q = qpsolvers.Problem(P, prob.q, G, prob.h, None, None, prob.lb, prob.ub)
            ref = qpsolvers.solve_problem(prob, solver="quadprog").x
            best = np.inf
            for _ in range(2 if quick else 5):
                t = time.perf_counter()
                try:
                    sol = qpsolvers.solve_problem(q, solver=name, **opts)
                    found = sol.found and sol.x is not None and np.all(np.isfinite(sol.x))
                except Exception:  # a benchmark records failures instead of stopping
                    found = False
                best = min(best, time.perf_counter() - t)
            if not found:
                fails += 1
            else:
                assert sol.x is not None  # found: the last solve returned a finite point
                errs.append(float(np.max(np.abs(sol.x - ref))))
            times.append(best)
        per[name] = float(np.median(times))
        rows.append([name, "sparse" if sparse else "dense", float(np.median(times)),
                     float(np.percentile(times, 90)), f"{fails}/{len(qps)}", fmt(max(errs), ".1e") if errs else "-"])
    rows.sort(key=lambda r: r[2])
    rep.table(["backend", "matrices", "median (us)", "p90 (us)", "failed", "max |x - x_quadprog|"],
              ([r[0], r[1], fmt(r[2], ".0f", scale=1e6), fmt(r[3], ".0f", scale=1e6), r[4], r[5]] for r in rows))
    rep.paragraph(f"{len(qps)} QPs (dimension {qps[0].q.size} and {qps[-1].q.size}) recorded from SQP solves of "
                  "orbit and navigation, N = 2, solved with the common tolerance profile (qp_tol = 1e-10).")
    return per


def _bench_sqp(rep: BenchReport, quick: bool) -> None:
    rep.heading("SQP solve per backend, cold and warm start")
    orbit, nav = _scenarios(2)
    rows = []
    backends = available_qp_solvers() if not quick else [b for b in ("daqp", "osqp", "clarabel")
                                                          if b in available_qp_solvers()]
    for label, sc in (("orbit N=2", orbit), ("navigation forest N=2", nav)):
        x0, th, tau, env = _plan(sc)
        for name in backends:
            t = time.perf_counter()
            cold = solve_sqp(sc.problem, x0, 0.0, th, tau, env, qp_solver=name)
            t_cold = time.perf_counter() - t
            x1 = x0 + np.array([0.05, 0.02, 0.01])
            t = time.perf_counter()
            warm = solve_sqp(sc.problem, x1, 0.0, cold.theta, cold.tau, env, qp_solver=name, hessian=cold)
            t_warm = time.perf_counter() - t
            rows.append([label, name, cold.nit, cold.nfev, cold.njev, fmt(t_cold, ".1f", scale=1e3), int(cold.status),
                         warm.nit, warm.nfev, fmt(t_warm, ".1f", scale=1e3), int(warm.status)])
    rep.table(["problem", "backend", "cold iters", "cold cost evals", "cold gradients", "cold (ms)", "cold status",
               "warm iters", "warm cost evals", "warm (ms)", "warm status"], rows)
    rep.paragraph("Cold: from the initial plan, to tol = 1e-6. Warm: from the cold solution with a perturbed state "
                  "and the cold solve's BFGS matrix.")


def _closed_loop(problem: str, env: str | None, N: int, duration: float, qp_solver, method: str = "sqp",
                 x0: tuple | None = None):
    """One closed loop (to the goal for navigation): the solve times of its warm-started steps, and its log."""
    case = Case(problem, env, N, qp_solver, {} if x0 is None else {"x0": x0}, duration=duration, method=method)
    log = run_case(case, progress=False, keep_plans=False).log
    assert log is not None  # run_case keeps the log
    return log.column("solve_time")[1:], log  # the first step is cold


def _bench_mpc(rep: BenchReport, quick: bool, qp_solver: str) -> None:
    rep.heading(f"MPC step (warm-started, default options, backend {qp_solver})")
    rep.paragraph("Orbit: the whole closed loop; navigation: start to goal. The first (cold) step is left out.")
    rows = []
    Ns = (2,) if quick else (0, 1, 2, 3, 4)
    for N in Ns:
        for label, problem, env, dur in (("orbit", "orbit", None, 10.0 if quick else 20.0),
                                         ("navigation forest", "navigation", "forest", 60.0)):
            st, log = _closed_loop(problem, env, N, dur, qp_solver)
            med, p90 = 1e3 * np.median(st), 1e3 * np.percentile(st, 90)
            rows.append([label, N, len(st), fmt(med, ".2f"), fmt(p90, ".2f"), fmt(st.max(), ".1f", scale=1e3),
                         fmt(np.median(log.column("nit")), ".0f")])
            if N == 2:
                rep.figures[f"{problem}_step_median_ms"] = med
                rep.figures[f"{problem}_step_p90_ms"] = p90
    rep.table(["problem", "N", "steps", "median (ms)", "p90 (ms)", "max (ms)", "median SQP iters"], rows)


def _both_closed_loops(problem: str, env: str | None, qp_solver, duration, starts: int):
    """Our closed loops and IPOPT's from the same ``starts`` starts, alternately.

    The navigation starts are those of the route-robustness experiment
    (:func:`~sqpbmpc.experiments.robustness.robustness_starts`: the nominal
    one, then perturbed ones), since one route says little; the orbit runs
    from its own start every time. Returns the pooled step times and the
    closed-loop costs of each method, and the failed IPOPT steps.
    """
    from .robustness import robustness_starts

    x0s = robustness_starts(starts) if problem == "navigation" else [None] * starts
    ours, theirs, cost_ours, cost_theirs, failed = [], [], [], [], 0
    for x0 in x0s:
        st, log_ours = _closed_loop(problem, env, 2, duration, qp_solver, x0=x0)
        st_c, log_c = _closed_loop(problem, env, 2, duration, qp_solver, method="casadi-ipopt", x0=x0)
        ours.append(st)
        theirs.append(st_c)
        cost_ours.append(log_ours.closed_loop_cost)
        cost_theirs.append(log_c.closed_loop_cost)
        failed += int(np.sum(~log_c.column("ok")))
    return np.concatenate(ours), np.array(cost_ours), np.concatenate(theirs), np.array(cost_theirs), failed


def _bench_casadi(rep: BenchReport, quick: bool, qp_solver: str) -> None:
    from .casadi_baseline import casadi_available

    rep.heading("Against CasADi + IPOPT (same horizon, discretization and warm start)")
    if not casadi_available():
        rep.paragraph("Not run: casadi is not installed. Install the extra: `pip install 'sqpbmpc[casadi]'`.")
        return
    starts = 1 if quick else 3
    rep.paragraph(f"Each closed loop is run from {starts} start(s) by each method, alternately (navigation: the "
                  "nominal start, then the perturbed starts of the route-robustness experiment; the orbit from its "
                  "own start each time), and the medians pool the warm-started steps of all runs; the costs are "
                  "medians over the starts, since one navigation route says little.")
    rows = []
    for key, label, env, dur in (("orbit", "orbit N=2", None, 6.0 if quick else 20.0),
                                 ("navigation", "navigation forest N=2", "forest", 6.0 if quick else 60.0)):
        ours, cost_ours, theirs, cost_c, failed = _both_closed_loops(key, env, qp_solver, dur, starts)
        speed = np.median(theirs) / np.median(ours)
        rep.figures[f"casadi_speedup_{key}"] = float(speed)
        rep.figures[f"casadi_cost_ratio_{key}"] = float(np.median(cost_ours) / np.median(cost_c))
        rows.append([label, len(cost_ours), fmt(np.median(ours), ".2f", scale=1e3),
                     fmt(np.median(theirs), ".2f", scale=1e3), fmt(speed, ".1f") + "x",
                     fmt(np.median(cost_ours), ".4f"), fmt(np.median(cost_c), ".4f"), failed])
    rep.table(["problem", "starts", "sqpbmpc median (ms)", "CasADi+IPOPT median (ms)", "speed-up",
               "median closed-loop cost (ours)", "median closed-loop cost (IPOPT)", "IPOPT failed steps"], rows)
    if quick:
        return
    _bench_casadi_environments(rep, qp_solver)
    _bench_casadi_same_states(rep, qp_solver)


def _bench_casadi_environments(rep: BenchReport, qp_solver: str) -> None:
    """Both controllers' closed loops in every navigation environment (N = 2)."""
    from sqpbmpc.problems import ENVIRONMENTS

    rep.heading("Navigation in every environment (N = 2)", level=3)
    rep.paragraph("A navigation closed loop is decided by its route: which side of an obstacle the first plans "
                  "pass on changes the cost several-fold, so each environment is run from 3 starts (those of the "
                  "route-robustness experiment) and the costs are medians over them.")
    rows, speed, ratio = [], [], []
    for env in ENVIRONMENTS:
        ours, cost_ours, theirs, cost_c, failed = _both_closed_loops("navigation", env, qp_solver, 60.0, 3)
        speed.append(np.median(theirs) / np.median(ours))
        ratio.append(np.median(cost_ours) / np.median(cost_c))
        rows.append([env, fmt(np.median(ours), ".2f", scale=1e3), fmt(np.median(theirs), ".2f", scale=1e3),
                     fmt(speed[-1], ".1f") + "x", fmt(np.median(cost_ours), ".4f"), fmt(np.median(cost_c), ".4f"),
                     fmt(ratio[-1], ".3f"), failed])
    gm_speed, gm_ratio = (float(np.exp(np.mean(np.log(v)))) for v in (speed, ratio))
    rows.append(["geometric mean", "", "", fmt(gm_speed, ".1f") + "x", "", "", fmt(gm_ratio, ".3f"), ""])
    rep.figures.update(casadi_speedup_navigation_gmean=gm_speed, casadi_cost_ratio_navigation_gmean=gm_ratio)
    rep.table(["environment", "sqpbmpc median (ms)", "IPOPT median (ms)", "speed-up",
               "median closed-loop cost (ours, 3 starts)", "median closed-loop cost (IPOPT)", "cost ratio",
               "IPOPT failed steps"], rows)


class SideBySide:
    """An optimizer that solves every step twice, back to back: one plan is applied, the other only measured.

    The ``applied`` optimizer's plan drives the closed loop; the ``shadow``
    optimizer solves the same step from the same state, sensor data and warm
    start right before it, and its BFGS matrix is the one carried to the next
    step (so that an SQP shadow warm-starts as in its own closed loop).

    Parameters
    ----------
    applied, shadow : callable
        Optimizers (see :class:`~sqpbmpc.MPCController`), e.g.
        :class:`~sqpbmpc.experiments.casadi_baseline.CasadiIpopt` and :class:`~sqpbmpc.SQPOptimizer`.

    Attributes
    ----------
    pairs : list of (float, float)
        ``(shadow cost, applied cost)`` of every step.
    times : list of (float, float)
        ``(shadow seconds, applied seconds)`` of every step.
    """

    def __init__(self, applied: Callable[..., SQPResult], shadow: Callable[..., SQPResult]):
        self.applied, self.shadow = applied, shadow
        self.pairs: list = []
        self.times: list = []

    def __call__(self, problem, x0, t0: float, theta0, tau0, env: Any = None, *, options: SQPOptions | None = None,
                 hessian: Any = None, min_first_interval: float = 0.0) -> SQPResult:
        """Solve the step with the shadow, then the applied optimizer; the applied result with the shadow's BFGS."""
        tic = time.perf_counter()
        ours = self.shadow(problem, x0, t0, theta0, tau0, env, options=options, hessian=hessian,
                           min_first_interval=min_first_interval)
        mid = time.perf_counter()
        theirs = self.applied(problem, x0, t0, theta0, tau0, env, options=options, hessian=None,
                              min_first_interval=min_first_interval)
        self.pairs.append((ours.fun, theirs.fun))
        self.times.append((mid - tic, time.perf_counter() - mid))
        return dataclasses.replace(theirs, hessian=ours.hessian)


def same_step_controller(sc, qp_solver=DEFAULT_QP_SOLVER) -> tuple[MPCController, SideBySide]:
    """IPOPT's controller for a reference scenario with our SQP solving every step alongside (:class:`SideBySide`)."""
    from .casadi_baseline import CasadiIpopt

    both = SideBySide(CasadiIpopt(sc), SQPOptimizer(qp_solver))
    ctl = MPCController(sc.problem, sc.dt, qp_solver=qp_solver, theta0=sc.theta0, optimizer=both)
    both.pairs.clear()  # the controller's warm-up solve is no step
    return ctl, both


def _bench_casadi_same_states(rep: BenchReport, qp_solver: str) -> None:
    """Per-step cost of both methods from identical states and warm starts."""
    from sqpbmpc.problems import navigation_problem, orbit_problem

    from .runner import _goal_stop

    rep.heading("Each step from the same state and warm start", level=3)
    rep.paragraph("Along IPOPT's own closed loop, every step is also solved by sqpbmpc (default MPC options) from "
                  "the same state, sensor scan and warm start, one right after the other; the table compares the "
                  "two plans' costs J of that step and the two solve times (the optimizer calls alone, the cold "
                  "first step left out).")
    rows = []
    for key, label, sc, dur in (("orbit", "orbit N=2", orbit_problem(2), 20.0),
                                ("navigation", "navigation forest N=2", navigation_problem("forest", 2), 60.0)):
        ctl, both = same_step_controller(sc, qp_solver)
        simulate_closed_loop(ctl, sc.x0, 0.0, dur, sc.sense, sc.clearance, sc.robot_radius,
                             stop=_goal_stop(sc), keep_plans=False)
        ours, theirs = np.array(both.pairs).T
        ok = np.isfinite(ours) & np.isfinite(theirs)
        excess = ours[ok] / theirs[ok] - 1.0
        t_ours, t_theirs = (1e3 * np.median(v) for v in np.array(both.times[1:]).T)
        rep.figures[f"same_state_median_excess_{key}"] = float(np.median(excess))
        rep.figures[f"same_state_speedup_{key}"] = float(t_theirs / t_ours)
        rows.append([label, int(ok.sum()), fmt(np.median(excess), "+.1e"), fmt(np.percentile(excess, 90), "+.1e"),
                     fmt(excess.max(), "+.1e"), fmt(excess.min(), "+.1e"), fmt(np.mean(excess <= 1e-9), ".0%"),
                     fmt(t_ours, ".2f"), fmt(t_theirs, ".2f"), fmt(t_theirs / t_ours, ".1f") + "x"])
    rep.table(["problem", "steps", "median J_ours/J_IPOPT - 1", "p90", "max", "min", "steps with J_ours <= J_IPOPT",
               "sqpbmpc median (ms)", "IPOPT median (ms)", "speed-up"], rows)


def run_benchmarks(quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER, echo: Callable[[str], Any] = print,
                   casadi: bool = True) -> BenchReport:
    """Run every benchmark and return the report (its ``text`` is the printed table).

    Parameters
    ----------
    quick : bool
        Fewer repeats, grids and closed-loop steps.
    qp_solver : str
        Backend of the MPC-step and CasADi comparisons.
    echo : callable
        Progress lines.
    casadi : bool
        Run the CasADi + IPOPT comparison (needs the ``casadi`` extra).
    """
    rep = BenchReport(f"sqpbmpc {__version__} benchmark ({'quick' if quick else 'full'})")
    rep.paragraph(f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
                  f"Python {platform.python_version()}, numpy {np.__version__}, qpsolvers {qpsolvers.__version__}.")
    import warnings

    for name, fn in (("evaluations", lambda: _bench_evaluations(rep, quick)),
                     ("symbolic", lambda: _bench_symbolic(rep, quick)),
                     ("scaling", lambda: _bench_scaling(rep, quick)),
                     ("qp", lambda: _bench_qp(rep, quick)),
                     ("sqp", lambda: _bench_sqp(rep, quick)),
                     ("mpc", lambda: _bench_mpc(rep, quick, qp_solver)),
                     ("casadi", lambda: _bench_casadi(rep, quick, qp_solver) if casadi else None)):
        echo(f"bench: {name} ...")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # backends' own warnings (e.g. OSQP's iteration limit)
            fn()
    rep.heading("Targets")
    rows = []
    for key, text, limit, at_least in TARGETS:
        v = rep.figures.get(key)
        if v is None:
            rows.append([text, "not measured", "-"])
            continue
        rows.append([text, fmt(v, ".2f"), "met" if target_met(v, limit, at_least) else "**not met**"])
    for key in ("orbit", "navigation"):
        r = rep.figures.get(f"casadi_cost_ratio_{key}")
        if r is not None:
            rows.append([f"closed-loop cost <= CasADi + IPOPT's ({key})", f"ratio {fmt(r, '.4f')}",
                         "met" if r <= 1.0 + 1e-9 else "**not met**"])
    rep.table(["target", "measured", "status"], rows)
    return rep

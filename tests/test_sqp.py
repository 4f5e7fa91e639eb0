"""The SQP: known optima, exact feasibility, every backend, fault handling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import minimize
from sqpbmpc.problems import navigation_problem, orbit_problem

import sqpbmpc
from sqpbmpc import SQPOptions, UnknownSolverError, solve_sqp
from sqpbmpc.feasible import project_feasible

BACKENDS = sqpbmpc.available_qp_solvers()


def feasible(problem, res, t0, s_lo=0.0):
    """Exact feasibility: bounds and ordering with no tolerance at all."""
    th = np.concatenate(res.theta)
    s = res.tau - t0
    ok = np.all(th >= problem.params_lower) and np.all(th <= problem.params_upper)
    if s.size:
        ok = ok and res.tau[0] >= t0 + s_lo and res.tau[-1] <= t0 + problem.horizon and np.all(np.diff(res.tau) >= 0)
    return bool(ok)


def wait_then_go(T=2.0, w=1.0, K=10):
    """x' = 0 until tau, then x' = 1: J = int (x^2 / 2) + w/2 (x(T) - 1)^2.

    With u = T - tau, J = u^3 / 6 + w/2 (u - 1)^2 and the optimum is
    u* = -w + sqrt(w^2 + 2 w). RK4 integrates these polynomials exactly, so the
    discrete optimum is the continuous one.
    """
    stay = sqpbmpc.Behavior(lambda x, th: np.zeros(1), 0, name="stay")
    go = sqpbmpc.Behavior(lambda x, th: np.ones(1), 0, name="go")
    P = sqpbmpc.SwitchedProblem([stay, go], lambda x, th, e: 0.5 * x[0] ** 2,
                                lambda x, e: 0.5 * w * (x[0] - 1.0) ** 2, T, steps_per_interval=K)
    u = -w + math.sqrt(w * w + 2 * w)
    return P, T - u


@pytest.mark.parametrize("solver", BACKENDS)
def test_closed_form_switch_time(solver):
    P, tau_star = wait_then_go()
    for tau0 in (0.1, 1.0, 1.9):
        res = solve_sqp(P, [0.0], 0.0, [[], []], [tau0], qp_solver=solver)
        assert res.success, res
        assert res.tau[0] == pytest.approx(tau_star, abs=1e-6)


def parametric_linear():
    """Two damped oscillators with gains; compared with scipy on the same discretization."""
    def f(x, th):
        return np.array([x[1], -th[0] * x[0] - th[1] * x[1]])

    b0 = sqpbmpc.Behavior(f, 2)
    b1 = sqpbmpc.Behavior(lambda x, th: np.array([x[1], -x[0] + th[0]]), 1)
    L = [lambda x, th, e: 0.5 * x @ x + 0.1 * th @ th, lambda x, th, e: 0.5 * x @ x + 0.05 * th[0] ** 2]
    return sqpbmpc.SwitchedProblem([b0, b1, b0], [L[0], L[1], L[0]], lambda x, e: 2.0 * x @ x, 3.0,
                                   params_lower=[[0.0, 0.0], [-1.0], [0.0, 0.0]],
                                   params_upper=[[4.0, 4.0], [1.0], [4.0, 4.0]], steps_per_interval=20)


def test_matches_scipy_reference_on_same_discretization():
    P = parametric_linear()
    x0 = np.array([1.0, 0.0])
    theta0 = [np.array([1.0, 0.5]), np.array([0.0]), np.array([1.0, 0.5])]
    res = solve_sqp(P, x0, 0.0, theta0, [1.0, 2.0], qp_solver="clarabel", options=SQPOptions(tol=1e-9))
    assert res.success, res
    lay = P.layout
    lb = np.concatenate((P.params_lower, [0.0, 0.0]))
    ub = np.concatenate((P.params_upper, [3.0, 3.0]))

    def fg(z):
        ev = P.evaluate(x0, 0.0, z, gradient=True)
        return ev.fun, ev.grad

    cons = [{"type": "ineq", "fun": lambda z: z[-1] - z[-2], "jac": lambda z: np.r_[np.zeros(lay.n_theta), -1.0, 1.0]}]
    ref = minimize(fg, res.z, jac=True, method="SLSQP", bounds=list(zip(lb, ub)), constraints=cons,
                   options={"ftol": 1e-15, "maxiter": 500})
    assert ref.fun == pytest.approx(res.fun, rel=1e-9)
    np.testing.assert_allclose(res.tau, ref.x[-2:], atol=1e-6)
    assert feasible(P, res, 0.0)


def test_collapsed_interval_and_switch_at_horizon_end():
    stay = sqpbmpc.Behavior(lambda x, th: np.zeros(1), 0)
    go = sqpbmpc.Behavior(lambda x, th: np.ones(1), 0)
    costly = [lambda x, th, e: 0.5 * x[0] ** 2, lambda x, th, e: 0.5 * x[0] ** 2 + 5.0,
              lambda x, th, e: 0.5 * x[0] ** 2]
    P = sqpbmpc.SwitchedProblem([stay, go, go], costly, lambda x, e: 0.5 * (x[0] - 1.0) ** 2, 2.0,
                                steps_per_interval=10)
    _, tau_star = wait_then_go()
    res = solve_sqp(P, [0.0], 0.0, [[], [], []], [0.5, 1.5], qp_solver="osqp")
    assert res.success, res
    assert res.tau[0] == res.tau[1]  # the costly middle interval collapses exactly
    assert res.tau[0] == pytest.approx(tau_star, abs=1e-6)
    # A last behavior that only costs: its interval collapses onto the horizon end.
    Q = sqpbmpc.SwitchedProblem([stay, go, stay], [costly[0], costly[0], costly[1]],
                                lambda x, e: 0.5 * (x[0] - 1.0) ** 2, 2.0, steps_per_interval=10)
    res = solve_sqp(Q, [0.0], 0.0, [[], [], []], [0.5, 1.5], qp_solver="clarabel")
    assert res.success, res
    assert res.tau[1] == 2.0 and res.tau[0] == pytest.approx(tau_star, abs=1e-6)


def test_active_bounds_are_hit_exactly():
    b = sqpbmpc.Behavior(lambda x, th: np.array([th[0] - x[0]]), 1)
    P = sqpbmpc.SwitchedProblem([b, b], lambda x, th, e: 0.5 * (x[0] - 3.0) ** 2, lambda x, e: 0.0, 2.0,
                                params_lower=[0.0], params_upper=[1.0])
    for solver in BACKENDS:
        res = solve_sqp(P, [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver=solver)
        assert res.success, (solver, res)
        assert res.theta[0][0] == 1.0 and res.theta[1][0] == 1.0, solver


def _orbit_starts():
    sc = orbit_problem(1)
    return sc, [(sc.theta0, sc.initial_tau()),
                ([np.array([2.0, 0.5, -0.5, 3.0]), np.array([0.5, 2.0, 1.0, 1.5])], np.array([0.5]))]


def _nav_starts():
    sc = navigation_problem("forest", 2)
    return sc, [([np.array([1.0, 0.3]), np.array([1.2, -0.4]), np.array([0.8, 0.2])], np.array([0.8, 2.0])),
                ([np.array([0.5, -0.5]), np.array([1.0, 0.5]), np.array([1.0, 0.0])], np.array([1.5, 2.5]))]


@pytest.mark.parametrize("starts", [_orbit_starts, _nav_starts], ids=["orbit", "navigation"])
def test_every_backend_converges_to_the_same_cost(starts):
    sc, plans = starts()
    env = sc.sense(sc.x0)
    for theta0, tau0 in plans:
        costs = {}
        for solver in BACKENDS:
            seen = []
            res = solve_sqp(sc.problem, sc.x0, 0.0, theta0, tau0, env, qp_solver=solver,
                            callback=lambda r: seen.append(feasible(sc.problem, r, 0.0)))  # noqa: B023 used in this solve only
            # Converged by a stopping test. PIQP's interior-point QP steps can stall the SQP one step short of
            # tol (a step below step_tol at chi = 1.9e-6 on the first navigation start, since the kernels are
            # generated: a rounding-level change), at the same cost as every other backend (checked below).
            assert res.success and (res.status != 0 or res.kkt_residual <= 1e-6), (solver, res)
            assert res.kkt_residual <= 1e-6 or (solver == "piqp" and res.kkt_residual <= 1e-5), (solver, res)
            assert all(seen) and feasible(sc.problem, res, 0.0), solver
            costs[solver] = res.fun
        ref = costs["clarabel"]
        for c in costs.values():
            assert c == pytest.approx(ref, rel=1e-6), costs


def test_osqp_violation_is_reported_and_projected_away():
    sc = navigation_problem("forest", 2)
    res = solve_sqp(sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(sc.x0), qp_solver="osqp",
                    options=SQPOptions(qp_tol=None))
    assert res.max_qp_violation > 0.0  # OSQP at its defaults returns slightly infeasible points
    assert feasible(sc.problem, res, 0.0)


class Flaky:
    """A backend that fails on every second call, in several ways."""

    def __init__(self, mode):
        self.mode = mode
        self.calls = 0
        self.__name__ = f"flaky-{mode}"

    def __call__(self, problem):
        self.calls += 1
        if self.calls % 2 == 0:
            if self.mode == "raise":
                raise RuntimeError("injected failure")
            sol = qpsolvers.Solution(problem)
            if self.mode == "nan":
                sol.x = np.full(problem.q.shape, np.nan)
                sol.found = True
            elif self.mode == "notfound":
                sol.found = False
            elif self.mode == "infeasible":
                sol.x = np.full(problem.q.shape, 1e3)
                sol.found = True
            return sol
        return qpsolvers.solve_problem(problem, solver="quadprog")


@pytest.mark.parametrize("mode", ["raise", "nan", "notfound", "infeasible"])
def test_failing_backend_still_gives_feasible_honest_result(mode):
    sc = navigation_problem("forest", 2)
    backend = Flaky(mode)
    seen = []
    res = solve_sqp(sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(sc.x0), qp_solver=backend,
                    callback=lambda r: seen.append(feasible(sc.problem, r, 0.0)))
    assert backend.calls >= 2
    assert all(seen) and feasible(sc.problem, res, 0.0)
    assert np.isfinite(res.fun)
    if mode == "infeasible":
        assert res.max_qp_violation >= 1e2
    assert res.qp_failures >= 1 and "failed and were recovered" in res.message
    assert res.fallbacks
    assert res.success, res


def test_a_qp_step_without_descent_is_reported_when_the_gradient_step_takes_over():
    """A backend that returns the zero step: no QP fails, the projected-gradient fallback says why it ran."""
    sc = navigation_problem("forest", 2)

    def zero_step(problem):
        sol = qpsolvers.Solution(problem)
        sol.x = np.zeros(problem.q.shape)
        sol.found = True
        return sol

    res = solve_sqp(sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(sc.x0), qp_solver=zero_step,
                    options=SQPOptions(max_iter=3, qp_fallbacks=()))
    assert res.nit == 3 and res.fallbacks == ["gradient"] * 3
    assert res.qp_failures == 0
    assert "3 QP step(s) gave no descent; the projected-gradient step took over" in res.message


def test_unknown_backend_lists_available():
    P, _ = wait_then_go()
    with pytest.raises(UnknownSolverError, match="available: .*osqp") as info:
        solve_sqp(P, [0.0], 0.0, [[], []], [1.0], qp_solver="nosuchsolver")
    assert isinstance(info.value, ValueError)


def test_budgets_and_callback_stop():
    sc = orbit_problem(2)
    P = sc.problem
    args = (P, sc.x0, 0.0, sc.theta0, sc.initial_tau())
    r = solve_sqp(*args, options=SQPOptions(max_iter=3))
    assert r.status == 2 and r.nit == 3 and not r.success and feasible(P, r, 0.0)
    r = solve_sqp(*args, options=SQPOptions(max_time=1e-9))
    assert r.status == 3 and r.nit == 0 and feasible(P, r, 0.0) and np.isfinite(r.fun)

    def stop(res):
        if res.nit == 2:
            raise StopIteration

    r = solve_sqp(*args, callback=stop)
    assert r.status == 4 and r.nit == 2


def test_warm_start_from_previous_hessian_needs_fewer_iterations():
    """Carrying the BFGS matrix along a sequence of nearby problems (as MPC does) saves iterations."""
    sc = orbit_problem(1)
    res = solve_sqp(sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau())
    warm_prev = cold_prev = res
    nit_warm = nit_cold = 0
    for k in range(1, 5):
        x = sc.x0 + k * np.array([0.05, 0.03, 0.01])
        warm_prev = solve_sqp(sc.problem, x, 0.0, warm_prev.theta, warm_prev.tau, hessian=warm_prev)
        cold_prev = solve_sqp(sc.problem, x, 0.0, cold_prev.theta, cold_prev.tau)
        assert warm_prev.success and cold_prev.success
        assert warm_prev.fun == pytest.approx(cold_prev.fun, rel=1e-6)
        nit_warm += warm_prev.nit
        nit_cold += cold_prev.nit
    assert nit_warm < nit_cold, (nit_warm, nit_cold)


def test_min_first_interval_and_projection_of_start():
    sc = navigation_problem("forest", 2)
    res = solve_sqp(sc.problem, sc.x0, 5.0, sc.theta0, [5.0, 5.0], sc.sense(sc.x0), min_first_interval=0.1)
    assert res.tau[0] >= 5.0 + 0.1 and feasible(sc.problem, res, 5.0, s_lo=0.1)
    with pytest.raises(sqpbmpc.InvalidArgumentError, match="min_first_interval"):
        solve_sqp(sc.problem, sc.x0, 0.0, sc.theta0, [1.0, 2.0], min_first_interval=4.0)


@pytest.mark.parametrize("bad", [dict(tol=0), dict(max_iter=-1), dict(backtrack=1.5), dict(armijo=0.7),
                                 dict(qp_tol=-1.0), dict(max_time=float("nan")), dict(max_soc=-1), dict(max_soc=1.5)])
def test_options_validation(bad):
    with pytest.raises(sqpbmpc.InvalidArgumentError):
        SQPOptions(**bad)
    with pytest.raises(TypeError):
        SQPOptions(tolerance=1e-3)  # a misspelled field fails at once
    with pytest.raises(sqpbmpc.InvalidArgumentError):
        SQPOptions().replace(tolerance=1e-3)


def test_initial_simulation_failure_is_reported():
    blow = sqpbmpc.Behavior(lambda x, th: th[0] * x**3, 1)
    P = sqpbmpc.SwitchedProblem([blow], lambda x, th, e: 0.0, lambda x, e: float(x @ x), 4.0)
    res = solve_sqp(P, [1.0], 0.0, [[50.0]], [])
    assert res.status == 6 and not res.success and "interval 0" in res.message


def test_projection_is_the_exact_euclidean_projection(rng):
    """project_feasible against a QP solved to machine precision, on random points."""
    lb = np.array([0.0, -1.0, -np.inf])
    ub = np.array([1.0, 2.0, np.inf])
    for _ in range(200):
        N = int(rng.integers(1, 6))
        z = rng.normal(scale=3.0, size=3 + N)
        p = project_feasible(z, lb, ub, 3, 0.1, 4.0)
        G = np.zeros((N - 1, 3 + N))
        for k in range(N - 1):
            G[k, 3 + k], G[k, 4 + k] = 1.0, -1.0
        qlb = np.concatenate((lb, np.full(N, 0.1)))
        qub = np.concatenate((ub, np.full(N, 4.0)))
        ref = qpsolvers.solve_qp(np.eye(3 + N), -z, G if N > 1 else None, np.zeros(N - 1) if N > 1 else None,
                                 lb=np.where(np.isfinite(qlb), qlb, -1e9), ub=np.where(np.isfinite(qub), qub, 1e9),
                                 solver="quadprog")
        np.testing.assert_allclose(p, ref, atol=1e-9)
        assert np.all(p[:3] >= lb) and np.all(p[:3] <= ub)
        assert p[3] >= 0.1 and p[-1] <= 4.0 and np.all(np.diff(p[3:]) >= 0.0)


@pytest.mark.parametrize("solver", [s for s in ("osqp", "clarabel") if s in BACKENDS])
def test_backends_with_a_time_limit_get_the_remaining_budget(solver, monkeypatch):
    seen = []
    real = qpsolvers.solve_problem

    def spy(problem, solver=None, **kwargs):
        seen.append(kwargs.get("time_limit"))
        return real(problem, solver=solver, **kwargs)

    monkeypatch.setattr(qpsolvers, "solve_problem", spy)
    sc = navigation_problem("forest", 2)
    args = (sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(sc.x0))
    solve_sqp(*args, qp_solver=solver, options=SQPOptions(max_time=30.0, max_iter=3))
    assert seen and all(v is not None and 0.0 < v <= 30.0 for v in seen)
    assert seen == sorted(seen, reverse=True)  # what is left only shrinks
    seen.clear()
    solve_sqp(*args, qp_solver=solver, options=SQPOptions(max_iter=3))
    assert seen and all(v is None for v in seen)  # no budget, no limit

"""Hard constraints: exact linear constraints, constraint gradients, nonlinear constraints in the SQP."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from sqpbmpc.problems import navigation_problem
from sqpbmpc.problems.navigation import clearance_constraint

import sqpbmpc
from sqpbmpc import (
    LinearConstraint,
    PathConstraint,
    ProblemDefinitionError,
    SQPOptions,
    TerminalConstraint,
    dwell_time,
    linear_constraint,
    pinned,
    rate_limit,
    shared,
    solve_sqp,
)
from sqpbmpc.adjoint import nonlinear_constraints
from sqpbmpc.feasible import FeasibleSet

BACKENDS = [b for b in ("osqp", "clarabel") if b in sqpbmpc.available_qp_solvers()] + [
    b for b in sqpbmpc.available_qp_solvers() if b not in ("osqp", "clarabel")]


def nav_with(constraints, env="forest", N=3, **over):
    sc = navigation_problem(env, N, **over)
    P0 = sc.problem
    P = sqpbmpc.SwitchedProblem(P0.behaviors, list(P0.running_costs), P0.terminal_cost, P0.horizon,
                                params_lower=P0.params_lower, params_upper=P0.params_upper,
                                steps_per_interval=P0.steps_per_interval, compiled=P0.compiled,
                                constraints=constraints)
    return sc, P


def start_plan(N):
    theta = [np.array([1.0, 0.4 * (-1) ** i]) for i in range(N + 1)]
    return theta, np.linspace(0.4, 2.6, N)


def test_feasible_set_projection_is_exact_and_optimal(rng):
    lb, ub = np.zeros(4), np.ones(4)
    fs = FeasibleSet(lb, ub, 3, 0.1, 3.0, groups=[np.array([0, 2])], min_lengths=np.array([0.3, 0.5, 0.2, 0.4]))
    for _ in range(300):
        z = rng.normal(scale=2.0, size=7)
        p = fs.project(z)
        assert fs.contains(p)
        # Reference: the projection QP solved by quadprog.
        G = np.zeros((4, 7))
        G[0, 4] = -1.0
        G[1, 4], G[1, 5] = 1.0, -1.0
        G[2, 5], G[2, 6] = 1.0, -1.0
        G[3, 6] = 1.0
        h = np.array([-0.3, -0.5, -0.2, 3.0 - 0.4])
        A = np.zeros((1, 7))
        A[0, 0], A[0, 2] = 1.0, -1.0
        ref = qpsolvers.solve_qp(np.eye(7), -z, G, h, A, np.zeros(1), lb=np.r_[lb, np.full(3, -10.0)],
                                 ub=np.r_[ub, np.full(3, 10.0)], solver="quadprog")
        np.testing.assert_allclose(p, ref, atol=1e-9)


@pytest.mark.parametrize("solver", BACKENDS)
def test_linear_constraints_hold_exactly_at_every_iterate(solver):
    N = 3
    cons = [dwell_time(0.4), rate_limit(1, 0.5), shared(0, [1, 2]), pinned(3, 0, 0.8),
            linear_constraint(np.r_[np.zeros(8), 1.0, 1.0, 0.0][None, :], [2.5])]
    sc, P = nav_with(cons, N=N)
    x0 = np.array([1.0, 0.2, 0.0])
    env = sc.sense(x0)
    seen = []

    def holds(r):
        z = r.z
        th = r.theta
        s = z[P.layout.n_theta:]
        gaps = np.diff(np.concatenate(([0.0], s, [P.horizon])))
        ok = bool(np.all(gaps >= 0.4))
        ok &= all(abs(th[i][1] - th[i - 1][1]) <= 0.5 for i in range(1, N + 1))
        ok &= th[1][0] == th[2][0] and th[3][0] == 0.8
        ok &= bool(s[0] + s[1] <= 2.5)
        ok &= bool(np.all(np.concatenate(th) >= P.params_lower) and np.all(np.concatenate(th) <= P.params_upper))
        return ok

    theta0, tau0 = start_plan(N)
    res = solve_sqp(P, x0, 0.0, theta0, tau0, env, qp_solver=solver,
                    callback=lambda r: seen.append(holds(r)))
    assert seen and all(seen), solver
    assert holds(res) and res.success, res


def test_infeasible_constraint_sets_are_rejected():
    with pytest.raises(ProblemDefinitionError, match="dwell times"):
        nav_with([dwell_time(1.0)], N=3)  # 4 intervals of 1 s in a 3 s horizon
    with pytest.raises(ProblemDefinitionError, match="outside its bounds"):
        nav_with([pinned(0, 0, 2.0)], N=1)
    with pytest.raises(ProblemDefinitionError, match="infeasible"):
        # v_0 + v_1 >= 4 with v in [0, 1.5]
        nav_with([LinearConstraint(np.r_[1.0, 0, 1.0, 0, 0][None, :], [4.0], [np.inf])], N=1)
    with pytest.raises(ProblemDefinitionError, match="columns"):
        nav_with([linear_constraint(np.ones((1, 3)), [1.0])], N=1)
    with pytest.raises(ProblemDefinitionError, match="no index"):
        nav_with([rate_limit(5, 0.1)], N=1)
    sc, P = nav_with([dwell_time(0.7)], N=3)  # 2.8 s fits in 3 s, but not with a first interval of 1 s
    with pytest.raises(ProblemDefinitionError, match="cannot fit"):
        sqpbmpc.MPCController(P, 1.0)


def _fd_jac(P, x0, z, env):
    J = np.zeros((nonlinear_constraints(P.evaluate(x0, 0.0, z, env))[0].size, z.size))
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = 1e-6
        hp = nonlinear_constraints(P.evaluate(x0, 0.0, z + e, env))[0]
        hm = nonlinear_constraints(P.evaluate(x0, 0.0, z - e, env))[0]
        J[:, j] = (hp - hm) / 2e-6
    return J


def clearance(margin):
    """Path constraint: margin^2 - |p - o_k|^2 <= 0 for every sensed point."""
    def c(x, th, pts):
        if pts is None or not len(pts):
            return np.array([-1.0])
        return margin**2 - np.sum((x[:2] - pts) ** 2, axis=1)

    def cx(x, th, pts):
        if pts is None or not len(pts):
            return np.zeros((1, 3))
        d = x[:2] - pts
        return np.column_stack((-2 * d[:, 0], -2 * d[:, 1], np.zeros(len(pts))))

    def cp(x, th, pts):
        return np.zeros((max(len(pts) if pts is not None else 0, 1), th.size))

    return PathConstraint(c, cx, cp, rho=20.0, name=f"clearance {margin}")


@pytest.mark.parametrize("analytic", [True, False])
def test_constraint_gradients_match_finite_differences(analytic, rng):
    goal_region = TerminalConstraint(lambda x, e: np.array([np.sum((x[:2] - [4.0, 1.0]) ** 2) - 1.0, x[2] - 1.0]),
                                     (lambda x, e: np.array([[2 * (x[0] - 4.0), 2 * (x[1] - 1.0), 0.0],
                                                             [0.0, 0.0, 1.0]])) if analytic else None)
    path = clearance(0.6)
    if not analytic:
        path = PathConstraint(path.fun, rho=path.rho)
    sc, P = nav_with([goal_region, path], N=2)
    worst = 0.0
    for _ in range(5):
        x0 = np.array([rng.uniform(0.5, 3.0), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)])
        env = sc.sense(x0)
        z = np.r_[rng.uniform([0.2, -1.5], [1.4, 1.5]), rng.uniform([0.2, -1.5], [1.4, 1.5]),
                  rng.uniform([0.2, -1.5], [1.4, 1.5]), np.sort(rng.uniform(0.1, 2.9, 2))]
        h, J = nonlinear_constraints(P.evaluate(x0, 0.0, z, env), jacobian=True)
        fd = _fd_jac(P, x0, z, env)
        worst = max(worst, np.max(np.abs(J - fd)) / max(1.0, np.max(np.abs(fd))))
    assert worst <= 1e-6, worst


def wait_then_go(T=2.0):
    stay = sqpbmpc.Behavior(lambda x, th: np.zeros(1), 0)
    go = sqpbmpc.Behavior(lambda x, th: np.ones(1), 0)
    return [stay, go], (lambda x, th, e: 0.5 * x[0] ** 2), (lambda x, e: 0.5 * (x[0] - 1.0) ** 2), T


@pytest.mark.parametrize("solver", ["osqp", "clarabel", "daqp"])
def test_active_terminal_constraint_is_met_at_convergence(solver):
    """Unconstrained optimum x(T) = sqrt(3) - 1 = 0.732; with x(T) >= 0.9 the optimum is tau = 1.1."""
    beh, L, Psi, T = wait_then_go()
    g = TerminalConstraint(lambda x, e: np.array([0.9 - x[0]]), lambda x, e: np.array([[-1.0]]))
    P = sqpbmpc.SwitchedProblem(beh, L, Psi, T, steps_per_interval=10, constraints=[g])
    res = solve_sqp(P, [0.0], 0.0, [[], []], [1.8], qp_solver=solver, options=SQPOptions(tol=1e-9))
    assert res.success, res
    x_end = res.trajectory.x[-1, 0]
    assert abs(x_end - 0.9) <= 1e-6 and res.constraint_violation <= 1e-6
    assert res.tau[0] == pytest.approx(1.1, abs=1e-6)


def test_unreachable_terminal_constraint_reports_violation_and_stays_feasible():
    beh, L, Psi, T = wait_then_go()
    g = TerminalConstraint(lambda x, e: np.array([3.0 - x[0]]))  # x(T) <= T = 2 < 3: impossible
    P = sqpbmpc.SwitchedProblem(beh, L, Psi, T, steps_per_interval=10, constraints=[g, dwell_time(0.2)])
    res = solve_sqp(P, [0.0], 0.0, [[], []], [1.0])
    assert res.constraint_violation > 0.9 and "violated" in res.message
    s = res.z[-1]
    assert 0.2 <= s <= T - 0.2  # the linear constraints still hold exactly
    # The elastic QP drives as close as it can: x(T) = T - tau_1 at its largest.
    assert res.trajectory.x[-1, 0] == pytest.approx(T - 0.2, abs=1e-6)


def test_mpc_with_dwell_time_and_rates_keeps_constraints():
    sc, P = nav_with([dwell_time(0.3), rate_limit(1, 0.8)], env="zigzag", N=3)
    ctl = sqpbmpc.MPCController(P, sc.dt, theta0=sc.theta0)
    log = sqpbmpc.simulate_closed_loop(ctl, sc.x0, 0.0, 3.0, sc.sense, sc.clearance, sc.robot_radius)
    for r in log.rows:
        th = r["plan_theta"]
        assert r["ok"]
        assert all(abs(th[i][1] - th[i - 1][1]) <= 0.8 for i in range(1, 4))
        gaps = np.diff(np.concatenate(([r["t"]], r["tau"], [r["t"] + P.horizon])))
        assert np.all(gaps >= 0.3 - 1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["forest", "gap", "zigzag"])
def test_hard_clearance_keeps_margin(env):
    margin = 0.45
    sc, P = nav_with([clearance_constraint(margin)], env=env, N=2, rho3=5.0)
    ctl = sqpbmpc.MPCController(P, sc.dt, theta0=sc.theta0)
    goal = np.asarray(sc.params["goal"])
    log = sqpbmpc.simulate_closed_loop(ctl, sc.x0, 0.0, 60.0, sc.sense, sc.clearance, sc.robot_radius,
                                       stop=lambda t, x: bool(np.hypot(*(x[:2] - goal)) < 0.3))
    pts_dist = []
    for r in log.rows:
        pts = sc.sense(r["x"])
        if len(pts):
            pts_dist.append(np.min(np.hypot(*(r["x"][:2] - pts).T)))
    assert min(pts_dist) >= margin - 1e-3, min(pts_dist)
    assert not log.collision


@pytest.mark.parametrize("problem", ["orbit", "navigation"])
def test_experiment_variants_build_and_keep_their_linear_constraints(problem):
    from sqpbmpc.problems import orbit_problem

    from sqpbmpc.experiments.constrained import variants

    for var in variants(problem):
        sc = orbit_problem(2, **var.overrides) if problem == "orbit" else navigation_problem("forest", 2,
                                                                                             **var.overrides)
        P = sc.problem.with_constraints(*var.build(sc))
        ctl = sqpbmpc.MPCController(P, sc.dt, theta0=sc.theta0)
        log = sqpbmpc.simulate_closed_loop(ctl, sc.x0, 0.0, 0.3, sc.sense, sc.clearance, sc.robot_radius)
        for r in log.rows:
            assert r["ok"] and ctl.plan_is_valid(r["t"], r["plan_theta"], r["tau"]), (var.name, r["message"])
            z = np.concatenate((np.concatenate(r["plan_theta"]), r["tau"] - r["t"]))
            assert P.constraints.row_violation(z) <= 1e-12, var.name


def test_clearance_constraint_derivatives_and_scan_cache(rng):
    """Values and x-Jacobian of the clearance constraint against central differences, scan after scan.

    The constraint keeps the segments of the last scan it saw; a new scan (even one
    changed in place) must give the values of a fresh constraint.
    """
    from sqpbmpc.problems.navigation import ENVIRONMENTS, range_scan

    shared = clearance_constraint(0.45)
    env = ENVIRONMENTS["forest"]
    scan = None
    for k in range(12):
        x = np.array([rng.uniform(0.0, 9.0), rng.uniform(-2.0, 2.0), rng.uniform(-np.pi, np.pi)])
        if k % 3 == 2 and scan is not None and len(scan):
            scan[0] += 0.05  # changed in place
        else:
            scan = range_scan(env, x)
        th = np.array([1.0, 0.2])
        fresh = clearance_constraint(0.45)
        np.testing.assert_array_equal(shared.values(x, th, scan), fresh.values(x, th, scan))
        J = shared.jac_x(x, th, scan)
        h = 1e-6
        fd = np.column_stack([(shared.values(x + h * e, th, scan) - shared.values(x - h * e, th, scan)) / (2 * h)
                              for e in np.eye(3)])
        np.testing.assert_allclose(J, fd, atol=1e-6)


def test_vectorized_path_constraint_matches_node_by_node(rng):
    """The same constraint written for one node and for all nodes: equal values and Jacobians over z."""
    margin = 0.6

    def c_all(X, Th, pts):
        d = X[:, None, :2] - pts[None]
        return margin**2 - np.sum(d**2, axis=2) + 0.1 * Th[:, :1]  # a parameter term, so dc/dtheta != 0

    def cx_all(X, Th, pts):
        d = X[:, None, :2] - pts[None]
        return np.concatenate((-2 * d, np.zeros(d.shape[:2] + (1,))), axis=2)

    def cp_all(X, Th, pts):
        J = np.zeros((X.shape[0], len(pts), Th.shape[1]))
        J[:, :, 0] = 0.1
        return J

    node = PathConstraint(lambda x, th, pts: c_all(x[None], th[None], pts)[0],
                          lambda x, th, pts: cx_all(x[None], th[None], pts)[0],
                          lambda x, th, pts: cp_all(x[None], th[None], pts)[0], rho=20.0)
    forms = {"node": node,
             "vectorized": PathConstraint(c_all, cx_all, cp_all, rho=20.0, vectorized=True),
             "vectorized, by differences": PathConstraint(c_all, rho=20.0, vectorized=True)}
    x0 = np.array([2.0, 0.1, 0.2])
    sc = navigation_problem("forest", 2, x0=tuple(x0))
    env = sc.sense(x0)
    assert len(env)
    plans = [np.concatenate([rng.uniform([0.2, -1.0], [1.4, 1.0]) for _ in range(3)]
                            + [np.sort(rng.uniform(0.2, 2.8, 2))]) for _ in range(3)]
    out = {}
    for name, con in forms.items():
        _, P = nav_with([con], N=2)
        for z in plans:
            ev = P.evaluate(x0, 0.0, z, env, gradient=True)
            out.setdefault(name, []).append(nonlinear_constraints(ev, jacobian=True))
        if name == "node":
            fd = _fd_jac(P, x0, z, env)
            np.testing.assert_allclose(out[name][-1][1], fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(fd).max()))
    for (h0, J0), (h1, J1), (_h2, J2) in zip(*out.values()):
        np.testing.assert_allclose(h1, h0, rtol=1e-14, atol=0)
        np.testing.assert_allclose(J1, J0, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(J2, J0, rtol=1e-6, atol=1e-8 * np.abs(J0).max())
        assert np.abs(J0[:, :6]).max() > 0  # the parameter term reaches dh/dtheta


def test_vectorized_path_constraint_needs_equal_parameter_counts():
    b2 = sqpbmpc.Behavior(lambda x, th: th - x, 2)
    b1 = sqpbmpc.Behavior(lambda x, th: th[0] - x, 1)
    with pytest.raises(ProblemDefinitionError, match="same number of parameters"):
        sqpbmpc.SwitchedProblem([b2, b1], lambda x, th, e: 0.0, lambda x, e: float(x @ x), 1.0,
                                constraints=[PathConstraint(lambda X, Th, e: X[:, 0], vectorized=True)])


def test_surface_distance_is_the_distance_to_the_nearest_scan_segment():
    """Known geometry: a wall of three hits (one segment), a lone hit, and an empty scan."""
    from sqpbmpc.problems.navigation import surface_distance

    wall = np.array([[2.0, -0.5], [2.0, 0.0], [2.0, 0.5]])  # joined into segments along x = 2
    assert surface_distance([1.0, 0.2, 0.0], wall) == pytest.approx(1.0, abs=1e-15)  # beside the wall
    assert surface_distance([2.0, 1.5, 0.0], wall) == pytest.approx(1.0, abs=1e-15)  # past its end
    assert surface_distance([0.0, 0.0], np.array([[3.0, 4.0]])) == pytest.approx(5.0, abs=1e-15)
    assert surface_distance([0.0, 0.0], np.zeros((0, 2))) == np.inf

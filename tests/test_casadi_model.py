"""The CasADi baseline's model is generated from the symbolic parts' SymPy expressions: the same cost."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from sqpbmpc.problems import Scenario, navigation_problem, orbit_problem

from sqpbmpc import InvalidArgumentError, SwitchedProblem, symbolic

pytest.importorskip("casadi", reason="casadi is not installed (the casadi extra)")
from sqpbmpc.experiments.casadi_baseline import CasadiStepSolver, casadi_model  # noqa: E402

X, Y, H, V, W, OX, OY = sp.symbols("x y h v w o_x o_y")


def _scenario(problem, **params):
    return Scenario("custom", problem, np.zeros(3), [np.array([1.0, 0.0])] * len(problem.behaviors), 0.1, 1.0,
                    lambda x: None, params=params)


def _every_kind_of_node():
    """A problem whose expressions hold each supported function, the time and an environment sum."""
    t = symbolic.t
    f = [V * sp.cos(H) + sp.Piecewise((0.1 * X, X > 1), (-0.05, True)),
         V * sp.sin(H) + 0.1 * sp.atan2(Y, 1 + X**2) * sp.cos(t),
         W + 0.01 * sp.Abs(X - 1) - 0.02 * sp.Heaviside(Y) + 0.01 * sp.Min(X, Y) * sp.Max(V, 0.5)]
    b = symbolic.behavior([X, Y, H], [V, W], f, name="every node")
    L = symbolic.running_cost([X, Y, H], [V, W], (V - 1) ** 2 + W**2 / 2 + sp.tanh(Y - sp.sin(t)) ** 2
                              + sp.log(1 + X**2) * sp.exp(-t / 5) + sp.sqrt(1 + W**2)
                              + 3 * symbolic.env_sum((OX, OY), sp.exp(-((X - OX) ** 2 + (Y - OY) ** 2))))
    psi = symbolic.terminal_cost([X, Y, H], (X - 3) ** 2 + t / 10 + symbolic.env_sum((OX, OY), 0.1 * (X - OX) ** 2))
    return SwitchedProblem([b] * 3, L, psi, horizon=2.0, params_lower=[0.0, -2.0], params_upper=[2.0, 2.0],
                           steps_per_interval=8)


def test_generated_casadi_cost_is_the_problems_cost():
    P = _every_kind_of_node()
    solver = CasadiStepSolver(_scenario(P), 0.1, max_env_rows=3)
    rng = np.random.default_rng(11)
    for rows in (0, 2, 3):
        env = rng.uniform(-1.0, 2.0, (rows, 2))
        for _ in range(3):
            x0, t0 = rng.uniform(-1.0, 2.0, 3), float(rng.uniform(0.0, 5.0))
            z = np.concatenate((rng.uniform(P.params_lower, P.params_upper), np.sort(rng.uniform(0.1, 2.0, 2))))
            assert solver.cost(x0, z, env, t0) == pytest.approx(P.evaluate(x0, t0, z, env).fun, rel=1e-12)


def test_more_environment_rows_than_the_nlp_holds_is_an_error():
    solver = CasadiStepSolver(_scenario(_every_kind_of_node()), 0.1, max_env_rows=2)
    with pytest.raises(InvalidArgumentError, match="3 rows; the NLP holds 2"):
        solver.cost(np.zeros(3), np.array([1.0, 0.0] * 3 + [0.5, 1.0]), np.zeros((3, 2)))


def test_rows_without_a_maximum_and_plain_parts_are_errors():
    with pytest.raises(InvalidArgumentError, match="give max_env_rows"):
        casadi_model(_scenario(_every_kind_of_node()))
    sc = orbit_problem(1)
    plain = SwitchedProblem([sc.problem.behaviors[0]] * 2, lambda x, th, env: 0.0, sc.problem.terminal_cost,
                            horizon=1.0)
    with pytest.raises(InvalidArgumentError, match="needs a problem of sqpbmpc.symbolic parts"):
        casadi_model(_scenario(plain))


def test_reference_problems_have_no_model_of_their_own_for_casadi():
    """The navigation scan sets the NLP's size from the scenario's n_rays; orbit reads no environment."""
    assert casadi_model(navigation_problem("gap", 1)).n_env == 3 * 16
    assert casadi_model(navigation_problem("gap", 1, n_rays=8)).n_env == 3 * 8
    assert casadi_model(orbit_problem(1)).n_env == 0


# ----------------------------------------------------------------------------- constraints
def _variant(problem, env, name, **overrides):
    from sqpbmpc.experiments.cases import Case, build_scenario

    return build_scenario(Case(problem, env, 1, variant=name, overrides=overrides))


def test_transcribed_constraints_are_the_problems():
    """The KS clearance (with scans of every size, the empty one too) and the goal region, as the SQP has them."""
    from sqpbmpc.adjoint import nonlinear_constraints

    rng = np.random.default_rng(5)
    for sc in (_variant("navigation", "zigzag", "clearance only", n_rays=8), _variant("orbit", None, "goal region")):
        P = sc.problem
        solver = CasadiStepSolver(sc, 0.1)
        for k in range(6):
            x = (np.array([rng.uniform(0.5, 8.0), rng.uniform(-1.5, 3.0), rng.uniform(-np.pi, np.pi)])
                 if sc.name == "navigation" else rng.uniform(-4.0, 4.0, 3))
            env = sc.sense(x) if k else (np.zeros((0, 2)) if sc.name == "navigation" else None)
            # plans about the initial one: with the orbit's largest gains RK4 is unstable and the end state chaotic
            theta = np.clip(np.concatenate(sc.theta0) + rng.uniform(-0.4, 0.4, P.layout.n_theta), P.params_lower,
                            P.params_upper)
            z = np.concatenate((theta, [rng.uniform(0.1, P.horizon)]))
            h, _ = nonlinear_constraints(P.evaluate(x, 0.7, z, env))
            np.testing.assert_allclose(solver.constraint_values(x, z, env, 0.7), h, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("name", ["clearance only", "goal region", "rate limits", "dwell time"])
def test_ipopt_solves_a_constrained_step_within_the_constraints(name):
    """From a start that violates the constraint, IPOPT's point meets it; its values are ours at that point."""
    from sqpbmpc.adjoint import nonlinear_constraints

    problem, env = ("navigation", "forest") if name == "clearance only" else ("orbit", None)
    sc = _variant(problem, env, name, **({"n_rays": 12} if problem == "navigation" else {}))
    P = sc.problem
    solver = CasadiStepSolver(sc, 0.1)
    if problem == "navigation":  # straight into the first tree
        x, z0 = np.array([1.2, 0.3, 0.0]), np.array([1.0, 0.0, 1.0, 0.0, 1.5])
    else:  # the dwell time's start has too short a first interval, the rate limits' too large a change of r
        theta = np.concatenate(sc.theta0) + (np.array([0.0] * 7 + [1.0]) if name == "rate limits" else 0.0)
        x, z0 = sc.x0, np.concatenate((theta, [0.2 if name == "dwell time" else 2.0]))
    scan = sc.sense(x)
    sol = solver.solve(x, z0, scan)
    assert sol.success, sol.return_status
    fs = P.feasible_set(0.1)
    assert fs.contains(z0) != (name == "dwell time")
    assert (P.constraints.row_violation(z0) > 0.1) == (name == "rate limits")
    zp = fs.project(sol.z)
    assert np.max(np.abs(zp - sol.z)) <= 1e-7  # IPOPT's bounds are relaxed by 1e-8 only
    assert P.constraints.row_violation(sol.z) <= 1e-9
    if P.constraints.nonlinear:
        assert nonlinear_constraints(P.evaluate(x, 0.0, z0, scan))[0].max() > 1e-2
        h, _ = nonlinear_constraints(P.evaluate(x, 0.0, sol.z, scan))
        assert h.max() <= solver.ipopt_options["constr_viol_tol"] == 1e-6
        np.testing.assert_allclose(solver.constraint_values(x, sol.z, scan), h, rtol=1e-12, atol=1e-13)


def test_constraints_that_cannot_be_transcribed_are_errors():
    import sqpbmpc

    sc = _variant("orbit", None, "baseline")
    plain = sqpbmpc.TerminalConstraint(lambda x, env: np.array([x[0]]), name="plain")
    with pytest.raises(InvalidArgumentError, match="nonlinear constraints of sqpbmpc.symbolic"):
        casadi_model(Scenario("o", sc.problem.with_constraints(plain), sc.x0, sc.theta0, 0.1, 1.0, sc.sense))
    prepared = symbolic.path_constraint([X, Y, H], [V, W], X - OX, row=(OX,), rows=lambda env: env, empty=0.0)
    nav = navigation_problem("gap", 1)
    with pytest.raises(InvalidArgumentError, match="give max_rows"):
        casadi_model(Scenario("n", nav.problem.with_constraints(prepared), nav.x0, nav.theta0, 0.1, 1.0, nav.sense,
                              params={"n_rays": 4}))
    sc = _variant("navigation", "forest", "clearance only", n_rays=8)
    model = casadi_model(sc, max_env_rows=2)
    assert model.encode_env(np.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0]])).size == 5 * 4 + 1  # 4 segments fit
    with pytest.raises(InvalidArgumentError, match="gives 6 rows; the NLP holds 4"):
        model.encode_env(np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5]]))

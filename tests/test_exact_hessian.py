"""The exact-Hessian option: differences of adjoint gradients, convexification, Newton-SQP on the fishing problem."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from sqpbmpc.problems import fishing_problem, orbit_problem

import sqpbmpc
from sqpbmpc import InvalidArgumentError, SQPOptions, solve_sqp
from sqpbmpc.adjoint import nonlinear_constraints
from sqpbmpc.experiments.variants import variant
from sqpbmpc.hessian import ExactHessian, central_difference_hessian, convexify, convexify_on_subspaces, pressed_bounds
from sqpbmpc.sqp import _SQPSolver


def polynomial_problem():
    r"""x' = theta_i on three intervals, L = x^2 / 2 + theta^2 / 10, Psi = (x - 1)^2: J is a polynomial.

    RK4 integrates a linear state and a quadratic running cost exactly, so the
    discrete cost is the polynomial that SymPy integrates, and so is its Hessian.
    """
    x, th = sp.symbols("x th")
    go = sqpbmpc.symbolic.behavior([x], [th], [th], name="go")
    L = sqpbmpc.symbolic.running_cost([x], [th], x**2 / 2 + th**2 / 10)
    P = sqpbmpc.SwitchedProblem([go] * 3, L, sqpbmpc.symbolic.terminal_cost([x], (x - 1) ** 2), 3.0,
                                params_lower=[-2.0], params_upper=[2.0], steps_per_interval=4, compiled=False)
    thetas, taus, t = sp.symbols("a0:3"), sp.symbols("s1:3"), sp.Symbol("t")
    edges = (0, *taus, 3)
    J, x_start = 0, sp.Float(0.3)
    for i in range(3):
        d = edges[i + 1] - edges[i]
        J += sp.integrate((x_start + thetas[i] * t) ** 2 / 2 + thetas[i] ** 2 / 10, (t, 0, d))
        x_start = x_start + thetas[i] * d
    J += (x_start - 1) ** 2
    z = (*thetas, *taus)
    return P, np.array([0.3]), sp.lambdify([z], sp.hessian(J, z))


def gradient_of(P, x0, env=None):
    return lambda w: P.evaluate(x0, 0.0, w, env, gradient=True).grad


def test_central_differences_of_the_adjoint_gradient_give_the_analytic_hessian():
    P, x0, hessian = polynomial_problem()
    G = gradient_of(P, x0)
    for z in (np.array([0.5, -1.0, 1.5, 0.8, 2.1]), np.array([-1.2, 0.4, 0.1, 1.5, 1.5])):
        H = central_difference_hessian(lambda a, b: G(a) - G(b), z, 1e-5 * P.variable_scale)
        np.testing.assert_allclose(H, np.asarray(hessian(z), dtype=float), rtol=1e-7, atol=1e-7)
        assert np.array_equal(H, H.T)


def test_difference_hessian_of_the_fishing_problem_is_accurate_and_indefinite_at_the_uniform_start():
    sc = fishing_problem()
    P = sc.problem
    G = gradient_of(P, sc.x0)
    z = sc.initial_tau()
    H = central_difference_hessian(lambda a, b: G(a) - G(b), z, 1e-5 * P.variable_scale)
    # Steps 10 times smaller agree to the truncation and rounding errors of the differences.
    H_fine = central_difference_hessian(lambda a, b: G(a) - G(b), z, 1e-6 * P.variable_scale)
    assert np.max(np.abs(H - H_fine)) <= 1e-6 * np.max(np.abs(H))
    # Second differences of the cost itself (less accurate: truncation O(h^2), rounding O(eps / h^2)) agree too.
    h = 1e-4 * P.variable_scale
    cost = lambda w: P.evaluate(sc.x0, 0.0, w).fun  # noqa: E731
    for j, k in ((0, 0), (2, 3), (7, 1)):
        ej, ek = np.eye(8)[j] * h[j], np.eye(8)[k] * h[k]
        second = (cost(z + ej + ek) - cost(z + ej - ek) - cost(z - ej + ek) + cost(z - ej - ek)) / (4 * h[j] * h[k])
        assert second == pytest.approx(H[j, k], rel=1e-5, abs=1e-6)
    assert np.linalg.eigvalsh(H)[0] < 0.0  # the start is not in a convex region


def test_convexification_flips_negative_eigenvalues_and_floors_small_ones(rng):
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    lam = np.array([-3.0, -1e-12, 0.0, 1e-9, 0.5, 10.0])
    H = (Q * lam) @ Q.T
    B, modified = convexify(H, 1e-8)
    assert np.array_equal(B, B.T)
    expected = np.maximum(np.abs(lam), 1e-8 * 10.0)
    np.testing.assert_allclose(np.linalg.eigvalsh(B), np.sort(expected), rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(B @ Q, Q * expected, atol=1e-12)  # same eigenvectors
    assert modified == 4
    P = (Q * np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])) @ Q.T
    B, modified = convexify(P, 1e-8)
    assert modified == 0 and np.array_equal(B, 0.5 * (P + P.T))  # a well-conditioned SPD matrix is kept
    B, modified = convexify(np.zeros((3, 3)), 1e-8)
    assert np.array_equal(B, np.eye(3)) and modified == 3


def test_binding_bounds_are_convexified_apart_without_coupling(rng):
    Q = rng.normal(size=(5, 5))
    Q = Q + Q.T  # indefinite
    held = np.array([False, True, False, False, True])
    hess = ExactHessian(np.ones(5), floor=1e-8)
    assert hess.compute(rng.normal(size=5), lambda a, b: Q @ (a - b), np.eye(5)[held])  # exact for a quadratic
    free = ~held
    np.testing.assert_allclose(hess.B[np.ix_(free, free)], convexify(Q[np.ix_(free, free)], 1e-8)[0], atol=1e-9)
    np.testing.assert_allclose(hess.B[np.ix_(held, held)], convexify(Q[np.ix_(held, held)], 1e-8)[0], atol=1e-9)
    np.testing.assert_allclose(hess.B[np.ix_(free, held)], 0.0, atol=1e-12)
    assert np.array_equal(hess.B, hess.B.T) and np.linalg.eigvalsh(hess.B)[0] > 0.0
    assert hess.n_computed == 1 and hess.n_modified == 1
    assert list(pressed_bounds(np.array([0.0, 0.0, 1.0, 1.0, 0.5]), np.array([1.0, -1.0, -1.0, 1.0, 1.0]),
                               np.zeros(5), np.ones(5))) == [True, False, True, False, False]


def test_general_binding_normals_split_the_null_space_from_its_complement(rng):
    Q = rng.normal(size=(6, 6))
    H = Q + Q.T
    normals = np.vstack([rng.normal(size=(2, 6)), np.zeros((1, 6))])
    normals[2] = normals[0] + 2.0 * normals[1]  # a dependent row changes nothing
    B, _ = convexify_on_subspaces(H, normals, 1e-8)
    _, _, Vt = np.linalg.svd(normals[:2])
    Y, Z = Vt[:2].T, Vt[2:].T
    np.testing.assert_allclose(Z.T @ B @ Y, 0.0, atol=1e-12)  # no coupling
    for P in (Z, Y):  # each part is the modification of H's restriction (basis-independent: same spectrum)
        np.testing.assert_allclose(np.linalg.eigvalsh(P.T @ B @ P), np.linalg.eigvalsh(convexify(P.T @ H @ P, 1e-8)[0]),
                                   rtol=1e-10, atol=1e-12)
    assert np.array_equal(B, B.T) and np.linalg.eigvalsh(B)[0] > 0.0
    assert np.array_equal(convexify_on_subspaces(H, np.zeros((0, 6)), 1e-8)[0], convexify(H, 1e-8)[0])


def test_exact_hessian_is_the_lagrangians_with_the_last_multipliers(monkeypatch):
    """With a nonlinear constraint, B is the convexified Hessian of J + lambda^T h at the iterate."""
    P, x0, _ = polynomial_problem()
    end = sqpbmpc.TerminalConstraint(lambda x, env: np.array([x[0] - 0.6]), lambda x, env: np.array([[1.0]]))
    P = P.with_constraints(end)
    seen = []
    original = _SQPSolver.exact_hessian

    def spy(self, z, g, lam):
        original(self, z, g, lam)
        seen.append((z.copy(), g.copy(), None if lam is None else lam.copy(), self.curvature.B.copy()))

    monkeypatch.setattr(_SQPSolver, "exact_hessian", spy)
    res = solve_sqp(P, x0, 0.0, [[0.0]] * 3, [1.0, 2.0], qp_solver="clarabel", options=SQPOptions(hessian="exact"))
    assert res.success and res.constraint_violation <= 1e-6
    with_multipliers = [s for s in seen if s[2] is not None and np.any(s[2] != 0.0)]
    assert with_multipliers, "the constraint should be active with a positive multiplier"

    def lagrangian_hessian(z, lam):
        def grad(w):
            ev = P.evaluate(x0, 0.0, w, gradient=True)
            return ev.grad + nonlinear_constraints(ev, jacobian=True)[1].T @ lam

        return central_difference_hessian(lambda a, b: grad(a) - grad(b), z, 1e-5 * P.variable_scale)

    for z, g, lam, B in (seen[0], with_multipliers[-1]):
        H = lagrangian_hessian(z, np.zeros(1) if lam is None else lam)
        held = np.zeros(z.size, dtype=bool)
        held[:3] = pressed_bounds(z[:3], g[:3], P.params_lower, P.params_upper)
        ref = ExactHessian(P.variable_scale)
        ref.compute(z, lambda a, b, H=H: H @ (a - b), np.eye(z.size)[held])
        np.testing.assert_allclose(B, ref.B, rtol=1e-6, atol=1e-8)


def test_bounds_and_rows_that_bind_are_passed_as_normals(monkeypatch):
    P, x0, _ = polynomial_problem()
    P = P.with_constraints(sqpbmpc.LinearConstraint(np.array([[1.0, 1.0, 1.0, 0.0, 0.0]]), [-np.inf], [0.3]))
    seen = []
    original = ExactHessian.compute

    def spy(self, z, change, normals=None):
        seen.append((z.copy(), normals.copy()))
        return original(self, z, change, normals)

    monkeypatch.setattr(ExactHessian, "compute", spy)
    res = solve_sqp(P, x0, 0.0, [[0.0]] * 3, [1.0, 2.0], qp_solver="clarabel", options=SQPOptions(hessian="exact"))
    assert res.success and sum(t[0] for t in res.theta) == pytest.approx(0.3, abs=1e-6)
    z, normals = seen[-1]
    assert normals.tolist() == [[1.0, 1.0, 1.0, 0.0, 0.0]]  # the row binds; no parameter is on a bound
    assert seen[0][1].shape == (0, 5)  # at the start (theta = 0) nothing binds


def test_exact_hessian_reaches_the_fishing_optimum_in_fewer_iterations_than_bfgs():
    sc = fishing_problem()
    start = (sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau())
    bfgs = solve_sqp(*start, options=SQPOptions(exact_after=None))
    exact = solve_sqp(*start, options=SQPOptions(hessian="exact"))
    assert exact.success and bfgs.success
    assert exact.fun == pytest.approx(1.3453, abs=2e-5)  # SwitchTimeOpt.jl's optimum, on this grid
    assert exact.fun < bfgs.fun - 5e-4  # BFGS stops at a poorer local minimum (a fishing interval collapses)
    assert exact.nit < bfgs.nit
    # Every iteration pays 2 dim(z) gradients for its Hessian, besides the gradient of the accepted point.
    n = sc.problem.layout.size
    assert exact.njev == 1 + exact.nit * (1 + 2 * n)
    assert bfgs.njev == 1 + bfgs.nit
    B = exact.hessian
    assert np.array_equal(B, B.T) and np.linalg.eigvalsh(B)[0] > 0.0


def test_the_default_finishes_bfgs_basin_with_the_exact_hessian():
    """BFGS for exact_after iterations, then the exact Hessian: BFGS's minimum, in fewer iterations."""
    sc = fishing_problem()
    start = (sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau())
    bfgs = solve_sqp(*start, options=SQPOptions(exact_after=None))
    for k in (10, 30):
        hybrid = solve_sqp(*start, options=SQPOptions(exact_after=k))
        assert hybrid.success, hybrid
        assert hybrid.fun == pytest.approx(bfgs.fun, abs=1e-7)  # the basin BFGS chose
        assert np.allclose(hybrid.tau[:6], bfgs.tau[:6], atol=1e-4)  # (tau_7 = tau_8 may sit anywhere)
        assert k < hybrid.nit < bfgs.nit
        n = sc.problem.layout.size
        assert hybrid.njev == 1 + hybrid.nit + 2 * n * (hybrid.nit - k)  # 2 dim(z) gradients per exact iteration
    assert SQPOptions().exact_after == 30
    # Never switching, or a switch after the solve has ended, is BFGS to the bit.
    late = solve_sqp(*start, options=SQPOptions(exact_after=bfgs.nit + 1))
    assert np.array_equal(late.z, bfgs.z) and late.nit == bfgs.nit


def test_the_switch_to_the_exact_hessian_also_serves_the_trust_region():
    sc = orbit_problem(2)
    P = sc.problem.with_constraints(*variant("orbit", "goal region").build(sc))
    start = (P, sc.x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(sc.x0))
    bfgs = solve_sqp(*start, options=SQPOptions(exact_after=None))
    hybrid = solve_sqp(*start)
    assert bfgs.success and hybrid.success
    assert hybrid.fun == pytest.approx(bfgs.fun, abs=1e-6)
    assert hybrid.nit < bfgs.nit
    assert hybrid.constraint_violation <= 1e-6


def test_a_difference_point_that_cannot_be_simulated_keeps_the_previous_matrix():
    def f(x, th):
        return np.array([th[0] - x[0]]) if th[0] >= 0.0 else np.array([np.inf])

    b = sqpbmpc.Behavior(f, 1, jac_x=lambda x, th: -np.eye(1), jac_params=lambda x, th: np.eye(1))
    P = sqpbmpc.SwitchedProblem([b, b], lambda x, th, e: 0.5 * (x[0] - 0.5) ** 2, lambda x, e: 0.0, 2.0,
                                params_lower=[0.0], params_upper=[1.0])
    res = solve_sqp(P, [0.0], 0.0, [[0.0], [0.2]], [1.0], options=SQPOptions(hessian="exact"))
    assert "hessian" in res.fallbacks  # theta_0 = 0 - delta cannot be simulated
    assert res.success, res
    ref = solve_sqp(P, [0.0], 0.0, [[0.0], [0.2]], [1.0])
    assert res.fun == pytest.approx(ref.fun, abs=1e-9)


@pytest.mark.parametrize("bad", [dict(hessian="newton"), dict(hessian="BFGS"), dict(hessian=None),
                                 dict(hessian_step=0.0), dict(hessian_step=1.0), dict(hessian_step=np.nan),
                                 dict(hessian_floor=0.0), dict(hessian_floor=1.5), dict(hessian_floor="1e-8"),
                                 dict(exact_after=-1), dict(exact_after=2.5), dict(exact_after="30"),
                                 dict(exact_after=True)])
def test_options_are_validated(bad):
    with pytest.raises(InvalidArgumentError) as info:
        SQPOptions(**bad)
    assert isinstance(info.value, ValueError)
    with pytest.raises(ValueError):
        SQPOptions().replace(**bad)


def test_default_is_bfgs_and_exact_is_a_replace_away():
    assert SQPOptions().hessian == "bfgs"
    assert SQPOptions.for_mpc().exact_after is None  # real-time steps: BFGS throughout
    assert SQPOptions.for_mpc(exact_after=5).exact_after == 5
    assert SQPOptions(exact_after=None).exact_after is None
    opts = SQPOptions().replace(hessian="exact", hessian_step=1e-4, hessian_floor=1e-6)
    assert (opts.hessian, opts.hessian_step, opts.hessian_floor) == ("exact", 1e-4, 1e-6)

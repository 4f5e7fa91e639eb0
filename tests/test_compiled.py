"""The compiled fast path against the plain one: same numbers, same errors, exact gradients."""

from __future__ import annotations

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from sqpbmpc.problems import navigation_problem, orbit_problem  # noqa: E402

import sqpbmpc  # noqa: E402
from sqpbmpc import CompiledModel, ProblemDefinitionError, SimulationError  # noqa: E402
from sqpbmpc.adjoint import rk4_adjoint  # noqa: E402
from sqpbmpc.compiled import _kernels  # noqa: E402
from sqpbmpc.jit import use_compiled  # noqa: E402
from sqpbmpc.simulate import rk4_forward, rk4_forward_batch  # noqa: E402
from sqpbmpc.timing import time_evaluations  # noqa: E402

from .helpers import central_fd, random_plan  # noqa: E402

SPECIALS = [None, "zero", "start", "end"]
RTOL = 1e-12


def _evaluate(P, x0, t0, theta, tau, env):
    x = P.validate_state(x0)
    z = np.concatenate((P.validate_theta(theta), P.validate_tau(tau, t0)))
    return P.evaluate(x, t0, z, env, gradient=True)


def _assert_same(evc, evp):
    assert abs(evc.fun - evp.fun) <= RTOL * max(1.0, abs(evp.fun)), (evc.fun, evp.fun)
    scale = max(1.0, float(np.max(np.abs(evp.grad))))
    assert float(np.max(np.abs(evc.grad - evp.grad))) <= RTOL * scale
    np.testing.assert_allclose(evc.trajectory.x, evp.trajectory.x, rtol=0,
                               atol=RTOL * (1 + np.abs(evp.trajectory.x).max()))
    np.testing.assert_array_equal(evc.trajectory.t, evp.trajectory.t)


def test_kernels_are_the_plain_functions_compiled():
    fwd, adj, batch = _kernels()
    assert fwd.py_func is rk4_forward and adj.py_func is rk4_adjoint and batch.py_func is rk4_forward_batch


def test_small_kernels_compiled_and_interpreted_agree(rng):
    """The projection and the BFGS update give the same numbers compiled and as written."""
    from sqpbmpc.feasible import _project_kernel
    from sqpbmpc.hessian import _FLOORED, _damped_update

    nt, N = 4, 5
    lb, ub = np.array([-1.0, 0.0, -2.0, -np.inf]), np.array([1.0, 0.5, 2.0, np.inf])
    zlb = np.concatenate((lb, np.full(N, 0.1)))
    zub = np.concatenate((ub, np.full(N, 3.0)))
    unordered = 0
    for k in range(200):
        z = rng.normal(scale=2.0, size=nt + N)
        unordered += bool(np.any(np.diff(z[nt:]) < 0))
        snap = np.full(nt + N, 0.05) if k % 2 else np.zeros(0)
        got = _project_kernel(z, zlb, zub, nt, 0.1, 3.0, snap)
        want = _project_kernel.py_func(z, zlb, zub, nt, 0.1, 3.0, snap)
        np.testing.assert_array_equal(got, want)
        assert np.all(np.diff(got[nt:]) >= 0) and np.all(got >= zlb) and np.all(got <= zub)
    assert unordered > 100  # the pooling branch ran

    floored = 0
    for k in range(100):
        M = rng.normal(size=(6, 6))
        B = M @ M.T + 1e-3 * np.eye(6)
        s, y = rng.normal(size=6), rng.normal(size=6)
        if k % 3 == 0:
            y = np.zeros(6)  # no curvature: damping, and repeated updates need the floor
        got, code = _damped_update(B, s, y, 0.2, 1e3)
        want, code_py = _damped_update.py_func(B, s, y, 0.2, 1e3)
        assert code == code_py
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
        floored += bool(code & _FLOORED)
    assert floored > 0


def test_grid_and_gradient_kernels_are_numpys_to_the_bit(rng):
    """The intervals' grid and the assembled gradient: NumPy's numbers, compiled and as written."""
    from sqpbmpc.adjoint import _gradient_vector
    from sqpbmpc.evaluation import _interval_grid

    for k in range(200):
        nt, N = int(rng.integers(0, 5)), int(rng.integers(0, 5))
        z = rng.choice([0.0, -0.0, 0.3, 1.7], nt + N) * rng.uniform(0.5, 1.5, nt + N)
        H, t0 = float(rng.choice([0.0, 2.0, 3.3])), float(rng.choice([-0.0, 0.0, 0.1, 12.3]))
        s = z[nt:]
        edges = np.empty(N + 2)
        edges[0], edges[1:-1], edges[-1] = 0.0, s, H
        want = (edges, edges[1:] - edges[:-1], t0 + edges[:-1])
        gth, gdur = rng.normal(size=nt), rng.choice([0.0, -0.0, 1.0, -2.5], N + 1) * rng.uniform(0.5, 2.0, N + 1)
        if k % 10 == 0 and N:
            gdur[0] = np.inf if k % 20 else np.nan
        gs = gdur[:-1] - gdur[1:]
        plain = (_interval_grid.py_func, _gradient_vector.py_func)
        for fn_grid, fn_grad in ((_interval_grid, _gradient_vector), plain):
            for got, w in zip(fn_grid(z, nt, H, t0), want):
                np.testing.assert_array_equal(got, w)
                np.testing.assert_array_equal(np.signbit(got), np.signbit(w))
            grad, got_gs, finite = fn_grad(gth, gdur)
            np.testing.assert_array_equal(grad, np.concatenate((gth, gs)))
            np.testing.assert_array_equal(np.signbit(got_gs), np.signbit(gs))
            assert finite == bool(np.isfinite(grad).all())


def test_bounds_and_order_violation_is_the_numpy_formula(rng):
    """plan_violation's compiled core against its NumPy formula, compiled and as written."""
    from sqpbmpc.feasible import _bounds_and_order_violation

    for k in range(300):
        p, N = int(rng.integers(0, 5)), int(rng.integers(0, 4))
        flat = rng.uniform(-2.0, 2.0, p)
        lb = np.where(rng.random(p) < 0.3, -np.inf, rng.uniform(-2.0, 0.5, p))
        ub = np.where(rng.random(p) < 0.3, np.inf, rng.uniform(-0.5, 2.0, p))
        t, H, mfi = float(rng.uniform(0.0, 20.0)), 3.0, float(rng.choice([0.0, 0.1]))
        tau = t + np.sort(rng.uniform(-0.5, 3.5, N)) if k % 3 else t + rng.uniform(-0.5, 3.5, N)
        want = max(0.0, float(np.max(lb - flat, initial=0.0)), float(np.max(flat - ub, initial=0.0)))
        if N:
            want = max(want, t + mfi - tau[0], tau[-1] - (t + H), float(np.max(tau[:-1] - tau[1:], initial=0.0)))
        if k % 25 == 0 and p:
            flat[0], want = np.nan, np.inf
        for fn in (_bounds_and_order_violation, _bounds_and_order_violation.py_func):
            got = fn(flat, lb, ub, tau, t + mfi, t + H)
            assert got == want and not np.signbit(got)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4])
def test_orbit_compiled_matches_plain(n, rng):
    sc, sp = orbit_problem(n), orbit_problem(n, compiled=False)
    assert sc.problem.compiled is not None and sp.problem.compiled is None
    for k in range(6):
        theta, tau = random_plan(sp, rng, t0=0.7, special=SPECIALS[k % 4])
        x0 = sc.x0 + rng.normal(size=3)
        evc = _evaluate(sc.problem, x0, 0.7, theta, tau, None)
        evp = _evaluate(sp.problem, x0, 0.7, theta, tau, None)
        _assert_same(evc, evp)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("env_name", ["forest", "zigzag"])
def test_navigation_compiled_matches_plain(env_name, n, rng):
    sc, sp = navigation_problem(env_name, n), navigation_problem(env_name, n, compiled=False)
    for k in range(6):
        x0 = np.array([rng.uniform(0, 8), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        sck = type(sp)(**{**sp.__dict__, "x0": x0})
        scan = sc.sense(x0)
        theta, tau = random_plan(sck, rng, special=SPECIALS[k % 4], env=scan)
        for env in (scan, np.zeros((0, 2)), None):
            _assert_same(_evaluate(sc.problem, x0, 0.0, theta, tau, env),
                         _evaluate(sp.problem, x0, 0.0, theta, tau, env))


@pytest.mark.parametrize("name", ["orbit", "navigation"])
def test_model_functions_agree_with_python_objects(name, rng):
    """rhs and jac against the Behavior and RunningCost objects at random points."""
    sc = orbit_problem(1) if name == "orbit" else navigation_problem("forest", 1)
    P = sc.problem
    model = P.compiled
    lb = np.where(np.isfinite(P.params_lower), P.params_lower, -2.0)
    ub = np.where(np.isfinite(P.params_upper), P.params_upper, 2.0)
    for _ in range(50):
        x = rng.uniform(-5, 5, size=3)
        th = rng.uniform(lb, ub)[:2 if name == "navigation" else 4]
        env = rng.uniform(-5, 5, size=(rng.integers(0, 17), 2))
        b, c = P.behaviors[0], P.running_costs[0]
        f, L = model.rhs_values(0, x, th, env)
        fx, fp, lx, lp = model.jac_values(0, x, th, env)
        for got, want in ((f, b.dynamics(x, th)), (L, c.fun(x, th, env)), (fx, b.jac_x(x, th)),
                          (fp, b.jac_params(x, th)), (lx, c.grad_x(x, th, env)), (lp, c.grad_params(x, th, env))):
            want = np.asarray(want, dtype=float)
            np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("name", ["orbit", "navigation"])
def test_compiled_gradient_matches_fd(name, rng):
    sc = orbit_problem(2) if name == "orbit" else navigation_problem("forest", 2, x0=(2.0, 0.1, 0.2))
    P, lay = sc.problem, sc.problem.layout
    env = sc.sense(sc.x0)
    assert P.compiled.env_array(env) is not None
    for k in range(4):
        theta, tau = random_plan(sc, rng, special=SPECIALS[k], env=env)
        z = np.concatenate((lay.pack_theta(theta), tau))
        ev = P.evaluate(sc.x0, 0.0, z, env, gradient=True)
        s = z[lay.tau_slice]
        lower = np.concatenate((np.full(lay.n_theta, -np.inf), np.r_[0.0, s[:-1]]))
        upper = np.concatenate((np.full(lay.n_theta, np.inf), np.r_[s[1:], P.horizon]))
        fd = central_fd(lambda w: P.evaluate(sc.x0, 0.0, w, env).fun, z, lower=lower, upper=upper)
        assert np.max(np.abs(ev.grad - fd)) <= 1e-6 * max(1.0, np.max(np.abs(fd)))


# ------------------------------------------------------------------ a small custom model
@pytest.fixture(scope="module")
def blowup():
    """calm (dx/dt = -x) then cubic (dx/dt = theta x^3); L is NaN for theta < 0. Python and compiled."""

    @numba.njit(error_model="numpy")
    def rhs(i, x, th, env):
        f = np.empty(1)
        f[0] = -x[0] if i == 0 else th[0] * x[0] ** 3
        return f, (np.nan if th[0] < 0.0 else 0.0)

    @numba.njit(error_model="numpy")
    def jac(i, x, th, env):
        fx = np.empty((1, 1))
        fp = np.empty((1, 1))
        fx[0, 0] = -1.0 if i == 0 else 3.0 * th[0] * x[0] ** 2
        fp[0, 0] = 0.0 if i == 0 else x[0] ** 3
        return fx, fp, np.zeros(1), np.zeros(1)

    model = CompiledModel(rhs, jac, name="blow-up")
    calm = sqpbmpc.Behavior(lambda x, th: -x, 1, jac_x=lambda x, th: -np.eye(1),
                            jac_params=lambda x, th: np.zeros((1, 1)), name="calm")
    cubic = sqpbmpc.Behavior(lambda x, th: th[0] * x**3, 1, jac_x=lambda x, th: np.array([[3 * th[0] * x[0] ** 2]]),
                             jac_params=lambda x, th: np.array([[x[0] ** 3]]), name="cubic")
    cost = sqpbmpc.RunningCost(lambda x, th, e: float("nan") if th[0] < 0 else 0.0,
                               lambda x, th, e: np.zeros(1), lambda x, th, e: np.zeros(1))

    def build(compiled, behaviors=(calm, cubic)):
        return sqpbmpc.SwitchedProblem(list(behaviors), cost, lambda x, e: float(x @ x), 4.0,
                                       steps_per_interval=40, compiled=model if compiled else None)

    return model, build, calm, cubic


@pytest.mark.parametrize("plan", [([[1.0], [50.0]], [1.0]), ([[-1.0], [1.0]], [1.0]), ([[1.0], [-1.0]], [2.0])])
def test_compiled_simulation_error_matches_plain(blowup, plan):
    _, build, _, _ = blowup
    theta, tau = plan
    errors = []
    for compiled in (False, True):
        P = build(compiled)
        for call in (P.cost, P.gradient):
            with pytest.raises(SimulationError) as info:
                call([1.0], 0.0, theta, tau)
            errors.append((str(info.value), info.value.interval, info.value.time))
    assert all(e == errors[0] for e in errors), errors
    assert "interval" in errors[0][0]


def test_compiled_custom_model_matches_plain(blowup, rng):
    _, build, _, _ = blowup
    Pc, Pp = build(True), build(False)
    for _ in range(5):
        theta = [[rng.uniform(0, 1)], [rng.uniform(0, 0.2)]]
        tau = [rng.uniform(0, 4)]
        _assert_same(_evaluate(Pc, [0.8], 0.0, theta, tau, None), _evaluate(Pp, [0.8], 0.0, theta, tau, None))


def test_returning_and_in_place_models_give_the_same_numbers(blowup, rng):
    """The two forms of the model contract drive the same kernels: identical evaluations."""
    model, build, calm, cubic = blowup

    @numba.njit(error_model="numpy")
    def rhs(i, x, th, env, f):
        f[0] = -x[0] if i == 0 else th[0] * x[0] ** 3
        return np.nan if th[0] < 0.0 else 0.0

    @numba.njit(error_model="numpy")
    def jac(i, x, th, env, fx, fp, lx, lp):  # lx, lp stay as handed over: zero
        fx[0, 0] = -1.0 if i == 0 else 3.0 * th[0] * x[0] ** 2
        fp[0, 0] = 0.0 if i == 0 else x[0] ** 3

    in_place = CompiledModel(rhs, jac, name="blow-up, in place", in_place=True)
    assert in_place.in_place and not model.in_place
    Pr = build(True)
    Pi = sqpbmpc.SwitchedProblem([calm, cubic], Pr.running_costs[0], Pr.terminal_cost, 4.0, steps_per_interval=40,
                                 compiled=in_place)
    for _ in range(5):
        theta = [[rng.uniform(0, 1)], [rng.uniform(0, 0.2)]]
        tau = [rng.uniform(0, 4)]
        er, ei = (_evaluate(P, [0.8], 0.0, theta, tau, None) for P in (Pr, Pi))
        assert er.fun == ei.fun
        np.testing.assert_array_equal(er.grad, ei.grad)
    x, th = np.array([0.7]), np.array([0.3])
    for got, want in zip(in_place.jac_values(1, x, th, model.empty_env), model.jac_values(1, x, th, model.empty_env)):
        np.testing.assert_array_equal(got, want)


def test_model_declared_in_the_wrong_form_is_rejected(blowup):
    """Returning functions declared in place (or the reverse) fail at the model check, not in a kernel."""
    model = blowup[0]
    wrong = CompiledModel(model.rhs, model.jac, name="declared in place", in_place=True)
    P = build_like(blowup, wrong)
    with pytest.raises(ProblemDefinitionError, match="declared in place"):
        P.cost([0.8], 0.0, [[1.0], [0.1]], [1.0])


def build_like(blowup, model):
    _, build, calm, cubic = blowup
    P = build(False)
    return sqpbmpc.SwitchedProblem([calm, cubic], P.running_costs[0], P.terminal_cost, 4.0, steps_per_interval=40,
                                   compiled=model)


def test_model_that_disagrees_is_rejected(blowup):
    _, build, calm, cubic = blowup
    wrong = sqpbmpc.Behavior(lambda x, th: -2.0 * x, 1, name="too fast")
    P = build(True, behaviors=(wrong, cubic))
    with pytest.raises(ProblemDefinitionError, match="disagrees with the problem's f on interval 0"):
        P.cost([1.0], 0.0, [[1.0], [1.0]], [1.0])


def test_model_with_wrong_shapes_is_rejected(blowup):
    _, _, calm, _ = blowup

    @numba.njit
    def rhs(i, x, th, env):
        return np.zeros(2), 0.0

    @numba.njit
    def jac(i, x, th, env):
        return np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1)

    P = sqpbmpc.SwitchedProblem([calm], lambda x, th, e: 0.0, lambda x, e: 0.0, 1.0,
                                compiled=CompiledModel(rhs, jac))
    with pytest.raises(ProblemDefinitionError, match=r"f of shape \(2,\)"):
        P.cost([1.0], 0.0, [[1.0]], [])


def test_compiled_model_arguments_are_checked(blowup):
    model, _, calm, _ = blowup
    with pytest.raises(ProblemDefinitionError, match="numba-jitted"):
        CompiledModel(lambda i, x, th, env: (x, 0.0), model.jac)
    with pytest.raises(ProblemDefinitionError, match="CompiledModel"):
        sqpbmpc.SwitchedProblem([calm], lambda x, th, e: 0.0, lambda x, e: 0.0, 1.0, compiled=object())
    with pytest.raises(ProblemDefinitionError, match="True, False or None"):
        use_compiled("yes")
    assert use_compiled(None) and use_compiled(True) and not use_compiled(False)


def test_env_that_is_not_an_array_takes_the_plain_path(rng):
    sc = navigation_problem("forest", 1)
    model = sc.problem.compiled
    scan = sc.sense(np.array([2.0, 0.0, 0.0]))
    assert scan.shape[0] > 0
    assert model.env_array(None).shape == (0, 2)
    assert model.env_array(scan.tolist()) is None and model.env_array(scan.ravel()) is None
    np.testing.assert_array_equal(model.env_array(scan.astype(np.float32)), scan.astype(np.float32))
    theta, tau = random_plan(sc, rng, env=scan)
    J_array = sc.problem.cost(sc.x0, 0.0, theta, tau, scan)
    J_list = sc.problem.cost(sc.x0, 0.0, theta, tau, scan.tolist())
    assert J_list == pytest.approx(J_array, rel=RTOL)


def test_time_evaluations_reports_both_paths():
    for compiled in (True, False):
        sc = orbit_problem(1, compiled=compiled, steps_per_interval=5)
        r = time_evaluations(sc.problem, sc.x0, 0.0, sc.theta0, sc.initial_tau(), repeat=2, min_time=0.0)
        assert r["compiled"] is compiled
        assert r["cost_s"] > 0 and r["gradient_s"] > 0 and r["first_call_s"] > 0
        assert r["gradient_over_cost"] == pytest.approx(r["gradient_s"] / r["cost_s"])
        assert r["forward_s"] > 0 and r["backward_s"] > 0 and r["number"] >= 1

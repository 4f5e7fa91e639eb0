"""The QP subproblem against an independent reference, on every backend, and the exact projection."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import minimize, nnls
from sqpbmpc.problems import navigation_problem, orbit_problem

import sqpbmpc
from sqpbmpc.qp import QPSubproblem, available_qp_solvers

BACKENDS = available_qp_solvers()
#: Backends that solve to machine precision (active-set methods).
EXACT = {"daqp", "quadprog"}


# --------------------------------------------------------------------------- reference QP
def reference_qp(P, q, G, h, lo, hi):
    r"""``min 1/2 x^T P x + q^T x`` s.t. ``G x >= h``, ``lo <= x <= hi``, independently of the library.

    SLSQP, then polished to machine precision on the constraints it found
    active (the KKT system of that equality-constrained QP), then certified: the
    polished point is feasible and stationary with non-negative multipliers
    (computed by NNLS), which for a convex QP proves it is the minimizer (the
    certificate, not SLSQP's own accuracy, is what the reference rests on).
    """
    n = q.size
    eye = np.eye(n)
    flo, fhi = np.isfinite(lo), np.isfinite(hi)
    C = np.vstack([G.reshape(-1, n), eye[flo], -eye[fhi]])
    c = np.concatenate([h.reshape(-1), lo[flo], -hi[fhi]])
    res = minimize(lambda x: 0.5 * x @ P @ x + q @ x, np.clip(np.zeros(n), lo, hi), jac=lambda x: P @ x + q,
                   method="SLSQP", constraints=[{"type": "ineq", "fun": lambda x: C @ x - c, "jac": lambda x: C}],
                   options=dict(ftol=1e-15, maxiter=2000))
    x = res.x
    act = np.abs(C @ x - c) <= 1e-7 * (1.0 + np.abs(c))
    Ca, ca = C[act], c[act]
    m = Ca.shape[0]
    K = np.block([[P, -Ca.T], [Ca, np.zeros((m, m))]])
    xp = np.linalg.lstsq(K, np.concatenate((-q, ca)), rcond=None)[0][:n]
    tol = 1e-11 * (1.0 + np.abs(c))
    assert np.all(C @ xp - c >= -tol), "reference: polished point infeasible"
    grad = P @ xp + q
    tight = np.abs(C @ xp - c) <= tol
    if tight.any():
        resid = nnls(C[tight].T, grad)[1]
    else:
        resid = np.linalg.norm(grad)
    assert resid <= 1e-9 * (1.0 + np.linalg.norm(grad)), "reference: KKT certificate failed"
    return xp


def spd(rng, n, lo=0.5, hi=5.0):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * rng.uniform(lo, hi, n)) @ Q.T


# --------------------------------------------------------------------------- test problems
ROW = (np.array([[1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]]), np.array([1.5]))  # theta_0[0] + theta_1[0] <= 1.5
DWELL = (0.2, 0.1, 0.3)  # between switches, first, last


def small_problem(dwell=None, row=None):
    """Three intervals with 2, 1 and 2 parameters: bounded, unbounded and pinned (equal bounds) ones."""
    constraints = []
    if dwell is not None:
        constraints.append(sqpbmpc.dwell_time(dwell[0], first=dwell[1], last=dwell[2]))
    if row is not None:
        constraints.append(sqpbmpc.linear_constraint(*row))
    b2 = sqpbmpc.Behavior(lambda x, th: th[0] * x + th[1], 2)
    b1 = sqpbmpc.Behavior(lambda x, th: -th[0] * x, 1)
    return sqpbmpc.SwitchedProblem([b2, b1, b2], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 2.0,
                                   params_lower=[[-1.0, -np.inf], [0.0], [-2.0, 0.5]],
                                   params_upper=[[1.0, np.inf], [3.0], [2.0, 0.5]], constraints=constraints)


def qp_data(problem, min_first, z, max_step=1e4, dwell=None, row=None):
    """The step QP at ``z`` written out from its definition: bounds, ordering, dwell times, rows ``A z <= b``."""
    lay = problem.layout
    nt, N, H = lay.n_theta, lay.n_switches, problem.horizon
    gaps = np.zeros(N + 1)
    if dwell is not None:
        gaps[:] = dwell[0]
        gaps[0], gaps[-1] = dwell[1], dwell[2]
    gaps[0] = max(gaps[0], min_first)
    n = lay.size
    rows, rhs = [], []
    s = z[nt:]
    if N:
        e = np.zeros(n)
        e[nt] = 1.0
        rows.append(e)
        rhs.append(gaps[0] - s[0])  # s_1 + d >= delta_0
        for k in range(N - 1):
            e = np.zeros(n)
            e[nt + k + 1], e[nt + k] = 1.0, -1.0
            rows.append(e)
            rhs.append(gaps[k + 1] - (s[k + 1] - s[k]))
        e = np.zeros(n)
        e[-1] = -1.0
        rows.append(e)
        rhs.append(gaps[-1] - (H - s[-1]))  # H - s_N - d >= delta_N
    if row is not None:
        for a, bj in zip(*row):
            rows.append(-a)
            rhs.append(a @ z - bj)  # a (z + d) <= b
    lo = np.concatenate((problem.params_lower - z[:nt], np.full(N, -np.inf)))
    hi = np.concatenate((problem.params_upper - z[:nt], np.full(N, np.inf)))
    lo, hi = np.maximum(lo, -max_step), np.minimum(hi, max_step)
    return np.array(rows).reshape(-1, n), np.array(rhs), lo, hi


def violation_of(problem, min_first, z, d, **extra):
    G, h, lo, hi = qp_data(problem, min_first, z, **extra)
    return max(0.0, float(np.max(h - G @ d, initial=0.0)), float(np.max(lo - d)), float(np.max(d - hi)))


def start_point(problem, min_first, rng):
    fs = problem.feasible_set(min_first)
    lb = np.where(np.isfinite(problem.params_lower), problem.params_lower, -3.0)
    ub = np.where(np.isfinite(problem.params_upper), problem.params_upper, 3.0)
    s = np.sort(rng.uniform(0.0, problem.horizon, problem.n_switches))
    z = fs.project(np.concatenate((rng.uniform(lb, ub), s)))
    assert fs.contains(z)
    return z


def solve(problem, min_first, B, g, z, solver):
    fs = problem.feasible_set(min_first)
    cons = problem.constraints
    qp = QPSubproblem.on(fs, cons.A, cons.row_lower, cons.row_upper)
    return qp.solve(B, g, z, solver, None, sqpbmpc.tolerance_options(solver, 1e-10))


#: name: (problem, first-interval minimum, the constraints as the reference writes them)
CASES = {
    "small": (lambda: small_problem(), 0.0, {}),
    "small+dwell+row": (lambda: small_problem(DWELL, ROW), 0.05, dict(dwell=DWELL, row=ROW)),
    "navigation": (lambda: navigation_problem("forest", 3).problem, 0.1, {}),
    "orbit": (lambda: orbit_problem(2).problem, 0.1, {}),
}


# --------------------------------------------------------------------------- the step QP
@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.parametrize("case", list(CASES))
def test_step_matches_an_independent_reference(case, solver, rng):
    make, min_first, extra = CASES[case]
    P = make()
    n = P.layout.size
    active = 0
    for _ in range(4):
        z = start_point(P, min_first, rng)
        B = spd(rng, n)
        g = 3.0 * rng.normal(size=n)  # large enough that bounds and the ordering become active
        step = solve(P, min_first, B, g, z, solver)
        assert step.found and step.error == "" and step.solver == solver, step.error
        ref = reference_qp(B, g, *qp_data(P, min_first, z, **extra))
        np.testing.assert_allclose(step.d, ref, rtol=0, atol=1e-6 * max(1.0, np.abs(ref).max()))
        # z + d meets the ordering, the dwell times, the bounds and the rows (to the backend's tolerance) ...
        assert violation_of(P, min_first, z, step.d, **extra) <= 1e-7
        assert 0.0 <= step.violation <= 1e-7
        # ... and the exact projection then moves it by no more than that.
        fs = P.feasible_set(min_first)
        w = fs.project(z + step.d)
        assert fs.contains(w) and np.abs(w - (z + step.d)).max() <= 1e-7
        G, h, lo, hi = qp_data(P, min_first, z, **extra)
        active += int(np.sum(np.abs(G @ ref - h) < 1e-9) + np.sum(np.abs(ref - lo) < 1e-9)
                      + np.sum(np.abs(ref - hi) < 1e-9))
    assert active >= 4  # the draws do exercise the constraints


@pytest.mark.parametrize("solver", BACKENDS)
def test_interior_step_is_the_newton_step(solver, rng):
    P = navigation_problem("forest", 3).problem
    n = P.layout.size
    theta = np.tile([0.75, 0.0], 4)  # the middle of the bounds
    z = np.concatenate((theta, [0.6, 1.4, 2.2]))
    for _ in range(3):
        B = spd(rng, n)
        d_newton = rng.uniform(-0.05, 0.05, n)  # far inside every constraint
        g = -B @ d_newton
        step = solve(P, 0.1, B, g, z, solver)
        assert step.found
        newton = -np.linalg.solve(B, g)
        tol = 1e-12 if solver in EXACT else 1e-6
        np.testing.assert_allclose(step.d, newton, rtol=0, atol=tol)
        assert violation_of(P, 0.1, z, step.d) == 0.0 and step.violation <= 0.0


@pytest.mark.parametrize("solver", BACKENDS)
def test_diagonal_hessian_with_bounds_only_is_the_clipped_newton_step(solver, rng):
    """One switch time (no ordering rows): the QP separates, d_j = clip(-g_j / B_jj, lo_j, hi_j)."""
    P = small_problem()
    P1 = sqpbmpc.SwitchedProblem(P.behaviors[:2], lambda x, th, e: 0.0, lambda x, e: 0.0, 2.0,
                                 params_lower=P.params_lower[:3], params_upper=P.params_upper[:3])
    n = P1.layout.size
    for _ in range(5):
        z = start_point(P1, 0.1, rng)
        Bd = rng.uniform(0.5, 4.0, n)
        g = 4.0 * rng.normal(size=n)
        lo = np.concatenate((P1.params_lower - z[:3], [0.1 - z[3]]))
        hi = np.concatenate((P1.params_upper - z[:3], [2.0 - z[3]]))
        expected = np.clip(-g / Bd, np.maximum(lo, -1e4), np.minimum(hi, 1e4))
        step = solve(P1, 0.1, np.diag(Bd), g, z, solver)
        assert step.found
        tol = 1e-12 if solver in EXACT else 1e-6
        np.testing.assert_allclose(step.d, expected, rtol=0, atol=tol * max(1.0, np.abs(expected).max()))


def test_unbounded_parameters_are_limited_by_max_step():
    P = small_problem()
    fs = P.feasible_set(0.0)
    z = fs.project(np.array([0.0, 0.0, 1.0, 0.0, 0.5, 0.5, 1.5]))
    qp = QPSubproblem(fs, max_step=2.0)
    g = np.zeros(7)
    g[1] = -100.0  # theta_0[1] is unbounded: the Newton step is +100
    step = qp.solve(np.eye(7), g, z, "daqp", None, {})
    assert step.found and step.d[1] == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize("penalty", [1e3, 0.3, 1e-3])
def test_elastic_nonlinear_row(penalty, rng):
    """h(z) + J d <= v, v >= 0, cost + penalty v + eps/2 v^2: against the reference QP over (d, v)."""
    P = small_problem()
    fs = P.feasible_set(0.0)
    z = fs.project(np.array([0.2, 0.0, 1.0, 0.0, 0.5, 0.5, 1.5]))
    n = 7
    B = spd(rng, n)
    g = rng.normal(size=n)
    g[0] = -1.0  # the cost alone wants theta_0[0] up, the constraint wants it down
    J = np.zeros((1, n))
    J[0, 0] = 1.0
    hval = np.array([0.5])  # d_0 <= -0.5 + v; reachable, since d_0 >= -1.2
    qp = QPSubproblem.on(fs, n_nonlinear=1)
    step = qp.solve(B, g, z, "daqp", None, {}, h_nl=hval, J_nl=J, penalty=penalty)
    assert step.found and step.slack is not None and step.slack.shape == (1,)
    G, h, lo, hi = qp_data(P, 0.0, z)
    eps = 1e-6 * max(1.0, np.diag(B).max())
    Pv = np.block([[B, np.zeros((n, 1))], [np.zeros((1, n)), np.full((1, 1), eps)]])
    Gv = np.block([[G, np.zeros((G.shape[0], 1))], [-J, np.ones((1, 1))]])
    ref = reference_qp(Pv, np.concatenate((g, [penalty])), Gv, np.concatenate((h, hval)),
                       np.concatenate((lo, [0.0])), np.concatenate((hi, [np.inf])))
    np.testing.assert_allclose(np.concatenate((step.d, step.slack)), ref, rtol=0, atol=1e-8)
    if penalty >= 1e3:  # exact penalty: the reachable constraint is met with no slack
        assert step.slack[0] == pytest.approx(0.0, abs=1e-10) and hval[0] + step.d[0] <= 1e-10
    else:  # too cheap to meet: the slack takes part of it
        assert step.slack[0] > 1e-3


def test_failing_backends_are_reported_not_raised():
    P = small_problem()
    fs = P.feasible_set(0.0)
    z = fs.project(np.array([0.0, 0.0, 1.0, 0.0, 0.5, 0.5, 1.5]))
    qp = QPSubproblem.on(fs)

    def explode(problem):
        raise RuntimeError("backend down")

    def misshapen(problem):
        return type("Sol", (), {"x": np.zeros(3), "found": True})()

    def no_solution(problem):
        return type("Sol", (), {"x": None, "found": False})()

    def disordered(problem):
        x = np.zeros(7)
        x[5] = z[6] - z[5] + 0.3  # s_1 + d_5 = s_2 + 0.3: the switch times out of order by 0.3
        x[2] = 3.0 - z[2] + 0.2  # theta_1[0] + d_2 = 3.2, above its bound 3 by 0.2
        return type("Sol", (), {"x": x, "found": True})()

    for backend, msg in ((explode, "RuntimeError: backend down"), (misshapen, "misshapen"),
                         (no_solution, "no solution")):
        step = qp.solve(np.eye(7), np.ones(7), z, backend.__name__, backend, {})
        assert not step.found and step.d is None and msg in step.error
    # A point that breaks the QP's constraints is returned as it is, with its violation measured.
    bad = qp.solve(np.eye(7), np.ones(7), z, "disordered", disordered, {})
    assert bad.found and bad.violation == pytest.approx(0.3, abs=1e-12)
    assert violation_of(P, 0.0, z, bad.d) == pytest.approx(0.3, abs=1e-12)
    # A callable backend that works is used as it is.
    ok = qp.solve(np.eye(7), np.ones(7), z, "mine", lambda prob: qpsolvers.solve_problem(prob, solver="daqp"), {})
    ref = qp.solve(np.eye(7), np.ones(7), z, "daqp", None, {})
    assert ok.found and np.array_equal(ok.d, ref.d)


def test_subproblem_is_cached_per_feasible_set_and_rows():
    P = small_problem(row=ROW)
    cons = P.constraints
    fs = P.feasible_set(0.1)
    a = QPSubproblem.on(fs, cons.A, cons.row_lower, cons.row_upper)
    assert isinstance(a, QPSubproblem)
    assert QPSubproblem.on(fs, cons.A, cons.row_lower, cons.row_upper) is a
    assert P.feasible_set(0.1) is fs  # the problem shares its feasible set, so the SQP's calls share the QP
    assert QPSubproblem.on(P.feasible_set(0.1), cons.A, cons.row_lower, cons.row_upper) is a
    # Other rows, another number of nonlinear rows, another step limit or another set: another subproblem.
    assert QPSubproblem.on(fs) is not a
    assert QPSubproblem.on(fs) is QPSubproblem.on(fs)
    assert QPSubproblem.on(fs, cons.A, cons.row_lower, cons.row_upper, n_nonlinear=1) is not a
    assert QPSubproblem.on(fs, cons.A, cons.row_lower, cons.row_upper, max_step=5.0) is not a
    other = P.feasible_set(0.2)
    assert other is not fs
    b = QPSubproblem.on(other, cons.A, cons.row_lower, cons.row_upper)
    assert b is not a and b.fs is other
    # Equal but distinct row arrays are not mistaken for the cached ones' identity: same answers anyway.
    c = QPSubproblem.on(fs, cons.A.copy(), cons.row_lower.copy(), cons.row_upper.copy())
    z = fs.project(np.array([0.0, 0.0, 1.0, 0.0, 0.5, 0.5, 1.5]))
    B, g = np.eye(7), np.ones(7)
    np.testing.assert_array_equal(c.solve(B, g, z, "daqp", None, {}).d, a.solve(B, g, z, "daqp", None, {}).d)


# --------------------------------------------------------------------------- the exact projection
PROJECTION_CASES = {
    "navigation": (lambda: navigation_problem("forest", 4).problem, 0.1, {}),
    "orbit": (lambda: orbit_problem(3).problem, 0.0, {}),
    "small+dwell": (lambda: small_problem(DWELL), 0.15, dict(dwell=DWELL)),
}
#: With dwell times the set shifts the switch times by the cumulative gaps and back, which rounds: exactness
#: comes from returning feasible points unchanged and from every result passing ``contains``.
EXACT_CASES = list(PROJECTION_CASES)


def reference_projection(problem, min_first, w, **extra):
    n = w.size
    G, h, lo, hi = qp_data(problem, min_first, np.zeros(n), max_step=np.inf, **extra)
    return reference_qp(np.eye(n), -w, G, h, lo, hi)


def outside_points(P, rng, count=40):
    """Points outside the box, with switch times out of order and out of the horizon."""
    n, nt = P.layout.size, P.layout.n_theta
    lb = np.where(np.isfinite(P.params_lower), P.params_lower, -2.0)
    ub = np.where(np.isfinite(P.params_upper), P.params_upper, 2.0)
    for k in range(count):
        w = np.concatenate((rng.uniform(lb - 1.0, ub + 1.0), rng.uniform(-1.0, P.horizon + 1.0, n - nt)))
        if k % 4 == 0:
            w[nt:] = np.sort(w[nt:])[::-1]  # fully reversed: one pool
        yield w


def feasible_points(P, min_first, rng, count=60, **extra):
    """Random points that meet every constraint as the reference writes them (exactly)."""
    G, h, lo, hi = qp_data(P, min_first, np.zeros(P.layout.size), max_step=np.inf, **extra)
    lb = np.where(np.isfinite(P.params_lower), P.params_lower, -5.0)
    ub = np.where(np.isfinite(P.params_upper), P.params_upper, 5.0)
    out = []
    for _ in range(count):
        z = np.concatenate((rng.uniform(lb, ub), np.sort(rng.uniform(0.0, P.horizon, P.n_switches))))
        if np.all(G @ z >= h) and np.all(z >= lo) and np.all(z <= hi):
            out.append(z)
    assert len(out) >= 10
    return out


@pytest.mark.parametrize("case", list(PROJECTION_CASES))
def test_projection_is_feasible_and_the_euclidean_projection(case, rng):
    make, min_first, extra = PROJECTION_CASES[case]
    P = make()
    fs = P.feasible_set(min_first)
    G, h, lo, hi = qp_data(P, min_first, np.zeros(P.layout.size), max_step=np.inf, **extra)
    moved = 0
    for w in outside_points(P, rng):
        p = fs.project(w)
        assert fs.contains(p)
        assert np.all(G @ p >= h) and np.all(p >= lo) and np.all(p <= hi)  # exactly, no tolerance
        np.testing.assert_allclose(p, reference_projection(P, min_first, w, **extra), rtol=0, atol=1e-9)
        moved += int(np.any(p[P.layout.tau_slice] != w[P.layout.tau_slice]))
    assert moved >= 20  # the switch times did need projecting


@pytest.mark.parametrize("case", EXACT_CASES)
def test_projection_is_idempotent(case, rng):
    make, min_first, _ = PROJECTION_CASES[case]
    P = make()
    fs = P.feasible_set(min_first)
    for w in outside_points(P, rng, 200):
        p = fs.project(w)
        np.testing.assert_array_equal(fs.project(p), p)


@pytest.mark.parametrize("case", EXACT_CASES)
def test_projection_leaves_feasible_points_unchanged(case, rng):
    make, min_first, extra = PROJECTION_CASES[case]
    P = make()
    fs = P.feasible_set(min_first)
    for z in feasible_points(P, min_first, rng, **extra):
        assert fs.contains(z)
        np.testing.assert_array_equal(fs.project(z), z)
    # A point on the boundary: parameters at their lower bounds, switch times pooled at the first minimum.
    z = fs.project(np.concatenate((P.params_lower.copy(), np.full(P.n_switches, -1.0))))
    np.testing.assert_array_equal(z[:P.layout.n_theta], P.params_lower)
    np.testing.assert_array_equal(fs.project(z), z)


def test_projection_with_dwell_times_is_an_exact_fixed_point(rng):
    """Shifting by the cumulative gaps and back rounds; the results still pass contains and are fixed points."""
    P = small_problem(DWELL)
    fs = P.feasible_set(0.15)
    pts = list(outside_points(P, rng, 200)) + feasible_points(P, 0.15, rng, dwell=DWELL)
    shifted_back = 0
    for w in pts:
        p = fs.project(w)
        assert fs.contains(p)
        np.testing.assert_array_equal(fs.project(p), p)
        u = p[fs.n_theta:] - fs.offsets
        shifted_back += int(np.any(u + fs.offsets != p[fs.n_theta:]))
    assert shifted_back > 0  # the rounding the exact path has to avoid does occur on these points


def _shared_dwell_problem():
    """Three intervals share their first parameter (different bounds: the group takes their intersection)."""
    b = sqpbmpc.Behavior(lambda x, th: th[0] * x + th[1], 2)
    return sqpbmpc.SwitchedProblem([b, b, b], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 2.0,
                                   params_lower=[[-1.0, -3.0], [-0.5, -3.0], [-2.0, -3.0]],
                                   params_upper=[[1.0, 3.0], [2.0, 3.0], [2.0, 3.0]],
                                   constraints=[sqpbmpc.shared(0), sqpbmpc.dwell_time(0.3, first=0.1)])


@pytest.mark.parametrize("snap", [0.0, 1e-3, "per-component"])
def test_projection_with_groups_and_dwell_times_passes_contains_and_is_idempotent(snap, rng):
    P = _shared_dwell_problem()
    fs = P.feasible_set(0.0)
    assert fs.groups and fs.shifted
    n = P.layout.size
    if snap == "per-component":  # group members with different tolerances still come out equal
        snap = rng.uniform(1e-4, 1e-1, n)
    for _ in range(200):
        w = np.concatenate((rng.uniform(-3.0, 3.0, P.layout.n_theta), rng.uniform(-0.5, 2.5, P.n_switches)))
        p = fs.project(w, snap)
        assert fs.contains(p)
        np.testing.assert_array_equal(fs.project(p), p)
    # Feasible points whose group holds a value that averaging rounds ((x + x + x) / 3 != x for some x):
    # returned unchanged, as copies.
    z = fs.project(np.array([0.1, 0.0, 0.1, 0.0, 0.1, 0.0, 0.4, 1.2]))
    rounded = 0
    for x in rng.uniform(-0.5, 1.0, 50):
        z[[0, 2, 4]] = x
        rounded += int(np.array([x, x, x]).mean() != x)
        q = fs.project(z)
        assert q is not z
        np.testing.assert_array_equal(q, z)
    assert rounded > 0


@pytest.mark.parametrize("groups, gaps", [((), None), (([0, 1],), None), ((), [0.0, 0.2, 0.1])])
def test_projecting_rows_is_projecting_each_row(groups, gaps):
    """project_rows: row b is project(Z[b]) to the bit, on the plain set, with a group and with dwell times."""
    from sqpbmpc.feasible import FeasibleSet

    fs = FeasibleSet(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 2.0, 0.5]), 2, 0.05, 2.0, groups=groups,
                     min_lengths=None if gaps is None else np.array(gaps))
    Z = np.random.default_rng(3).normal(scale=1.5, size=(40, 5))
    got = fs.project_rows(Z)
    assert got.shape == Z.shape and not np.shares_memory(got, Z)
    for z, row in zip(Z, got):
        np.testing.assert_array_equal(row, fs.project(z))
        assert fs.contains(row)
    assert fs.project_rows(np.zeros((0, 5))).shape == (0, 5)


def test_step_data_and_violation_are_numpys_to_the_bit():
    """The compiled right-hand side and violation give NumPy's numbers, signed zeros included."""
    from sqpbmpc.qp import _simple_violation, _step_data

    rng = np.random.default_rng(11)
    for _ in range(300):
        nt, N = int(rng.integers(0, 6)), int(rng.integers(0, 4))
        n = nt + N
        z = rng.choice([0.0, -0.0, 1.0, 2.5, -3.0], n) * rng.uniform(0.5, 1.5, n)
        z[nt:] = np.sort(z[nt:]) if rng.random() < 0.7 else z[nt:]
        gaps = rng.choice([0.0, -0.0, 0.1, 1.0], max(N - 1, 0))
        dlb = np.where(rng.random(n) < 0.2, -np.inf, z - rng.choice([0.0, 1.0, 1e5], n))
        dub = np.where(rng.random(n) < 0.2, np.inf, z + rng.choice([0.0, -0.0, 1.0, 1e5], n))
        radius = np.zeros(0) if rng.random() < 0.5 else rng.uniform(0.0, 2.0, n)
        s = z[nt:]
        want_h = s[1:] - s[:-1] - gaps
        want_lo = np.minimum(np.maximum(dlb - z, -1e4), 0.0)
        want_hi = np.maximum(np.minimum(dub - z, 1e4), 0.0)
        if radius.size:
            want_lo, want_hi = np.maximum(want_lo, -radius), np.minimum(want_hi, radius)
        got = _step_data(z, nt, gaps, dlb, dub, 1e4, radius)
        plain = _step_data.py_func(z, nt, gaps, dlb, dub, 1e4, radius)  # what runs without numba
        for out in (got, plain):
            for a, want in zip(out, (want_h, want_lo, want_hi)):
                np.testing.assert_array_equal(a, want)
                np.testing.assert_array_equal(np.signbit(a), np.signbit(want))
        # The QP point: a step that ties, crosses or meets the order rows, with zeros of both signs.
        x = rng.choice([0.0, -0.0, 1.0, -1.0], n + 2) * rng.uniform(0.0, 3.0, n + 2)
        if N > 1 and rng.random() < 0.5:
            x[nt + 1] = x[nt] - want_h[0]  # on the first order row: G x - h = 0 up to rounding
        G = np.zeros((max(N - 1, 0), n + 2))
        for k in range(N - 1):
            G[k, nt + k], G[k, nt + k + 1] = 1.0, -1.0
        want = max(0.0, (want_lo - x[:n]).max(initial=0.0), (x[:n] - want_hi).max(initial=0.0),
                   (G @ x - want_h).max(initial=0.0))
        for fn in (_simple_violation, _simple_violation.py_func):
            v, finite = fn(got[1], got[2], x, nt, want_h)
            assert v == want and not np.signbit(v) and finite
        x[-1] = np.nan
        assert not _simple_violation(got[1], got[2], x, nt, want_h)[1]


def test_the_violation_of_a_qp_point_counts_every_row():
    """Bounds, order rows, general rows and equalities all enter the QP point's violation."""
    from sqpbmpc.feasible import FeasibleSet

    fs = FeasibleSet(np.array([0.0, 0.0]), np.array([1.0, 1.0]), 2, 0.0, 2.0, groups=[np.array([0, 1])])
    qp = QPSubproblem(fs, A=np.array([[1.0, 0.0, 0.0, 0.0]]), row_upper=np.array([0.5]))
    z = np.array([0.25, 0.25, 0.5, 1.0])
    assert qp.violation(z, np.zeros(4)) == 0.0
    assert qp.violation(z, np.array([0.0, 0.0, 0.75, 0.0])) == pytest.approx(0.25)  # order: s1 + d1 > s2 + d2
    assert qp.violation(z, np.array([0.5, 0.5, 0.0, 0.0])) == pytest.approx(0.25 + 1e-9 * 1.5)  # the row
    assert qp.violation(z, np.array([0.0, 0.125, 0.0, 0.0])) == pytest.approx(0.125)  # the shared pair
    assert qp.violation(z, np.array([0.0, 0.0, 0.0, 1.5])) == pytest.approx(0.5)  # s2 + d2 beyond the horizon
    with pytest.raises(sqpbmpc.InvalidArgumentError, match="variables"):
        qp.violation(z, np.zeros(3))


def test_the_step_bounds_take_sequences_as_well_as_arrays():
    from sqpbmpc.feasible import FeasibleSet

    qp = QPSubproblem(FeasibleSet(np.zeros(2), np.ones(2), 1, 0.0, 2.0))
    got = qp.rhs([0.5, 0.25, 1], radius=[0.1, 0.5, 0.2])
    want = qp.rhs(np.array([0.5, 0.25, 1.0]), radius=np.array([0.1, 0.5, 0.2]))
    for a, b in zip(got[2:], want[2:]):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(want[2], [-0.1, -0.25, -0.2])
    np.testing.assert_array_equal(want[3], [0.1, 0.5, 0.2])

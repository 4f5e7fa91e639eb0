"""The behavior library: analytic derivatives, smoothness in the heading, and Theorem 3.1."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sqpbmpc
from sqpbmpc import ProblemDefinitionError, check_derivatives
from sqpbmpc.behaviors import (
    FeedbackLaw,
    VectorField,
    compose,
    constant_velocity_arc,
    constant_velocity_law,
    field_sum,
    goal_field,
    gradient_field_law,
    orbit_field,
    repulsion_field,
    unicycle,
    unicycle_behavior,
    vector_field_law,
)

#: Worst relative error allowed between analytic and (Richardson) numerical derivatives.
RTOL = 1e-7

#: Headings at and across the branch cut of atan2: the behaviors must be smooth and periodic there.
HEADINGS = (np.pi - 1e-9, np.pi + 1e-9, -np.pi, -np.pi + 1e-9, 3 * np.pi, -3 * np.pi - 1e-9, 0.0)


# --- test potentials, laws and plants --------------------------------------------------------

_A = np.array([[2.0, 0.5], [0.5, 1.0]])


def _grad_u(p):
    """Gradient of U(p) = 1/2 p^T A p + 0.4 sin(p1) cos(2 p2) (not a quadratic: its Hessian varies)."""
    s1, c1, s2, c2 = np.sin(p[0]), np.cos(p[0]), np.sin(2 * p[1]), np.cos(2 * p[1])
    return _A @ p + 0.4 * np.array([c1 * c2, -2.0 * s1 * s2])


def _hess_u(p):
    s1, c1, s2, c2 = np.sin(p[0]), np.cos(p[0]), np.sin(2 * p[1]), np.cos(2 * p[1])
    return _A + 0.4 * np.array([[-s1 * c2, -2.0 * c1 * s2], [-2.0 * c1 * s2, -4.0 * s1 * c2]])


def _custom_unicycle_law() -> FeedbackLaw:
    """A hand-written law: v = a (1 + cos(x3)/2) + b x1, w = b sin(x3 - 0.3) + a x2^2."""

    def control(x, th):
        a, b = th
        return np.array([a * (1 + 0.5 * np.cos(x[2])) + b * x[0], b * np.sin(x[2] - 0.3) + a * x[1] ** 2])

    def jacobians(x, th):
        a, b = th
        ux = np.array([[b, 0.0, -0.5 * a * np.sin(x[2])], [0.0, 2 * a * x[1], b * np.cos(x[2] - 0.3)]])
        ut = np.array([[1 + 0.5 * np.cos(x[2]), x[0]], [x[1] ** 2, np.sin(x[2] - 0.3)]])
        return control(x, th), ux, ut

    return FeedbackLaw(control, jacobians, 2, name="custom")


def _lagged_plant(x, u):
    """A unicycle whose speed x4 follows the commanded acceleration input with a lag: 4 states."""
    c, s = np.cos(x[2]), np.sin(x[2])
    return np.array([x[3] * c, x[3] * s, u[1], 2.0 * (u[0] - x[3])])


def _lagged_plant_jacobians(x, u):
    c, s = np.cos(x[2]), np.sin(x[2])
    fx = np.zeros((4, 4))
    fx[0, 2], fx[0, 3] = -x[3] * s, c
    fx[1, 2], fx[1, 3] = x[3] * c, s
    fx[3, 3] = -2.0
    fu = np.zeros((4, 2))
    fu[2, 1], fu[3, 0] = 1.0, 2.0
    return fx, fu


def _lagged_law() -> FeedbackLaw:
    """u = (a tanh(x1) + cos(x3), b x4 sin(x3)), on the 4-state plant."""

    def control(x, th):
        return np.array([th[0] * np.tanh(x[0]) + np.cos(x[2]), th[1] * x[3] * np.sin(x[2])])

    def jacobians(x, th):
        ux = np.zeros((2, 4))
        ux[0, 0] = th[0] / np.cosh(x[0]) ** 2
        ux[0, 2] = -np.sin(x[2])
        ux[1, 2] = th[1] * x[3] * np.cos(x[2])
        ux[1, 3] = th[1] * np.sin(x[2])
        ut = np.array([[np.tanh(x[0]), 0.0], [0.0, x[3] * np.sin(x[2])]])
        return control(x, th), ux, ut

    return FeedbackLaw(control, jacobians, 2, name="lagged")


_OBSTACLES = np.array([[1.0, 0.5], [-0.5, 1.2], [0.3, -0.8], [2.0, 2.0]])
_ORBIT_LO, _ORBIT_HI = (0.1, 0.0, -3.0, 0.5), (3.0, 3.0, 3.0, 5.0)


def _annulus(center, r_lo, r_hi, n=3):
    """Random states with the position at distance [r_lo, r_hi] from ``center``, any heading."""
    center = np.asarray(center, dtype=float)

    def draw(rng):
        r, a = rng.uniform(r_lo, r_hi), rng.uniform(-np.pi, np.pi)
        x = np.r_[center + r * np.array([np.cos(a), np.sin(a)]), rng.uniform(-2 * np.pi, 2 * np.pi)]
        return np.r_[x, rng.uniform(-2.0, 2.0, n - 3)]

    return draw


def _box(lo, hi):
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return lambda rng: rng.uniform(lo, hi)


def _case(name):
    """(law or None, behavior, theta sampler, state sampler) for one behavior of the library."""
    plain = _box((-3, -3, -2 * np.pi), (3, 3, 2 * np.pi))
    if name == "orbit":
        law = vector_field_law(orbit_field((0.5, -0.3)))
        return law, unicycle_behavior(law), _box(_ORBIT_LO, _ORBIT_HI), _annulus((0.5, -0.3), 0.3, 5.0)
    if name == "arc":
        return constant_velocity_law(), constant_velocity_arc(), _box((0, -2), (1.5, 2)), plain
    if name.startswith("gradient"):
        gains = {"gradient": (None, None), "gradient-kv-fixed": (0.7, None),
                 "gradient-kw-fixed": (None, 1.3), "gradient-fixed": (0.7, 1.3)}[name]
        law = gradient_field_law(_grad_u, _hess_u, *gains)
        n = law.n_params
        return law, unicycle_behavior(law), _box([0.1] * n, [3.0] * n), plain
    if name == "goal":
        law = vector_field_law(goal_field((2.0, -1.0)))
        return law, unicycle_behavior(law), _box([0.1], [3.0]), plain
    if name == "goal-saturated":
        law = vector_field_law(goal_field((2.0, -1.0), saturation=0.8))
        return law, unicycle_behavior(law), _box([0.1], [3.0]), _box((-6, -6, -7), (6, 6, 7))
    if name == "repulsion":
        law = vector_field_law(repulsion_field(_OBSTACLES, decay=2.5))
        return law, unicycle_behavior(law), _box([0.1], [5.0]), plain
    if name == "sum":
        field = field_sum(goal_field((2.0, -1.0), saturation=1.5), repulsion_field(_OBSTACLES), orbit_field())
        law = vector_field_law(field)
        return (law, unicycle_behavior(law), _box((0.1, 0.1) + _ORBIT_LO, (3.0, 5.0) + _ORBIT_HI),
                _annulus((0.0, 0.0), 0.3, 4.0))
    if name == "compose-unicycle":
        law = _custom_unicycle_law()
        return law, unicycle_behavior(law), _box((-2, -2), (2, 2)), plain
    if name == "compose-lagged-plant":
        law = _lagged_law()
        beh = compose(_lagged_plant, _lagged_plant_jacobians, law)
        return law, beh, _box((-2, -2), (2, 2)), _box((-3, -3, -7, -2), (3, 3, 7, 2))
    raise KeyError(name)


CASES = ["orbit", "arc", "gradient", "gradient-kv-fixed", "gradient-kw-fixed", "gradient-fixed", "goal",
         "goal-saturated", "repulsion", "sum", "compose-unicycle", "compose-lagged-plant"]


def _points(rng, draw_x, draw_theta, n_random=15):
    """Random (x, theta), then the same with each special heading."""
    pts = [(draw_x(rng), draw_theta(rng)) for _ in range(n_random)]
    for h in HEADINGS:
        x = draw_x(rng)
        x[2] = h
        pts.append((x, draw_theta(rng)))
    return pts


def _law_as_behavior(law: FeedbackLaw) -> sqpbmpc.Behavior:
    """The law u = kappa(x, theta) wrapped as a 'behavior', so that check_derivatives checks its Jacobians."""
    return sqpbmpc.Behavior(law.control, law.n_params, jac_x=lambda x, th: law.jacobians(x, th)[1],
                            jac_params=lambda x, th: law.jacobians(x, th)[2])


def _worst(checks) -> float:
    assert checks, "no supplied derivative was checked"
    return max(c.max_rel_error for c in checks)


# --- derivatives -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", CASES)
def test_behavior_jacobians_match_numerical(name, rng):
    law, beh, draw_theta, draw_x = _case(name)
    assert beh.jac_x_supplied and beh.jac_params_supplied
    worst = 0.0
    for x, th in _points(rng, draw_x, draw_theta):
        checks = check_derivatives(beh, x, th)
        assert [c.name for c in checks] == ["jac_x", "jac_params"]
        worst = max(worst, _worst(checks))
    assert worst <= RTOL, (name, worst)


@pytest.mark.parametrize("name", CASES)
def test_feedback_law_jacobians_match_numerical(name, rng):
    law, _, draw_theta, draw_x = _case(name)
    worst = 0.0
    for x, th in _points(rng, draw_x, draw_theta):
        u, ux, ut = law.jacobians(x, th)
        np.testing.assert_allclose(u, law.control(x, th), rtol=1e-14, atol=1e-14)
        assert ux.shape == (2, x.size) and ut.shape == (2, law.n_params)
        worst = max(worst, _worst(check_derivatives(_law_as_behavior(law), x, th)))
    assert worst <= RTOL, (name, worst)


@pytest.mark.parametrize(
    "field, draw_theta",
    [
        (goal_field((1.0, 2.0)), _box([0.1], [3.0])),
        (goal_field((1.0, 2.0), saturation=0.5), _box([0.1], [3.0])),
        (repulsion_field(_OBSTACLES), _box([0.1], [5.0])),
        (repulsion_field((0.2, 0.1), decay=10.0), _box([0.1], [5.0])),
        (field_sum(goal_field((1.0, 2.0)), repulsion_field(_OBSTACLES)), _box([0.1, 0.1], [3.0, 5.0])),
    ],
    ids=["goal", "goal-saturated", "repulsion", "repulsion-one-point", "goal+repulsion"],
)
def test_vector_field_jacobians_match_numerical(field, draw_theta, rng):
    as_beh = sqpbmpc.Behavior(field.value, field.n_params, jac_x=lambda p, th: field.jacobians(p, th)[1],
                              jac_params=lambda p, th: field.jacobians(p, th)[2])
    worst = 0.0
    probes = [rng.uniform(-3, 3, 2) for _ in range(20)] + list(_OBSTACLES) + [np.array([0.2, 0.1])]
    for p in probes:
        th = draw_theta(rng)
        np.testing.assert_allclose(field.jacobians(p, th)[0], field.value(p, th), rtol=1e-14, atol=1e-14)
        worst = max(worst, _worst(check_derivatives(as_beh, p, th)))
    assert worst <= RTOL, worst


def test_derivative_check_catches_a_wrong_jacobian(rng):
    """The check above is not vacuous: a sign error in one partial is flagged."""
    law = gradient_field_law(_grad_u, _hess_u)
    beh = unicycle_behavior(law)
    wrong = sqpbmpc.Behavior(beh.dynamics, 2, jac_x=lambda x, th: beh.jac_x(x, th) * np.array([1, 1, -1.0]),
                             jac_params=beh.jac_params)
    x, th = np.array([0.7, -0.4, 1.1]), np.array([1.2, 0.8])
    jx, jp = check_derivatives(wrong, x, th)
    assert jx.max_rel_error > 1e-2 and jp.max_rel_error <= RTOL


# --- smoothness and periodicity in the heading -----------------------------------------------


@pytest.mark.parametrize("name", CASES)
def test_behaviors_are_periodic_and_continuous_across_pi(name, rng):
    _, beh, draw_theta, draw_x = _case(name)
    for _ in range(5):
        x, th = draw_x(rng), draw_theta(rng)
        pairs = [(np.pi - 1e-9, np.pi + 1e-9, 1e-7), (np.pi, -np.pi, 1e-12), (0.3, 0.3 + 6 * np.pi, 1e-12)]
        for a, b, tol in pairs:
            xa, xb = x.copy(), x.copy()
            xa[2], xb[2] = a, b
            scale = 1.0 + np.abs(beh.dynamics(xa, th)).max()
            np.testing.assert_allclose(beh.dynamics(xa, th), beh.dynamics(xb, th), rtol=0, atol=tol * scale)
            np.testing.assert_allclose(beh.jac_x(xa, th), beh.jac_x(xb, th), rtol=0, atol=tol * 10 * scale)
            np.testing.assert_allclose(beh.jac_params(xa, th), beh.jac_params(xb, th), rtol=0,
                                       atol=tol * 10 * scale)


# --- known values and the documented formulas -----------------------------------------------


def test_vector_field_follower_equals_the_papers_atan2_form(rng):
    field = orbit_field()
    law = vector_field_law(field)
    for _ in range(20):
        x, th = _annulus((0, 0), 0.3, 5.0)(rng), _box(_ORBIT_LO, _ORBIT_HI)(rng)
        u = field.value(x[:2], th)
        phi = np.arctan2(u[1], u[0]) - x[2]
        np.testing.assert_allclose(law.control(x, th), np.hypot(*u) * np.array([np.cos(phi), np.sin(phi)]),
                                   rtol=1e-12, atol=1e-12)


def test_gradient_law_is_eq_17_and_the_follower_of_minus_grad_u(rng):
    law = gradient_field_law(_grad_u, _hess_u)
    minus_grad = VectorField(lambda p, th: -_grad_u(p),
                             lambda p, th: (-_grad_u(p), -_hess_u(p), np.zeros((2, 0))), 0)
    follower = vector_field_law(minus_grad)
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    for _ in range(20):
        x = rng.uniform(-3, 3, 3)
        kv, kw = rng.uniform(0.1, 3.0, 2)
        h = np.array([np.cos(x[2]), np.sin(x[2])])
        g = _grad_u(x[:2])
        np.testing.assert_allclose(law.control(x, [kv, kw]), [-kv * g @ h, -kw * g @ J @ h],
                                   rtol=1e-13, atol=1e-13)
        # With unit gains it is the vector-field follower of u = -grad U (both the law and its Jacobian in x).
        np.testing.assert_allclose(law.control(x, [1.0, 1.0]), follower.control(x, []),
                                   rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(law.jacobians(x, [1.0, 1.0])[1], follower.jacobians(x, [])[1], rtol=1e-12,
                                   atol=1e-12)


def test_gradient_law_descends_and_turns_towards_descent(rng):
    """v h points downhill (dU/dt < 0) and w turns h towards -grad U (strictly, at generic states)."""
    law = gradient_field_law(_grad_u, _hess_u)
    for _ in range(50):
        x = rng.uniform(-3, 3, 3)
        th = rng.uniform(0.1, 3.0, 2)
        v, w = law.control(x, th)
        h = np.array([np.cos(x[2]), np.sin(x[2])])
        jh = np.array([-h[1], h[0]])
        descent = -_grad_u(x[:2])
        assert _grad_u(x[:2]) @ unicycle(x, (v, w))[:2] < 0  # U decreases
        assert w * (jh @ descent) > 0  # rotating h by w moves it towards the descent direction
    # Known numbers: U = |p|^2 / 2, at p = (1, 0) facing +y the descent direction (-1, 0) is on the left.
    quad = gradient_field_law(lambda p: p, lambda p: np.eye(2), k_v=2.0, k_w=3.0)
    np.testing.assert_allclose(quad.control(np.array([1.0, 0.0, np.pi / 2]), []), [0.0, 3.0], atol=1e-15)
    np.testing.assert_allclose(quad.control(np.array([1.0, 0.0, np.pi]), []), [2.0, 0.0], atol=1e-15)


def test_gradient_law_gain_choices():
    free = gradient_field_law(_grad_u, _hess_u)
    x = np.array([0.4, -1.1, 2.5])
    ref = free.control(x, [0.7, 1.3])
    for k_v, k_w, th in [(0.7, None, [1.3]), (None, 1.3, [0.7]), (0.7, 1.3, [])]:
        law = gradient_field_law(_grad_u, _hess_u, k_v=k_v, k_w=k_w)
        assert law.n_params == len(th)
        np.testing.assert_allclose(law.control(x, th), ref, rtol=1e-15)
        _, ux, ut = law.jacobians(x, th)
        _, ux_ref, ut_ref = free.jacobians(x, [0.7, 1.3])
        np.testing.assert_allclose(ux, ux_ref, rtol=1e-15)
        np.testing.assert_allclose(ut, ut_ref[:, [k is None for k in (k_v, k_w)]], rtol=1e-15)
    assert free.n_params == 2 and free.name == "descend gradient field"


def test_goal_and_repulsion_fields_formulas(rng):
    goal = np.array([2.0, -1.0])
    lin, sat = goal_field(goal), goal_field(goal, saturation=0.8)
    pts = _OBSTACLES
    rep = repulsion_field(pts, decay=2.5)

    def potential(p, a=1.7, beta=2.5):
        return a / (2 * beta) * np.sum(np.exp(-beta * np.sum((p - pts) ** 2, axis=1)))

    for _ in range(20):
        p, g = rng.uniform(-5, 5, 2), rng.uniform(0.1, 3.0)
        np.testing.assert_allclose(lin.value(p, [g]), g * (goal - p), rtol=1e-15)
        u = sat.value(p, [g])
        assert np.hypot(*u) < g * 0.8  # saturated below g s
        np.testing.assert_allclose(u / np.hypot(*u), (goal - p) / np.hypot(*(goal - p)), rtol=1e-13)
        # The repulsion is minus the gradient of its Gaussian potential.
        grad = np.array([(potential(p + e) - potential(p - e)) / 2e-6 for e in 1e-6 * np.eye(2)])
        np.testing.assert_allclose(rep.value(p, [1.7]), -grad, rtol=1e-6, atol=1e-9)
    # Near the goal the saturated field is the linear one; at an obstacle point the push vanishes.
    p = goal + 1e-4
    np.testing.assert_allclose(sat.value(p, [2.0]), lin.value(p, [2.0]), rtol=1e-7)
    np.testing.assert_allclose(repulsion_field((0.3, 0.4)).value(np.array([0.3, 0.4]), [5.0]), 0.0, atol=0.0)
    # The strongest push of one point is at distance 1/sqrt(2 beta) and equals a / sqrt(2 e beta).
    one = repulsion_field((0.0, 0.0), decay=4.0)
    r = np.linspace(0.01, 2.0, 4001)
    mag = np.array([np.hypot(*one.value(np.array([ri, 0.0]), [1.0])) for ri in r])
    assert r[np.argmax(mag)] == pytest.approx(1 / np.sqrt(8.0), abs=1e-3)
    assert mag.max() == pytest.approx(1 / np.sqrt(8 * np.e), rel=1e-6)
    empty = repulsion_field(np.zeros((0, 2)))
    np.testing.assert_array_equal(empty.value(np.array([1.0, 2.0]), [3.0]), [0.0, 0.0])
    np.testing.assert_array_equal(empty.jacobians(np.array([1.0, 2.0]), [3.0])[1], np.zeros((2, 2)))


def test_field_sum_concatenates_parameters(rng):
    fields = (goal_field((2.0, -1.0)), orbit_field((0.5, 0.5)), repulsion_field(_OBSTACLES))
    total = field_sum(*fields)
    assert total.n_params == 6 and total.name == "goal field + orbit field + repulsion field"
    p = rng.uniform(-3, 3, 2)
    th = np.array([1.5, 1.0, 0.8, 0.5, 2.0, 3.0])
    parts = [fields[0].jacobians(p, th[:1]), fields[1].jacobians(p, th[1:5]), fields[2].jacobians(p, th[5:])]
    u, up, ut = total.jacobians(p, th)
    np.testing.assert_allclose(u, sum(q[0] for q in parts), rtol=1e-14)
    np.testing.assert_allclose(total.value(p, th), u, rtol=1e-14)
    np.testing.assert_allclose(up, sum(q[1] for q in parts), rtol=1e-14)
    np.testing.assert_allclose(ut, np.hstack([q[2] for q in parts]), rtol=1e-14)
    assert field_sum(fields[0], name="pull").name == "pull"


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: gradient_field_law(None, _hess_u), "potential_grad"),
        (lambda: gradient_field_law(_grad_u, 3.0), "potential_hess"),
        (lambda: gradient_field_law(_grad_u, _hess_u, k_v=0.0), "k_v"),
        (lambda: gradient_field_law(_grad_u, _hess_u, k_w=np.inf), "k_w"),
        (lambda: gradient_field_law(_grad_u, _hess_u, k_w="fast"), "k_w"),
        (lambda: goal_field((1.0, 2.0, 3.0)), "goal"),
        (lambda: goal_field((1.0, np.nan)), "goal"),
        (lambda: goal_field((1.0, 2.0), saturation=-1.0), "saturation"),
        (lambda: repulsion_field([[1.0, 2.0, 3.0]]), "points"),
        (lambda: repulsion_field([[1.0, np.inf]]), "points"),
        (lambda: repulsion_field([[1.0, 2.0]], decay=0.0), "decay"),
        (lambda: field_sum(), "at least one"),
        (lambda: field_sum(goal_field((0, 0)), constant_velocity_law()), "argument 1"),
    ],
)
def test_bad_definitions_raise(call, match):
    with pytest.raises(ProblemDefinitionError, match=match):
        call()


# --- Theorem 3.1: the gradient-field follower stabilizes p = 0 whatever the heading ----------

#: Horizon and RK4 steps of the closed-loop simulation (step 0.05 s).
T_SIM, K_SIM = 100.0, 2000
#: Largest increase of U allowed over one RK4 step, relative to U(0). RK4 does not preserve the
#: monotonicity exactly, but on this grid the largest increase measured over 1500 random runs was
#: 5e-33 U(0) (rounding); a law that climbs U breaks it at once.
U_INCREASE_TOL = 1e-10


@pytest.fixture(scope="module")
def quadratic_closed_loop():
    """The unicycle descending U = |p|^2 / 2 with theta = (k_v, k_w), one interval of T_SIM seconds."""
    beh = unicycle_behavior(gradient_field_law(lambda p: p, lambda p: np.eye(2)))
    return _one_interval_problem(beh)


def _one_interval_problem(beh):
    return sqpbmpc.SwitchedProblem([beh], lambda x, th, env: 0.0, lambda x, env: 0.0, T_SIM,
                                   steps_per_interval=K_SIM)


def _lyapunov_run(problem, x0, theta):
    """(largest one-step increase of U relative to U(0), final |p|) of a closed-loop run."""
    traj = problem.simulate(x0, 0.0, [theta], [])
    U = 0.5 * np.sum(traj.x[:, :2] ** 2, axis=1)
    return float(np.max(np.diff(U)) / U[0]), float(np.sqrt(2.0 * U[-1]))


def _final_distance_bound(k_v, k_w):
    r"""Where |p(T)| must be: near p = 0 the robot ends up driving across the descent direction and
    |p| decays like 1 / sqrt(2 (k_w^2 / k_v) t) (slow: the turning rate is k_w |p|); the bound gives
    that rate 25 % slack (the largest ratio measured over 1500 random runs was 0.993)."""
    return 1.25 / np.sqrt(2.0 * k_w**2 / k_v * T_SIM)


_heading = st.one_of(st.floats(-4 * np.pi, 4 * np.pi),
                     st.sampled_from([np.pi, -np.pi, np.pi - 1e-9, np.pi + 1e-9, 3 * np.pi]))


@settings(max_examples=30, deadline=None)
@given(r=st.floats(0.2, 6.0), bearing=st.floats(-np.pi, np.pi), heading=_heading,
       k_v=st.floats(0.5, 2.0), k_w=st.floats(0.5, 2.0))
def test_theorem_3_1_gradient_follower_converges_to_origin(quadratic_closed_loop, r, bearing, heading,
                                                           k_v, k_w):
    x0 = np.array([r * np.cos(bearing), r * np.sin(bearing), heading])
    increase, final = _lyapunov_run(quadratic_closed_loop, x0, [k_v, k_w])
    assert increase <= U_INCREASE_TOL, increase
    assert final <= min(r, _final_distance_bound(k_v, k_w)), (final, _final_distance_bound(k_v, k_w))


def test_theorem_3_1_check_fails_for_wrong_laws(quadratic_closed_loop):
    """The property above can fail: a law with h's components swapped climbs U, and without turning
    (k_w = 0, outside the theorem) a robot facing across the descent direction never reaches p = 0."""

    def swapped(x, th):
        h = np.array([np.sin(x[2]), np.cos(x[2])])
        jh = np.array([-h[1], h[0]])
        return np.array([-th[0] * x[:2] @ h, -th[1] * x[:2] @ jh])

    bad = _one_interval_problem(sqpbmpc.Behavior(lambda x, th: unicycle(x, swapped(x, th)), 2))
    increase, _ = _lyapunov_run(bad, np.array([3.0, 1.0, 0.3]), [1.0, 1.0])
    assert increase > 1e-3
    increase, final = _lyapunov_run(quadratic_closed_loop, np.array([2.0, 0.0, np.pi / 2]), [1.0, 0.0])
    assert increase <= U_INCREASE_TOL and final == pytest.approx(2.0, rel=1e-12)
    # The same start with turning converges.
    assert _lyapunov_run(quadratic_closed_loop, np.array([2.0, 0.0, np.pi / 2]), [1.0, 1.0])[1] < 0.1

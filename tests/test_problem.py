"""Problem definition, validation of inputs, and the simulation itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from sqpbmpc.problems import orbit_problem

import sqpbmpc
from sqpbmpc import InvalidArgumentError, ProblemDefinitionError, SimulationError, SQPBMPCError


def linear_problem(N=2, K=25, horizon=3.0):
    """dx/dt = A_i x with a quadratic cost, one behavior per interval, no parameters."""
    A = [np.array([[0.0, 1.0], [-1.0, 0.0]]), np.array([[-0.5, 0.0], [0.0, 0.3]])]
    beh = [sqpbmpc.Behavior(lambda x, th, A=A[i % 2]: A @ x, 0, name=f"lin{i}") for i in range(N + 1)]
    return sqpbmpc.SwitchedProblem(beh, lambda x, th, env: 0.5 * x @ x, lambda x, env: x @ x, horizon,
                                   steps_per_interval=K), A


def test_simulation_matches_scipy_reference():
    P, A = linear_problem(N=2, K=50)
    x0 = np.array([1.0, 0.5])
    tau = np.array([1.0, 1.0])  # a zero-length middle interval
    traj = P.simulate(x0, 2.0, [[], [], []], tau + 2.0)
    # Reference: interval 0 on [0, 1], interval 1 has zero length, interval 2 on [1, 3].
    seg0 = solve_ivp(lambda t, y: np.r_[A[0] @ y[:2], 0.5 * y[:2] @ y[:2]], (0, 1), np.r_[x0, 0.0],
                     rtol=1e-12, atol=1e-12)
    y1 = seg0.y[:, -1]
    seg2 = solve_ivp(lambda t, y: np.r_[A[0] @ y[:2], 0.5 * y[:2] @ y[:2]], (1, 3), y1, rtol=1e-12, atol=1e-12)
    y2 = seg2.y[:, -1]
    np.testing.assert_allclose(traj.x[-1], y2[:2], rtol=1e-7)
    assert traj.cost == pytest.approx(y2[2] + y2[:2] @ y2[:2], rel=1e-7)
    assert traj.t[0] == 2.0 and traj.t[-1] == 5.0
    assert np.all(np.diff(traj.t) >= 0.0)
    assert traj.interval[0] == 0 and traj.interval[-1] == 2
    assert traj.running_cost[1] == 0.0


def test_switch_times_at_horizon_ends():
    P, _ = linear_problem(N=2)
    x0 = np.array([1.0, 0.5])
    J_all0 = P.cost(x0, 0.0, [[], [], []], [0.0, 0.0])
    J_all2 = P.cost(x0, 0.0, [[], [], []], [3.0, 3.0])
    P1, _ = linear_problem(N=0)
    Q = sqpbmpc.SwitchedProblem([P.behaviors[2]], P.running_costs[0], P.terminal_cost, 3.0)
    assert J_all0 == pytest.approx(Q.cost(x0, 0.0, [[]], []), rel=1e-12)
    assert J_all2 == pytest.approx(P1.cost(x0, 0.0, [[]], []), rel=1e-12)


def test_parameter_sizes_differ_per_interval():
    b0 = sqpbmpc.Behavior(lambda x, th: -th[0] * x, 1)
    b1 = sqpbmpc.Behavior(lambda x, th: np.array([th[0], th[1]]) - x, 2)
    b2 = sqpbmpc.Behavior(lambda x, th: -x, 0)
    P = sqpbmpc.SwitchedProblem([b0, b1, b2], lambda x, th, e: x @ x, lambda x, e: 0.0, 2.0,
                                params_lower=[[0.0], None, None], params_upper=[[5.0], [1, 1], None])
    assert P.layout.n_params == (1, 2, 0)
    np.testing.assert_array_equal(P.params_lower, [0.0, -np.inf, -np.inf])
    J, g = P.gradient([1.0, 1.0], 0.0, [[1.0], [0.2, 0.3], []], [0.5, 1.5])
    assert [a.shape for a in g.theta] == [(1,), (2,), (0,)]
    assert g.tau.shape == (2,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(horizon=0.0), "horizon"),
        (dict(horizon=-1.0), "horizon"),
        (dict(horizon=float("nan")), "horizon"),
        (dict(steps_per_interval=0), "steps_per_interval"),
        (dict(steps_per_interval=2.5), "steps_per_interval"),
        (dict(params_lower=[1, 1, 1, 1], params_upper=[0, 2, 2, 2]), r"params_lower\[0\]\[0\]"),
        (dict(params_lower=[[0, 0]]), "params_lower"),
        (dict(behaviors=[]), "behaviors"),
        (dict(behaviors=[lambda x, t: x]), "Behavior"),
        (dict(running_cost=[lambda x, t, e: 0.0] * 2), "running_cost"),
        (dict(terminal_cost=3.0), "terminal_cost"),
    ],
)
def test_bad_problem_definitions(kwargs, match):
    beh = sqpbmpc.Behavior(lambda x, th: -x, 4)
    args = dict(behaviors=[beh], running_cost=lambda x, t, e: 0.0, terminal_cost=lambda x, e: 0.0, horizon=1.0)
    args.update(kwargs)
    with pytest.raises(ProblemDefinitionError, match=match) as info:
        sqpbmpc.SwitchedProblem(**args)
    assert isinstance(info.value, ValueError) and isinstance(info.value, SQPBMPCError)


def test_bad_behavior_definitions():
    with pytest.raises(ProblemDefinitionError, match="n_params"):
        sqpbmpc.Behavior(lambda x, t: x, -1)
    with pytest.raises(ProblemDefinitionError, match="dynamics"):
        sqpbmpc.Behavior(None, 1)
    with pytest.raises(ProblemDefinitionError, match="jac_x"):
        sqpbmpc.Behavior(lambda x, t: x, 1, jac_x=np.eye(2))


@pytest.fixture
def orbit2():
    return orbit_problem(2)


@pytest.mark.parametrize(
    "x0, t0, theta, tau, match",
    [
        ([1.0, 2.0], 0.0, None, None, r"x0 has 2 components; the problem.s behaviors expect 3"),
        ([np.nan, 0, 0], 0.0, None, None, "x0"),
        ([[0, 0, 0]], 0.0, None, None, "x0"),
        (None, float("inf"), None, None, "t0"),
        (None, 0.0, "two", None, "theta"),
        (None, 0.0, [np.ones(4)] * 2, None, r"theta has 2 parameter vectors"),
        (None, 0.0, [np.ones(4), np.ones(3), np.ones(4)], None, r"theta\[1\]"),
        (None, 0.0, [np.ones(4), np.ones(4), [1, 1, np.inf, 1]], None, r"theta\[2\]"),
        (None, 0.0, None, [1.0], r"N = 2"),
        (None, 0.0, None, [2.0, 1.0], "non-decreasing"),
        (None, 0.0, None, [-0.5, 1.0], "horizon"),
        (None, 0.0, None, [1.0, 4.5], "horizon"),
        (None, 1.0, None, [0.5, 2.0], "horizon"),
        (None, 0.0, None, [1.0, np.nan], "non-finite"),
    ],
)
def test_bad_call_arguments(orbit2, x0, t0, theta, tau, match):
    P = orbit2.problem
    x0 = orbit2.x0 if x0 is None else x0
    theta = orbit2.theta0 if theta is None else theta
    tau = orbit2.initial_tau(0.0) if tau is None else tau
    for call in (P.cost, P.gradient, P.simulate):
        with pytest.raises((InvalidArgumentError, ProblemDefinitionError), match=match) as info:
            call(x0, t0, theta, tau)
        assert isinstance(info.value, ValueError)


def test_non_finite_simulation_names_interval_and_time():
    blow = sqpbmpc.Behavior(lambda x, th: th[0] * x**3, 1, name="cubic")
    calm = sqpbmpc.Behavior(lambda x, th: -x, 1, name="calm")
    P = sqpbmpc.SwitchedProblem([calm, blow], lambda x, th, e: 0.0, lambda x, e: float(x @ x), 4.0,
                                steps_per_interval=40)
    with pytest.raises(SimulationError, match=r"interval 1 \(cubic\)") as info:
        P.cost([1.0], 0.0, [[1.0], [50.0]], [1.0])
    err = info.value
    assert err.interval == 1 and 1.0 <= err.time <= 4.0
    assert isinstance(err, FloatingPointError)
    nan_cost = sqpbmpc.SwitchedProblem([calm], lambda x, th, e: float("nan"), lambda x, e: 0.0, 1.0)
    with pytest.raises(SimulationError, match="interval 0"):
        nan_cost.cost([1.0], 0.0, [[1.0]], [])
    nan_term = sqpbmpc.SwitchedProblem([calm], lambda x, th, e: 0.0, lambda x, e: float("inf"), 1.0)
    with pytest.raises(SimulationError, match="terminal"):
        nan_term.cost([1.0], 0.0, [[1.0]], [])


def test_problem_is_immutable(orbit2):
    P = orbit2.problem
    with pytest.raises(ValueError):
        P.params_lower[0] = 5.0
    with pytest.raises(AttributeError):
        P.horizon = 3.0


def test_derivative_checker_finds_wrong_jacobian():
    good = sqpbmpc.Behavior(lambda x, th: np.array([x[1], -th[0] * np.sin(x[0])]), 1,
                            jac_x=lambda x, th: np.array([[0, 1], [-th[0] * np.cos(x[0]), 0]]),
                            jac_params=lambda x, th: np.array([[0.0], [-np.sin(x[0])]]))
    bad = sqpbmpc.Behavior(good.dynamics, 1, jac_x=lambda x, th: np.array([[0, 1], [th[0] * np.cos(x[0]), 0]]))
    checks = sqpbmpc.check_derivatives(good, [0.3, 0.1], [2.0])
    assert [c.name for c in checks] == ["jac_x", "jac_params"] and all(c.ok(1e-8) for c in checks)
    (c,) = sqpbmpc.check_derivatives(bad, [0.3, 0.1], [2.0])
    assert not c.ok() and c.worst_index == (1, 0)
    assert "jac_x" in str(c)
    rc = sqpbmpc.RunningCost(lambda x, th, e: th[0] * x @ x, grad_x=lambda x, th, e: 2 * th[0] * x,
                             grad_params=lambda x, th, e: np.array([x @ x]))
    assert all(c.ok(1e-8) for c in sqpbmpc.check_derivatives(rc, [0.3, 0.1], [2.0]))
    with pytest.raises(InvalidArgumentError):
        sqpbmpc.check_derivatives(object(), [0.0])

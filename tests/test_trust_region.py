"""The trust-region Sl1QP of nonlinear constraints: known optima, infeasibility, the reference variants."""

from __future__ import annotations

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem, orbit_problem

from sqpbmpc import (
    Behavior,
    InvalidArgumentError,
    MPCController,
    SQPOptions,
    SQPStatus,
    SwitchedProblem,
    TerminalConstraint,
    solve_sqp,
)
from sqpbmpc.experiments.variants import variant


def _integrator(constraint, upper=5.0, dims=1):
    """x' = theta on [0, 1] from x = 0, cost integral of |theta|^2 (+ a terminal term), one interval."""
    beh = Behavior(lambda x, th: th.copy(), dims, jac_x=lambda x, th: np.zeros((dims, dims)),
                   jac_params=lambda x, th: np.eye(dims))
    return SwitchedProblem([beh], lambda x, th, env: float(th @ th), lambda x, env: 0.0, horizon=1.0,
                           params_lower=[-upper] * dims, params_upper=[upper] * dims, steps_per_interval=4,
                           constraints=[constraint])


def test_an_active_terminal_constraint_is_met_at_the_known_optimum():
    """min int theta^2 s.t. x(1) >= 1: theta = 1, cost 1, multiplier 2."""
    P = _integrator(TerminalConstraint(lambda x, env: np.array([1.0 - x[0]]),
                                       lambda x, env: np.array([[-1.0]]), name="x(1) >= 1"))
    res = solve_sqp(P, np.zeros(1), 0.0, [np.array([0.2])], [])
    assert res.status == SQPStatus.CONVERGED, res
    assert res.theta[0][0] == pytest.approx(1.0, abs=1e-6) and res.fun == pytest.approx(1.0, abs=1e-6)
    assert res.constraint_violation <= 1e-6 and res.nit <= 20


def test_a_curved_constraint_converges_to_the_point_on_the_circle():
    """min int |theta|^2 - 4 x1(1) s.t. |x(1)|^2 <= 1: the optimum x(1) = (1, 0) lies on the circle."""
    beh = Behavior(lambda x, th: th.copy(), 2, jac_x=lambda x, th: np.zeros((2, 2)),
                   jac_params=lambda x, th: np.eye(2))
    circle = TerminalConstraint(lambda x, env: np.array([x @ x - 1.0]), lambda x, env: 2.0 * x[None, :],
                                name="|x| <= 1")
    P = SwitchedProblem([beh], lambda x, th, env: float(th @ th), lambda x, env: -4.0 * x[0], horizon=1.0,
                        params_lower=[-5.0, -5.0], params_upper=[5.0, 5.0], steps_per_interval=4,
                        constraints=[circle])
    res = solve_sqp(P, np.zeros(2), 0.0, [np.array([0.3, 0.9])], [])
    assert res.success, res
    np.testing.assert_allclose(res.theta[0], [1.0, 0.0], atol=1e-5)
    assert res.constraint_violation <= 1e-6 and res.nit <= 40


def test_an_unreachable_constraint_is_reported_locally_infeasible():
    """x(1) >= 10 with |theta| <= 1: the violation cannot go below 9; the status says so, never success."""
    P = _integrator(TerminalConstraint(lambda x, env: np.array([10.0 - x[0]]),
                                       lambda x, env: np.array([[-1.0]]), name="x(1) >= 10"), upper=1.0)
    res = solve_sqp(P, np.zeros(1), 0.0, [np.array([0.0])], [])
    assert res.status == SQPStatus.LOCALLY_INFEASIBLE and not res.success, res
    assert res.theta[0][0] == pytest.approx(1.0) and res.constraint_violation == pytest.approx(9.0)
    assert "locally infeasible" in res.message


def test_the_iteration_budget_of_nonlinear_constraints_is_its_own():
    """max_iter_nonlinear caps the trust-region iteration only; None leaves max_iter in charge."""
    sc = orbit_problem(2)
    hard = sc.problem.with_constraints(*variant("orbit", "goal region").build(sc))
    args = (sc.x0, 0.0, sc.theta0, sc.initial_tau())
    capped = solve_sqp(hard, *args, options=SQPOptions(max_iter=200, max_iter_nonlinear=3))
    assert capped.status == SQPStatus.MAX_ITER and capped.nit == 3 and "iteration budget" in capped.message
    assert solve_sqp(hard, *args, options=SQPOptions(max_iter=3)).nit == 3
    free = solve_sqp(sc.problem, *args, options=SQPOptions(max_iter=200, max_iter_nonlinear=3))
    assert free.success and free.nit > 3  # no nonlinear constraints: max_iter's budget


def test_the_mpc_settings_give_nonlinear_constraints_four_times_the_iterations():
    mpc = SQPOptions.for_mpc()
    assert (mpc.max_iter, mpc.max_iter_nonlinear) == (25, 100)
    assert (mpc.iteration_budget(False), mpc.iteration_budget(True)) == (25, 100)
    assert SQPOptions.for_mpc(max_iter=np.int64(10)).max_iter_nonlinear == 40
    assert SQPOptions.for_mpc(max_iter_nonlinear=7).iteration_budget(True) == 7
    both = mpc.with_budget(5)
    assert (both.iteration_budget(False), both.iteration_budget(True)) == (5, 5)
    assert SQPOptions().iteration_budget(True) == 200
    sc = orbit_problem(1)
    ctl = MPCController(sc.problem, sc.dt, max_iter=6)
    assert (ctl.options.iteration_budget(False), ctl.options.iteration_budget(True)) == (6, 6)
    for bad in (-1, 2.5, "10"):
        with pytest.raises(InvalidArgumentError, match="max_iter_nonlinear"):
            SQPOptions(max_iter_nonlinear=bad)


@pytest.mark.parametrize("N", [1, 2, 3])
def test_the_orbit_goal_region_converges_from_the_cold_plan(N):
    sc = orbit_problem(N)
    P = sc.problem.with_constraints(*variant("orbit", "goal region").build(sc))
    res = solve_sqp(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(), None, min_first_interval=sc.dt)
    assert res.success and res.constraint_violation <= 1e-6, res
    assert res.nit < SQPOptions().max_iter


@pytest.mark.parametrize("env,x0", [("gap", (3.5, 0.2, 0.3)), ("zigzag", (2.0, 0.5, 0.5))])
@pytest.mark.parametrize("name", ["clearance + cost", "clearance only"])
def test_the_hard_clearance_is_met_from_the_cold_plan(env, x0, name):
    sc = navigation_problem(env, 2, **({"rho3": 0.0} if name == "clearance only" else {}))
    P = sc.problem.with_constraints(*variant("navigation", name).build(sc))
    x0 = np.asarray(x0)
    res = solve_sqp(P, x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(x0), min_first_interval=sc.dt)
    assert res.success and res.constraint_violation <= 1e-6, res
    assert res.nit <= 100


def test_a_start_inside_the_margin_is_locally_infeasible_not_a_crash():
    """Forest from (2, 0): the robot already is 0.444 m from the first tree's sensed surface (margin 0.45)."""
    sc = navigation_problem("forest", 2)
    P = sc.problem.with_constraints(*variant("navigation", "clearance + cost").build(sc))
    x0 = np.array([2.0, 0.0, 0.0])
    res = solve_sqp(P, x0, 0.0, sc.theta0, sc.initial_tau(), sc.sense(x0), min_first_interval=sc.dt)
    assert res.status == SQPStatus.LOCALLY_INFEASIBLE and res.nit <= 100, res
    assert 0.0 < res.constraint_violation < 0.05


def _sine_curve():
    r"""x' = theta on [0, 1] from 0, cost 0.1 |theta|^2 - x_1(1), s.t. x_2(1) = sin(2 x_1(1)) as two inequalities.

    Along the curve the cost is :math:`F(s) = 0.1 (s^2 + \sin^2 2s) - s` with :math:`s = x_1(1) = \theta_1`;
    its KKT points solve :math:`F'(s) = 0.2 s + 0.2 \sin 4s - 1 = 0`. The optimum lies several units along
    a curved boundary from the starts below, which every step must follow.
    """
    beh = Behavior(lambda x, th: th.copy(), 2, jac_x=lambda x, th: np.zeros((2, 2)),
                   jac_params=lambda x, th: np.eye(2))

    def jac(x, env):
        c = 2.0 * np.cos(2.0 * x[0])
        return np.array([[-c, 1.0], [c, -1.0]])

    curve = TerminalConstraint(lambda x, env: np.array([x[1] - np.sin(2.0 * x[0]), np.sin(2.0 * x[0]) - x[1]]),
                               jac, name="x2 = sin(2 x1)")
    return SwitchedProblem([beh], lambda x, th, env: 0.1 * float(th @ th), lambda x, env: -x[0], horizon=1.0,
                           params_lower=[-5.0, -5.0], params_upper=[5.0, 5.0], steps_per_interval=4,
                           constraints=[curve])


_CURVE_STARTS = [(0.0, 0.0), (0.5, 0.8), (-1.0, 0.5)]


@pytest.mark.parametrize("max_soc", [1, 4])
@pytest.mark.parametrize("start", _CURVE_STARTS)
def test_a_converged_status_is_a_kkt_point(start, max_soc):
    """Success only at a KKT point: along the curve F'(s) = 0, on it to the tolerance.

    With one correction per step the region used to shrink to 1e-13 at s = 2.62 (F' = -0.65) and a QP step
    "strictly inside" that region by rounding was reported CONVERGED; the step of the initial region now
    has to certify it, and the stall is NO_DESCENT.
    """
    res = solve_sqp(_sine_curve(), np.zeros(2), 0.0, [np.array(start)], [], options=SQPOptions(max_soc=max_soc))
    s, y = res.theta[0]
    if res.success:
        assert abs(0.2 * s + 0.2 * np.sin(4.0 * s) - 1.0) <= 1e-4, res
        assert abs(y - np.sin(2.0 * s)) <= 1e-6, res
    else:
        assert res.status in (SQPStatus.NO_DESCENT, SQPStatus.MAX_ITER), res


@pytest.mark.parametrize("start", [(0.0, 0.0), (-1.0, 0.5)])
def test_repeated_corrections_follow_a_curved_boundary_to_the_optimum(start):
    """Default options reach the optimum several units along the curve: F'(s*) = 0 at s* = 4.7703.

    With one correction per step (``max_soc=1``) the same starts stall at s = 3.56 and 0.40 after 200
    iterations: each corrected trial keeps a residual violation that the penalty weight makes costly, so
    the region never grows.
    """
    from scipy.optimize import brentq

    s_star = brentq(lambda s: 0.2 * s + 0.2 * np.sin(4.0 * s) - 1.0, 4.6, 4.9)
    res = solve_sqp(_sine_curve(), np.zeros(2), 0.0, [np.array(start)], [])
    assert res.status == SQPStatus.CONVERGED and res.nit <= 60, res
    assert res.theta[0][0] == pytest.approx(s_star, abs=1e-5)
    assert res.constraint_violation <= 1e-6

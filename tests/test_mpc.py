"""The receding-horizon controller: shift, warm start, fallbacks, closed-loop properties."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem, orbit_problem

import sqpbmpc
from sqpbmpc import InvalidArgumentError, MPCController, SQPOptions, simulate_closed_loop
from sqpbmpc.experiments.cases import Case
from sqpbmpc.experiments.runner import run_case


def ordered_and_bounded(problem, t, theta, tau, s_lo=0.0):
    th = np.concatenate(theta)
    ok = np.all(th >= problem.params_lower) and np.all(th <= problem.params_upper)
    if len(tau):
        ok = ok and tau[0] >= t + s_lo and tau[-1] <= t + problem.horizon and np.all(np.diff(tau) >= 0)
    return bool(ok)


def test_shift_retires_passed_intervals_and_keeps_length():
    sc = navigation_problem("forest", 3)
    ctl = MPCController(sc.problem, 0.1, theta0=sc.theta0)
    ctl._theta = [np.array([1.0, 0.1 * i]) for i in range(4)]
    ctl._tau = np.array([0.05, 0.15, 2.0])
    theta, tau, _ = ctl.shifted_plan(0.1)
    # tau_1 = 0.05 has passed: interval 0 retires, the rest move up, a zero-length one is appended.
    np.testing.assert_array_equal([th[1] for th in theta], [0.1, 0.1 * 2, 0.1 * 3, 0.1 * 3])
    assert len(theta) == 4 and tau.shape == (3,)
    assert tau[0] >= 0.1 + 0.1  # projected to the first-interval minimum
    assert tau[-1] == 0.1 + sc.problem.horizon
    assert ordered_and_bounded(sc.problem, 0.1, theta, tau, 0.1)


def test_shift_moves_the_hessian_blocks():
    sc = navigation_problem("forest", 2)
    ctl = MPCController(sc.problem, 0.1, theta0=sc.theta0)
    n = sc.problem.layout.size
    B = np.arange(n * n, dtype=float).reshape(n, n)
    ctl._theta = [np.ones(2)] * 3
    ctl._tau = np.array([0.05, 1.0])
    ctl._hessian = B
    _, _, B2 = ctl.shifted_plan(0.1)
    # theta_1 (columns 2, 3) becomes theta_0; s_2 (column 7) becomes s_1 (column 6).
    np.testing.assert_array_equal(B2[:2, :2], B[2:4, 2:4])
    assert B2[6, 6] == B[7, 7] and B2[0, 6] == B[2, 7]


@pytest.mark.parametrize("name", ["orbit", "navigation"])
def test_steps_are_feasible_and_warm_started(name):
    sc = orbit_problem(2) if name == "orbit" else navigation_problem("zigzag", 2)
    ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, options=SQPOptions(max_iter=25))
    log = simulate_closed_loop(ctl, sc.x0, 0.0, 2.0, sc.sense, sc.clearance, sc.robot_radius)
    assert log.max_constraint_violation == 0.0
    nit = log.column("nit")
    assert np.median(nit[1:]) < nit[0] if name == "navigation" else nit[0] == 25 > nit[1:].min()  # orbit: budget-bound
    for r in log.rows:
        assert r["ok"] and np.all(np.isfinite(r["theta"]))
        assert ordered_and_bounded(sc.problem, r["t"], r["plan_theta"], r["tau"], sc.dt)


def test_failed_sqp_returns_shifted_previous_plan():
    sc = navigation_problem("forest", 2)
    ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0)
    first = ctl.step(sc.x0, 0.0, sc.sense(sc.x0))
    assert first.ok

    def explode(problem):
        raise RuntimeError("backend down")

    broken = MPCController(sc.problem, sc.dt, qp_solver=explode, theta0=sc.theta0,
                           options=SQPOptions(qp_fallbacks=()))
    broken._theta, broken._tau = first.plan_theta, first.plan_tau
    x1 = sc.x0 + np.array([0.1, 0.0, 0.0])
    st = broken.step(x1, 0.1, sc.sense(x1))
    # No backend works: the SQP still returns a feasible plan (gradient steps) and says so.
    assert st.result.qp_failures >= 1 and "gradient" in st.result.fallbacks
    assert ordered_and_bounded(sc.problem, 0.1, st.plan_theta, st.plan_tau, sc.dt)


def test_unsimulable_state_keeps_previous_plan():
    blow = sqpbmpc.Behavior(lambda x, th: th[0] * x**3, 1)
    P = sqpbmpc.SwitchedProblem([blow, blow], lambda x, th, e: 0.0, lambda x, e: float(x @ x), 2.0,
                                params_lower=[0.1], params_upper=[1.0])
    ctl = MPCController(P, 0.1)
    ok = ctl.step([0.1], 0.0)
    assert ok.ok
    bad = ctl.step([1e3], 0.1)  # blows up for every parameter in the bounds
    assert not bad.ok and "kept the previous plan" in bad.message
    assert np.all(np.isfinite(bad.theta)) and ordered_and_bounded(P, 0.1, bad.plan_theta, bad.plan_tau, 0.1)
    again = ctl.step([0.1], 0.2)
    assert again.ok  # the next step recovers


def test_zero_first_interval_applies_the_interval_that_holds_t():
    """With the first-interval minimum switched off, a collapsed first interval is skipped."""
    costly = sqpbmpc.Behavior(lambda x, th: np.zeros(1) + th[0], 1)
    go = sqpbmpc.Behavior(lambda x, th: np.ones(1) * th[0], 1)
    P = sqpbmpc.SwitchedProblem([costly, go], [lambda x, th, e: 5.0 + 0.5 * th[0] ** 2,
                                               lambda x, th, e: 0.5 * (th[0] - 1.0) ** 2],
                                lambda x, e: 0.0, 1.0, params_lower=[[-1.0], [-2.0]], params_upper=[[1.0], [2.0]])
    step = MPCController(P, 0.1, min_first_interval=0.0).step([0.0], 0.0)
    assert step.plan_tau[0] == 0.0  # the costly first interval collapses
    assert step.behavior == 1 and step.theta[0] == pytest.approx(1.0, abs=1e-6)
    step = MPCController(P, 0.1).step([0.0], 0.0)  # default: the applied behavior lasts dt
    assert step.plan_tau[0] == pytest.approx(0.1) and step.behavior == 0


def test_controller_validation():
    sc = orbit_problem(1)
    with pytest.raises(InvalidArgumentError, match="dt"):
        MPCController(sc.problem, 0.0)
    with pytest.raises(InvalidArgumentError, match="dt"):
        MPCController(sc.problem, 10.0)
    with pytest.raises(sqpbmpc.UnknownSolverError):
        MPCController(sc.problem, 0.1, qp_solver="nope")
    ctl = MPCController(sc.problem, 0.1)
    with pytest.raises(InvalidArgumentError, match=r"^x contains non-finite"):  # step's own names: x, t
        ctl.step([np.nan, 0, 0], 0.0)
    with pytest.raises(InvalidArgumentError, match=r"^t must be finite"):
        ctl.step(sc.x0, np.inf)


def _last_window_ok(summary):
    return summary["final_radius_error"] <= 0.1 and summary["final_speed_error"] <= 0.1


@pytest.mark.slow
@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_orbit_is_reached(n):
    res = run_case(Case("orbit", None, n), progress=False)
    s = res.summary
    assert s["max_constraint_violation"] == 0.0
    assert _last_window_ok(s), s
    assert s["success"]


@pytest.mark.slow
@pytest.mark.parametrize("env", ["forest", "gap", "zigzag"])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_navigation_reaches_goal_without_collision(env, n):
    s = run_case(Case("navigation", env, n), progress=False).summary
    assert s["max_constraint_violation"] == 0.0
    assert s["reached_goal"] and not s["collision"], s


def test_a_controller_compiles_when_built_and_warmup_changes_no_step():
    sc = navigation_problem("gap", 2)
    assert sc.problem.state_dim == 3
    built = MPCController(sc.problem, sc.dt, theta0=sc.theta0)
    assert built.compile_time is not None and built.compile_time > 0.0 and built.plan is None
    # A problem that declares no state length is warmed up only on request; the steps are the same bits.
    P = sqpbmpc.SwitchedProblem([sqpbmpc.Behavior(b.dynamics, b.n_params, b.jac_x, b.jac_params)
                                 for b in sc.problem.behaviors], list(sc.problem.running_costs),
                                sc.problem.terminal_cost, sc.problem.horizon, params_lower=sc.problem.params_lower,
                                params_upper=sc.problem.params_upper, steps_per_interval=20)
    assert P.state_dim is None
    cold, warm = MPCController(P, sc.dt, theta0=sc.theta0), MPCController(P, sc.dt, theta0=sc.theta0)
    assert cold.compile_time is None
    with pytest.raises(InvalidArgumentError, match="warmup needs a state x"):
        warm.warmup()
    assert warm.warmup(sc.x0, sc.sense(sc.x0)) > 0.0
    for k in range(3):
        a, b = cold.step(sc.x0, 0.1 * k, sc.sense(sc.x0)), warm.step(sc.x0, 0.1 * k, sc.sense(sc.x0))
        np.testing.assert_array_equal(a.plan_tau, b.plan_tau)
        np.testing.assert_array_equal(np.concatenate(a.plan_theta), np.concatenate(b.plan_theta))
        assert a.result.nit == b.result.nit


def test_building_a_controller_compiles_the_optimizers_small_loops_too():
    """In a fresh process: after construction the projection and the BFGS update are compiled (no step pays it)."""
    pytest.importorskip("numba")
    code = ("import sqpbmpc, sqpbmpc.feasible as f, sqpbmpc.hessian as h\n"
            "from sqpbmpc.problems import orbit_problem\n"
            "sc = orbit_problem(1)\n"
            "assert f._project_kernel._impl is None and h._damped_update._impl is None\n"
            "sqpbmpc.MPCController(sc.problem, sc.dt, theta0=sc.theta0)\n"
            "print(f._project_kernel._impl is not None, h._damped_update._impl is not None)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True"]


def test_the_warm_up_leaves_the_multistart_as_reset_does():
    """The optimizer run of warmup() draws no seeds that the first step would miss: first step == step after reset."""
    sc = navigation_problem("forest", 2)
    ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, env_filter=sc.env_filter, multistart=sc.multistart)
    first = ctl.step(sc.x0, 0.0, sc.sense(sc.x0))
    seen = dict(ctl.multistart.last)
    ctl.reset()
    again = ctl.step(sc.x0, 0.0, sc.sense(sc.x0))
    assert seen == ctl.multistart.last and seen["seeds"] > 0
    np.testing.assert_array_equal(first.plan_tau, again.plan_tau)
    assert first.result.fun == again.result.fun

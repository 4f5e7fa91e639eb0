"""The closed-loop simulator: RK4 plant and cost against exact solutions, logging, stop, collisions, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

import sqpbmpc
from sqpbmpc import InvalidArgumentError, MPCController, simulate_closed_loop

DT = 0.1
A = np.array([[-0.5, 2.0], [-2.0, -0.5]])
BU = np.array([0.0, 1.0])
X0 = np.array([1.0, 0.5])


def linear_problem():
    """x' = A x + b u with the input u = theta (one parameter in [-1, 1]), L = |x|^2 + 0.1 u^2."""
    beh = sqpbmpc.Behavior(lambda x, th: A @ x + BU * th[0], 1, jac_x=lambda x, th: A,
                           jac_params=lambda x, th: BU[:, None])
    return sqpbmpc.SwitchedProblem([beh], lambda x, th, e: float(x @ x) + 0.1 * th[0] ** 2,
                                   lambda x, e: float(x @ x), 1.0, params_lower=[-1.0], params_upper=[1.0],
                                   steps_per_interval=10)


def free_flight(v=(1.0, 0.0)):
    """x' = v, no parameters and no switch times: the controller has nothing to choose."""
    v = np.asarray(v, dtype=float)
    beh = sqpbmpc.Behavior(lambda x, th: v.copy(), 0)
    return sqpbmpc.SwitchedProblem([beh], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 1.0)


def run_linear(substeps, duration=1.0, t0=0.0, **kw):
    return simulate_closed_loop(MPCController(linear_problem(), DT), X0, t0, duration, substeps=substeps, **kw)


def exact_linear(log, x0=X0):
    """The true trajectory under the logged inputs (held for one period each), and int L dt, by DOP853."""
    sub = (len(log.t) - 1) // len(log.rows)
    y = np.append(np.asarray(x0, dtype=float), 0.0)
    xs = [y[:2].copy()]
    for row in log.rows:
        u = float(row["theta"][0])
        t0 = row["t"]
        sol = solve_ivp(lambda t, w, u=u: np.append(A @ w[:2] + BU * u, w[:2] @ w[:2] + 0.1 * u * u), (t0, t0 + DT),
                        y, method="DOP853", rtol=1e-13, atol=1e-15, t_eval=t0 + DT * np.arange(1, sub + 1) / sub)
        assert sol.success
        xs.extend(sol.y[:2].T)
        y = sol.y[:, -1]
    return np.array(xs), float(y[2])


def test_fine_trajectory_and_cost_are_the_exact_solution_to_rk4_accuracy():
    log = run_linear(20, t0=2.0)
    X, cost = exact_linear(log)
    assert log.x.shape == X.shape == (10 * 20 + 1, 2)
    assert np.abs(log.x - X).max() <= 1e-9  # RK4 with h = 5e-3: ~1e-10 here
    assert log.closed_loop_cost == pytest.approx(cost, rel=1e-9, abs=0.0)
    # The inputs did change from step to step (the loop is closed), and within the bounds.
    u = log.column("theta")[:, 0]
    assert np.ptp(u) > 0.1 and np.all(np.abs(u) <= 1.0)


def test_halving_the_step_divides_the_error_by_sixteen():
    errs, cost_errs = [], []
    for sub in (4, 8):
        log = run_linear(sub)
        X, cost = exact_linear(log)
        errs.append(np.abs(log.x - X).max())
        cost_errs.append(abs(log.closed_loop_cost - cost))
    assert errs[1] > 1e-12 and cost_errs[1] > 1e-12  # well above rounding
    assert 12.0 < errs[0] / errs[1] < 20.0, errs
    assert 12.0 < cost_errs[0] / cost_errs[1] < 20.0, cost_errs


def test_autonomous_linear_plant_matches_the_matrix_exponential():
    beh = sqpbmpc.Behavior(lambda x, th: A @ x, 0)
    P = sqpbmpc.SwitchedProblem([beh], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 1.0)
    errs = []
    for sub in (5, 10):
        log = simulate_closed_loop(MPCController(P, DT), X0, 0.0, 0.5, substeps=sub)
        exact = np.array([expm(A * t) @ X0 for t in log.t])
        errs.append(np.abs(log.x - exact).max())
    assert errs[0] <= 1e-6 and 12.0 < errs[0] / errs[1] < 20.0, errs


def test_log_times_rows_and_owners():
    sub, t0 = 5, 3.0
    log = run_linear(sub, duration=0.8, t0=t0)
    n_steps = 8
    assert len(log.rows) == n_steps and not log.stopped_early
    np.testing.assert_allclose(log.t, t0 + DT / sub * np.arange(n_steps * sub + 1), rtol=0, atol=1e-12)
    assert log.x.shape == (n_steps * sub + 1, 2)
    np.testing.assert_array_equal(log.x[0], X0)
    np.testing.assert_array_equal(log.sample_step, np.concatenate(([0], np.repeat(np.arange(n_steps), sub))))
    for k, row in enumerate(log.rows):
        assert row["step"] == k
        assert row["t"] == pytest.approx(t0 + k * DT, abs=1e-12)
        np.testing.assert_array_equal(row["x"], log.x[k * sub])  # the state the step planned from
        assert row["ok"] and row["behavior"] == 0 and row["plan_violation"] == 0.0
    assert log.max_constraint_violation == 0.0
    assert log.status_counts == {"converged": n_steps} and log.fault_counts == {}
    assert len(log.plans) == n_steps and log.plans[0][0] == t0


def test_number_of_rows_follows_the_duration():
    for duration, n in ((0.1, 1), (0.3, 3), (0.7, 7)):
        log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, duration, substeps=2)
        assert len(log.rows) == n and log.x.shape == (2 * n + 1, 2)
        np.testing.assert_allclose(log.x[-1], [n * DT, 0.0], rtol=0, atol=1e-12)


def test_cost_of_a_polynomial_trajectory_is_exact():
    """x = t e_1 and L = |x|^2: RK4 integrates t^2 exactly, int_0^2 t^2 dt = 8/3."""
    log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 2.0, substeps=3)
    assert log.closed_loop_cost == pytest.approx(8.0 / 3.0, rel=1e-13)
    np.testing.assert_allclose(log.x[:, 0], log.t, rtol=0, atol=1e-12)


def test_stop_ends_the_run_early():
    calls = []

    def stop(t, x):
        calls.append((t, x.copy()))
        return x[0] >= 0.5 - 1e-9

    log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 3.0, stop=stop, substeps=4)
    assert log.stopped_early
    assert len(log.rows) == 5 and log.x.shape == (5 * 4 + 1, 2)
    assert log.t[-1] == pytest.approx(0.5, abs=1e-12) and log.x[-1, 0] == pytest.approx(0.5, abs=1e-12)
    # Checked after every step, with the time and state at the end of the step.
    assert [c[0] for c in calls] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5], abs=1e-12)
    np.testing.assert_allclose(calls[-1][1], log.x[-1], atol=1e-15)
    full = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 3.0,
                                stop=lambda t, x: False, substeps=4)
    assert not full.stopped_early and len(full.rows) == 30


def circle_clearance(p):
    """Distance to a circle of radius 0.1 at (1, 0.3): 0.2 at the closest point of the path x = (t, 0)."""
    return float(np.hypot(p[0] - 1.0, p[1] - 0.3) - 0.1)


@pytest.mark.parametrize("radius, collides", [(0.25, True), (0.2 + 1e-9, True), (0.2 - 1e-9, False),
                                              (0.1, False)])
def test_collision_when_the_clearance_drops_below_the_robot_radius(radius, collides):
    log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 2.0, clearance=circle_clearance,
                               robot_radius=radius, substeps=4)
    assert log.min_clearance == pytest.approx(0.2, abs=1e-12)
    assert log.min_clearance == min(circle_clearance(x) for x in log.x[1:])
    assert log.collision is collides
    # Each row logs the clearance at the state its step started from.
    for row in log.rows:
        assert row["clearance"] == circle_clearance(row["x"])


def test_collision_between_control_steps_is_caught_at_the_fine_steps():
    """The closest approach falls between two control steps (t = 1.05): only the fine samples see it."""
    def clr(p):
        return float(np.hypot(p[0] - 1.05, p[1] - 0.3) - 0.1)

    log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 2.0, clearance=clr,
                               robot_radius=0.2 + 1e-6, substeps=2)
    assert min(r["clearance"] for r in log.rows) > 0.2 + 1e-3
    assert log.collision and log.min_clearance == pytest.approx(0.2, abs=1e-12)


def test_no_obstacles_means_infinite_clearance():
    log = simulate_closed_loop(MPCController(free_flight(), DT), [0.0, 0.0], 0.0, 0.3, substeps=2)
    assert log.min_clearance == np.inf and not log.collision
    assert all(r["clearance"] == np.inf for r in log.rows)


def test_progress_and_keep_plans():
    seen = []
    log = simulate_closed_loop(MPCController(linear_problem(), DT), X0, 0.0, 0.4, substeps=2,
                               progress=lambda k, n: seen.append((k, n)), keep_plans=False)
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert log.plans == [] and len(log.rows) == 4


def _ctl():
    return MPCController(free_flight(), DT)


@pytest.mark.parametrize("kwargs, match", [
    (dict(substeps=0), r"substeps must be a positive integer, got 0"),
    (dict(substeps=-3), r"substeps must be a positive integer, got -3"),
    (dict(substeps=2.0), r"substeps must be a positive integer, got 2\.0"),
    (dict(substeps=True), r"substeps must be a positive integer, got True"),
    (dict(duration=0.04), r"duration must cover at least one control period, got 0\.04"),
    (dict(duration=0.0), r"duration must cover at least one control period"),
    (dict(duration=-1.0), r"duration must cover at least one control period"),
    (dict(duration=np.inf), r"duration must cover at least one control period, got inf"),
    (dict(duration=np.nan), r"duration must cover at least one control period, got nan"),
    (dict(duration="long"), r"duration and robot_radius must be numbers"),
    (dict(robot_radius=None), r"duration and robot_radius must be numbers"),
    (dict(sense=3), r"sense must be callable, got int"),
    (dict(sense=None), r"sense must be callable, got NoneType"),
    (dict(clearance="wall"), r"clearance must be callable, got str"),
    (dict(stop=True), r"stop must be callable, got bool"),
    (dict(progress=1.0), r"progress must be callable, got float"),
    (dict(controller="mpc"), r"controller must be an MPCController"),
    (dict(x0=[0.0, np.nan]), r"x0"),
    (dict(t0=np.inf), r"t0"),
])
def test_bad_arguments_are_rejected(kwargs, match):
    args = dict(controller=_ctl(), x0=[0.0, 0.0], t0=0.0, duration=1.0)
    args.update(kwargs)
    with pytest.raises(InvalidArgumentError, match=match):
        simulate_closed_loop(**args)


@pytest.mark.parametrize("duration", [0.06, 0.099, 0.1 * (1 - 1e-12)])
def test_duration_between_half_and_one_period_is_rejected(duration):
    with pytest.raises(InvalidArgumentError, match="duration must cover at least one control period"):
        simulate_closed_loop(_ctl(), [0.0, 0.0], 0.0, duration)


@pytest.mark.parametrize("duration, n", [(0.1, 1), (0.15, 1), (0.25, 2), (0.3, 3), (0.39, 3), (0.7, 7),
                                         (1.0 - 1e-9, 9), (20.0, 200)])
def test_the_run_covers_the_whole_periods_that_fit_in_the_duration(duration, n):
    """floor(duration / dt), with a few ulps of slack: 0.3 / 0.1 = 2.9999999999999996 is three periods."""
    assert (duration, n) != (0.3, 3) or math.floor(duration / DT) == 2  # the case the slack is for
    log = simulate_closed_loop(_ctl(), [0.0, 0.0], 0.0, duration, substeps=1, keep_plans=False)
    assert len(log.rows) == n and log.t[-1] == pytest.approx(n * DT, abs=1e-12) and log.t[-1] <= duration + 1e-12


def test_time_dependent_symbolic_parts_see_the_absolute_time_in_the_closed_loop():
    """x' = v t and L = t^2 (v pinned at 1): x(T) = x0 + T^2/2 and the cost T^3/3, exact for RK4."""
    sp = pytest.importorskip("sympy")
    from sqpbmpc import symbolic

    x, v = sp.symbols("x v")
    beh = symbolic.behavior([x], [v], [v * symbolic.t], name="ramp")
    cost = symbolic.running_cost([x], [v], symbolic.t ** 2)
    P = sqpbmpc.SwitchedProblem([beh], cost, symbolic.terminal_cost([x], 0 * x), 0.5, params_lower=[1.0],
                                params_upper=[1.0])
    ctl = sqpbmpc.MPCController(P, 0.1)
    log = sqpbmpc.simulate_closed_loop(ctl, [0.25], 0.0, 1.0)
    assert log.x[-1, 0] == pytest.approx(0.25 + 0.5, rel=1e-12)
    assert log.closed_loop_cost == pytest.approx(1.0 / 3.0, rel=1e-12)

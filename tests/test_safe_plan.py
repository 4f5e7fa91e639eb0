"""The safe fallback in closed loop: a plan violating the nonlinear constraints is never applied silently.

At every step whose plan violates the nonlinear constraints by more than
``constraint_tol``, the controller applies the user's ``safe_plan`` if it
meets them, else the previous plan shifted if it does, else the
least-violating of these, flagged (``MPCStep.safe``, ``faults``, ``log.csv``).
The problems here are small and plain: a robot on a line, ``x' = v`` with
``v`` in [0, 1], before a wall at ``x = wall`` (a path constraint
``x - wall <= 0``; the wall is the sensor data when given), and an optimizer
that pushes the SQP's plan into the wall on demand.
"""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem
from sqpbmpc.problems.navigation import clearance_constraint, surface_distance

import sqpbmpc
from sqpbmpc import (
    Behavior,
    InvalidArgumentError,
    MPCController,
    PathConstraint,
    RunningCost,
    SQPBMPCError,
    SQPOptimizer,
    SwitchedProblem,
    TerminalCost,
    simulate_closed_loop,
)
from sqpbmpc.adjoint import nonlinear_constraints
from sqpbmpc.mpc import STEP_FAULTS, STEP_SAFE, nonlinear_violation

DT = 0.1
WALL = 1.5
MOVE = Behavior(lambda x, th: np.array([th[0]]), 1, jac_x=lambda x, th: np.zeros((1, 1)),
                jac_params=lambda x, th: np.ones((1, 1)), name="move")


def wall_problem(N: int = 1, constrained: bool = True) -> SwitchedProblem:
    """Speed 0.5 preferred, end near x = 1; the wall at ``env`` (``WALL`` without data) must not be passed."""
    L = RunningCost(lambda x, th, e: 0.5 * (th[0] - 0.5) ** 2, grad_x=lambda x, th, e: np.zeros(1),
                    grad_params=lambda x, th, e: np.array([th[0] - 0.5]))
    Psi = TerminalCost(lambda x, e: 0.5 * (x[0] - 1.0) ** 2, lambda x, e: np.array([x[0] - 1.0]))
    wall = PathConstraint(lambda x, th, e: np.array([x[0] - (WALL if e is None else e)]),
                          grad_x=lambda x, th, e: np.array([[1.0]]), grad_params=lambda x, th, e: np.zeros((1, 1)),
                          rho=50.0, name="before the wall")
    return SwitchedProblem([MOVE] * (N + 1), L, Psi, 2.0, params_lower=[0.0], params_upper=[1.0],
                           steps_per_interval=10, constraints=[wall] if constrained else [])


class Push:
    """The SQP, its plan pushed to full speed (``v = 1`` everywhere) from time ``start`` on; raising from ``fail``."""

    def __init__(self, start: float = 0.0, fail: float = math.inf):
        self.inner, self.start, self.fail, self.calls = SQPOptimizer(), start, fail, 0

    def __call__(self, problem, x0, t0, theta0, tau0, env=None, **kw):
        self.calls += 1
        if t0 >= self.fail:
            raise SQPBMPCError("this optimizer is broken now")
        res = self.inner(problem, x0, t0, theta0, tau0, env, **kw)
        if t0 < self.start:
            return res
        theta = [np.ones(1) for _ in res.theta]
        z = np.concatenate(theta + [res.tau - t0])
        h, _ = nonlinear_constraints(problem.evaluate(x0, t0, z, env))  # reported honestly, as the SQP does
        return dataclasses.replace(res, theta=theta, constraint_violation=max(0.0, float(np.max(h, initial=0.0))))


def stop(x, t, env):
    """Stand still: ``v = 0``, switch times evenly spaced (N = 1: one, in the middle)."""
    return [np.zeros(1), np.zeros(1)], np.array([t + 1.0])


def positions(P: SwitchedProblem, x, t, theta, tau, env=None) -> np.ndarray:
    """The plan's simulated positions at every grid node (a check of the wall independent of the KS aggregate)."""
    z = np.concatenate([np.asarray(th, dtype=float) for th in theta] + [np.asarray(tau) - t])
    return P.evaluate(np.asarray(x, dtype=float), t, z, env).trajectory.x[:, 0]


def assert_never_silent(ctl: MPCController, step) -> None:
    """A step applies a plan within constraint_tol, or says that no plan was known to be: ``safe = "none"``."""
    assert step.safe in STEP_SAFE and set(step.faults) <= set(STEP_FAULTS)
    if step.constraint_violation > ctl.constraint_tol:
        assert step.safe == "none" and "no-safe-plan" in step.faults, step.message
    if step.safe:
        assert "nonlinear-violation" in step.faults


# ----------------------------------------------------------------------------- the measure
def test_the_violation_is_the_constraint_itself_which_the_sqps_aggregate_bounds():
    P = wall_problem()
    ctl = MPCController(P, DT)
    st = ctl.step([0.0], 0.0)
    assert st.safe == "" and st.faults == () and st.constraint_violation <= ctl.constraint_tol
    # The controller checks the constraint at every node; the SQP's KS aggregate bounds it from above.
    v = nonlinear_violation(P, [0.0], 0.0, st.result.theta, st.result.tau)
    assert v == max(0.0, float(np.max(positions(P, [0.0], 0.0, st.result.theta, st.result.tau)[1:] - WALL)))
    assert v <= st.result.constraint_violation + 1e-15
    assert st.constraint_violation == v
    # Full speed for 2 s ends at x = 2, past the wall at 1.5 by the largest node value; the aggregate says more.
    full = ([np.ones(1)] * 2, [1.0])
    assert nonlinear_violation(P, [0.0], 0.0, *full) == pytest.approx(2.0 - WALL, abs=1e-12)
    ks, _ = nonlinear_constraints(P.evaluate(np.zeros(1), 0.0, np.array([1.0, 1.0, 1.0])))
    assert ks[0] > 2.0 - WALL
    assert nonlinear_violation(P, [0.0], 0.0, *full, env=3.0) == 0.0  # the wall moved away
    assert nonlinear_violation(P, [0.0], 0.0, [np.ones(1)], [1.0]) == math.inf  # malformed
    assert nonlinear_violation(P, [0.0], 0.0, [np.full(1, np.nan)] * 2, [1.0]) == math.inf
    with pytest.raises(InvalidArgumentError):
        nonlinear_violation(P, [np.nan], 0.0, [np.ones(1)] * 2, [1.0])
    assert ctl.constraint_tol == ctl.options.constraint_tol == 1e-6  # the SQP's own test by default


def test_the_node_maximum_has_no_jacobian():
    P = wall_problem()
    ev = P.evaluate(np.zeros(1), 0.0, np.array([0.5, 0.5, 1.0]))
    with pytest.raises(InvalidArgumentError):
        nonlinear_constraints(ev, jacobian=True, aggregate=False)


# ----------------------------------------------------------------------------- (1) the safe plan
def test_a_violating_plan_is_replaced_by_the_safe_plan():
    P = wall_problem()
    ctl = MPCController(P, DT, optimizer=Push(), safe_plan=stop)
    st = ctl.step([0.0], 0.0)
    # The optimizer's plan runs into the wall...
    assert st.result is not None and np.array_equal(st.result.theta[0], [1.0])
    assert nonlinear_violation(P, [0.0], 0.0, st.result.theta, st.result.tau) > 0.4
    # ... so the safe plan is applied, flagged, and it meets the constraint.
    assert st.safe == "safe_plan" and st.ok and st.status == "converged"
    assert "nonlinear-violation" in st.faults and "no-safe-plan" not in st.faults
    assert "violates the nonlinear constraints" in st.message and "applied the safe plan" in st.message
    assert np.array_equal(st.theta, [0.0]) and np.array_equal(st.plan_tau, [1.0])
    assert st.constraint_violation <= ctl.constraint_tol
    assert positions(P, [0.0], 0.0, st.plan_theta, st.plan_tau).max() <= WALL
    assert ctl.plan_is_valid(0.0, st.plan_theta, st.plan_tau)
    assert_never_silent(ctl, st)


def test_in_closed_loop_the_robot_stays_clear_and_every_fallback_is_counted():
    P = wall_problem()
    ctl = MPCController(P, DT, optimizer=Push(start=0.3), safe_plan=stop)
    log = simulate_closed_loop(ctl, [0.0], 0.0, 1.0)
    assert [r["safe"] for r in log.rows] == [""] * 3 + ["safe_plan"] * 7
    assert log.safe_counts == {"safe_plan": 7} and log.fault_counts["nonlinear-violation"] == 7
    assert log.max_nonlinear_violation <= ctl.constraint_tol
    assert max(r["optimizer_violation"] for r in log.rows) > 0.4  # what the optimizer left
    assert all(r["constraint_violation"] <= ctl.constraint_tol for r in log.rows)
    # The plant follows the applied plan: it moves for 0.3 s, then stands.
    assert np.all(log.x[log.t >= 0.3 - 1e-12, 0] == log.x[np.searchsorted(log.t, 0.3 - 1e-12), 0])
    assert log.x[-1, 0] < 0.3


# ----------------------------------------------------------------------------- (2) the previous plan
def test_without_a_safe_plan_the_feasible_previous_plan_is_applied():
    P = wall_problem()
    ctl = MPCController(P, DT, optimizer=Push(start=0.1))
    first = ctl.step([0.0], 0.0)
    assert first.safe == "" and first.constraint_violation <= ctl.constraint_tol
    x = np.array([0.1 * first.theta[0]])
    theta, tau, _ = ctl.shifted_plan(0.1)  # what the controller would hold
    st = ctl.step(x, 0.1)
    assert st.safe == "previous" and st.faults == ("nonlinear-violation",)
    assert "applied the previous plan, shifted" in st.message
    assert all(np.array_equal(a, b) for a, b in zip(st.plan_theta, theta)) and np.array_equal(st.plan_tau, tau)
    assert st.constraint_violation <= ctl.constraint_tol
    assert positions(P, x, 0.1, st.plan_theta, st.plan_tau).max() <= WALL
    assert_never_silent(ctl, st)


def test_the_safe_plan_comes_before_the_previous_plan():
    ctl = MPCController(wall_problem(), DT, optimizer=Push(start=0.1), safe_plan=stop)
    ctl.step([0.0], 0.0)
    assert ctl.step([0.05], 0.1).safe == "safe_plan"


def test_a_held_plan_is_checked_against_the_new_data_too():
    """The optimizer fails and the wall has come closer: the held plan would hit it, the safe plan does not."""
    P = wall_problem()
    ctl = MPCController(P, DT, optimizer=Push(start=math.inf, fail=0.1), safe_plan=stop)
    assert ctl.step([0.0], 0.0, WALL).safe == ""
    st = ctl.step([0.05], 0.1, 0.5)
    assert st.status == "held" and not st.ok and st.safe == "safe_plan"
    assert "the held plan violates" in st.message and st.constraint_violation <= ctl.constraint_tol
    assert positions(P, [0.05], 0.1, st.plan_theta, st.plan_tau).max() <= 0.5
    # Without a safe plan nothing is known to meet it: flagged.
    ctl = MPCController(P, DT, optimizer=Push(start=math.inf, fail=0.1))
    ctl.step([0.0], 0.0, WALL)
    st = ctl.step([0.05], 0.1, 0.5)
    assert st.status == "held" and st.safe == "none" and "no-safe-plan" in st.faults
    assert st.constraint_violation > 0.4
    assert_never_silent(ctl, st)


# ----------------------------------------------------------------------------- (3) neither: flagged
@pytest.mark.parametrize("with_safe_plan", [True, False])
def test_when_no_plan_meets_the_constraints_the_least_violating_is_applied_and_flagged(with_safe_plan):
    P = wall_problem()
    x0 = [WALL + 0.1]  # already past the wall: every plan violates, standing still least
    ctl = MPCController(P, DT, optimizer=Push(), safe_plan=stop if with_safe_plan else None)
    candidates = {"optimizer": None, "previous": ctl.shifted_plan(0.0)[:2], "safe_plan": stop(x0, 0.0, None)}
    st = ctl.step(x0, 0.0)
    candidates["optimizer"] = (st.result.theta, st.result.tau)
    if not with_safe_plan:
        del candidates["safe_plan"]
    v = {k: nonlinear_violation(P, x0, 0.0, *plan) for k, plan in candidates.items()}
    assert min(v.values()) > ctl.constraint_tol
    assert st.safe == "none" and {"nonlinear-violation", "no-safe-plan"} <= set(st.faults)
    assert st.constraint_violation == min(v.values()) > 0.0
    least = min(v, key=v.get)
    assert least == ("safe_plan" if with_safe_plan else "previous")
    assert all(np.array_equal(a, b) for a, b in zip(st.plan_theta, candidates[least][0]))
    assert "least-violating" in st.message
    assert_never_silent(ctl, st)


def test_a_closed_loop_never_applies_a_violating_plan_silently():
    """Into the wall and past it: every step either meets the constraint or is flagged."""
    ctl = MPCController(wall_problem(), DT, optimizer=Push())
    log = simulate_closed_loop(ctl, [1.0], 0.0, 2.0)
    assert log.safe_counts.get("none", 0) > 0
    for r in log.rows:
        flagged = r["safe"] == "none" and "no-safe-plan" in r["faults"].split(";")
        assert r["constraint_violation"] <= ctl.constraint_tol or flagged, r
    assert log.max_nonlinear_violation == max(r["constraint_violation"] for r in log.rows) > 0.0


# ----------------------------------------------------------------------------- the restart from the safe plan
class Budget:
    """The SQP with no iteration from a start other than the stop plan (status MAX_ITER: not certified)."""

    def __init__(self, from_stop: int | None = None):
        self.inner, self.from_stop, self.starts = SQPOptimizer(), from_stop, []

    def __call__(self, problem, x0, t0, theta0, tau0, env=None, *, options, hessian=None, **kw):
        at_stop = all(np.array_equal(th, [0.0]) for th in theta0)
        self.starts.append(("stop" if at_stop else "warm", hessian is None))
        budget = self.from_stop if at_stop else 0
        if budget is not None:
            options = options.with_budget(budget)
        return self.inner(problem, x0, t0, theta0, tau0, env, options=options, hessian=hessian, **kw)


def test_a_result_that_is_not_certified_is_optimized_again_from_the_safe_plan():
    P = wall_problem()
    opt = Budget()
    ctl = MPCController(P, DT, optimizer=opt, safe_plan=stop)
    st = ctl.step([0.0], 0.0)
    assert opt.starts == [("warm", True), ("stop", True)]  # the restart is cold: no Hessian
    assert st.status == "converged" and st.result.success and "safe-restart" in st.faults
    assert st.safe == "" and st.constraint_violation <= ctl.constraint_tol
    assert "restarted from the safe plan" in st.message and "the restart's result applied" in st.message
    assert st.result.fun < P.cost([0.0], 0.0, *stop([0.0], 0.0, None))  # better than the safe plan itself
    assert positions(P, [0.0], 0.0, st.plan_theta, st.plan_tau).max() <= WALL
    # Switched off: the first result stands.
    opt = Budget()
    st = MPCController(P, DT, optimizer=opt, safe_plan=stop, safe_restart=False).step([0.0], 0.0)
    assert opt.starts == [("warm", True)] and st.status == "iteration-budget" and "safe-restart" not in st.faults


def test_the_restart_is_applied_only_when_it_is_better():
    """Both stop on their budget: the warm start's plan costs less than the stop plan, so it is kept."""
    P = wall_problem()
    opt = Budget(from_stop=0)
    ctl = MPCController(P, DT, optimizer=opt, safe_plan=stop)
    first = opt.inner(P, [0.0], 0.0, *ctl.initial_plan(0.0), options=ctl.options.with_budget(0),
                      min_first_interval=DT)
    st = ctl.step([0.0], 0.0)
    assert [k for k, _ in opt.starts] == ["warm", "stop"] and "safe-restart" in st.faults
    assert st.status == "iteration-budget" and "the first solve's plan kept" in st.message
    assert st.result.fun == first.fun < P.cost([0.0], 0.0, *stop([0.0], 0.0, None))
    assert all(np.array_equal(a, b) for a, b in zip(st.plan_theta, first.theta))


def test_no_restart_without_a_feasible_safe_plan_or_nonlinear_constraints():
    spy = []

    def stop_spy(x, t, env):
        spy.append(t)
        return stop(x, t, env)

    past = [WALL + 0.1]  # past the wall, where standing still violates the constraint too
    opt = Budget()
    st = MPCController(wall_problem(), DT, optimizer=opt, safe_plan=stop_spy).step(past, 0.0)
    assert len(opt.starts) == 1 and "safe-restart" not in st.faults
    assert spy == [0.0] and st.safe == "none"  # the safe plan was asked for once in the step
    for constrained, safe_plan in ((False, stop), (True, None)):
        opt = Budget()
        st = MPCController(wall_problem(constrained=constrained), DT, optimizer=opt, safe_plan=safe_plan).step(
            [0.0], 0.0)
        assert len(opt.starts) == 1 and "safe-restart" not in st.faults
    with pytest.raises(InvalidArgumentError, match="safe_restart"):
        MPCController(wall_problem(), DT, safe_restart="yes")


def test_navigation_restarts_a_locally_infeasible_first_step_from_the_stop_plan():
    """The forest's first plan with the hard clearance alone: the initial plan runs through a tree."""
    from sqpbmpc.experiments.cases import Case, build_scenario

    sc = build_scenario(Case("navigation", "forest", 2, variant="clearance only", sensor_filter=False))
    x, scan = sc.x0, sc.sense(sc.x0)
    steps = {}
    for restart in (False, True):
        ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, safe_plan=sc.safe_plan, safe_restart=restart)
        steps[restart] = ctl.step(x, 0.0, scan)
    plain, again = steps[False], steps[True]
    assert plain.result.status == sqpbmpc.SQPStatus.LOCALLY_INFEASIBLE and plain.safe == "safe_plan"
    assert again.status == "converged" and again.safe == "" and "safe-restart" in again.faults
    assert again.constraint_violation <= 1e-6 and nonlinear_violation(sc.problem, x, 0.0, again.plan_theta,
                                                                      again.plan_tau, scan) <= 1e-6
    assert again.result.fun < sc.problem.cost(x, 0.0, plain.plan_theta, plain.plan_tau, scan)  # it moves


# ----------------------------------------------------------------------------- a safe plan that is not one
def _raise_library_error(x, t, env):
    raise SQPBMPCError("no safe plan here")


GARBAGE = {
    "none": lambda x, t, env: None,
    "a number": lambda x, t, env: 3.0,
    "three items": lambda x, t, env: ([np.zeros(1)] * 2, np.array([t + 1.0]), "extra"),
    "text": lambda x, t, env: ("ab", "cd"),
    "ragged tau": lambda x, t, env: ([np.zeros(1)] * 2, [[t + 1.0], [1.0, 2.0]]),
    "one interval too few": lambda x, t, env: ([np.zeros(1)], np.array([t + 1.0])),
    "wrong parameter count": lambda x, t, env: ([np.zeros(2)] * 2, np.array([t + 1.0])),
    "scalar parameters": lambda x, t, env: ([0.0, 0.0], np.array([t + 1.0])),
    "two switch times": lambda x, t, env: ([np.zeros(1)] * 2, np.array([t + 0.5, t + 1.0])),
    "nan": lambda x, t, env: ([np.full(1, np.nan), np.zeros(1)], np.array([t + 1.0])),
    "inf switch time": lambda x, t, env: ([np.zeros(1)] * 2, np.array([np.inf])),
    "below the bounds": lambda x, t, env: ([np.full(1, -0.5), np.zeros(1)], np.array([t + 1.0])),
    "first interval too short": lambda x, t, env: ([np.zeros(1)] * 2, np.array([t + 0.5 * DT])),
    "past the horizon": lambda x, t, env: ([np.zeros(1)] * 2, np.array([t + 2.5])),
    "raises a library error": _raise_library_error,
}


@pytest.mark.parametrize("kind", list(GARBAGE))
def test_a_bad_safe_plan_is_rejected_and_reported(kind):
    P = wall_problem()
    ctl = MPCController(P, DT, optimizer=Push(), safe_plan=GARBAGE[kind])
    st = ctl.step([0.0], 0.0)  # the previous (initial) plan, at v = 0.5, ends at x = 1 < 1.5
    assert "safe-plan-invalid" in st.faults and "nonlinear-violation" in st.faults
    assert st.safe == "previous" and st.constraint_violation <= ctl.constraint_tol
    assert "safe_plan " in st.message and "rejected" in st.message
    assert ctl.plan_is_valid(0.0, st.plan_theta, st.plan_tau)
    # Without a feasible previous plan the step is flagged and still returns an exactly feasible plan.
    ctl = MPCController(P, DT, optimizer=Push(), safe_plan=GARBAGE[kind])
    st = ctl.step([WALL + 0.1], 0.0)
    assert st.safe == "none" and "safe-plan-invalid" in st.faults and "no-safe-plan" in st.faults
    assert ctl.plan_is_valid(0.0, st.plan_theta, st.plan_tau)


def test_a_safe_plan_with_a_programming_error_propagates():
    def broken(x, t, env):
        raise KeyError("oops")

    ctl = MPCController(wall_problem(), DT, optimizer=Push(), safe_plan=broken)
    with pytest.raises(KeyError):
        ctl.step([0.0], 0.0)


def test_the_safe_plan_gets_the_state_time_and_data_and_is_called_only_when_needed():
    seen = []

    def spy(x, t, env):
        seen.append((x.copy(), t, env))
        x[0] = 99.0  # its copy of the state: the controller's is not touched
        return stop(x, t, env)

    ctl = MPCController(wall_problem(), DT, optimizer=Push(start=0.1), safe_plan=spy)
    ctl.step([0.0], 0.0, WALL)
    assert seen == []
    x = np.array([0.05])
    st = ctl.step(x, 0.1, WALL)
    assert st.safe == "safe_plan" and x[0] == 0.05
    assert len(seen) == 1 and np.array_equal(seen[0][0], [0.05]) and seen[0][1:] == (0.1, WALL)


def test_without_nonlinear_constraints_nothing_changes():
    def never(x, t, env):
        raise AssertionError("the safe plan of an unconstrained problem is never called")

    P = wall_problem(constrained=False)
    runs = []
    for safe_plan in (None, never):
        ctl = MPCController(P, DT, optimizer=Push(start=0.2), safe_plan=safe_plan)
        log = simulate_closed_loop(ctl, [0.0], 0.0, 0.6)
        assert all(r["safe"] == "" and r["constraint_violation"] == 0.0 for r in log.rows)
        assert log.safe_counts == {} and log.max_nonlinear_violation == 0.0
        runs.append(log)
    assert np.array_equal(runs[0].x, runs[1].x) and runs[0].closed_loop_cost == runs[1].closed_loop_cost


def test_arguments_are_checked():
    P = wall_problem()
    with pytest.raises(InvalidArgumentError, match="safe_plan"):
        MPCController(P, DT, safe_plan="stop")
    for bad in (-1e-3, math.nan, math.inf, "tight"):
        with pytest.raises(InvalidArgumentError, match="constraint_tol"):
            MPCController(P, DT, constraint_tol=bad)
    assert MPCController(P, DT, constraint_tol=0.5).constraint_tol == 0.5
    assert MPCController(P, DT, options=sqpbmpc.SQPOptions(constraint_tol=1e-4)).constraint_tol == 1e-4


def test_a_looser_tolerance_lets_a_small_violation_through():
    P = wall_problem()
    x0 = [WALL - 0.95]  # full speed for 1 s after the switch ends 0.05 past the wall
    plan = ([np.zeros(1), np.ones(1)], np.array([1.0]))
    ctl = MPCController(P, DT, optimizer=lambda *a, **kw: dataclasses.replace(SQPOptimizer()(*a, **kw),
                                                                            theta=plan[0], tau=plan[1]))
    v = nonlinear_violation(P, x0, 0.0, *plan)
    assert 0.0 < v < 0.2
    assert ctl.step(x0, 0.0).safe != ""
    loose = MPCController(P, DT, optimizer=ctl.optimizer, constraint_tol=0.2)
    st = loose.step(x0, 0.0)
    assert st.safe == "" and st.constraint_violation == v and st.faults == ()


# ----------------------------------------------------------------------------- navigation: stop
def _nav(N: int = 2):
    sc = navigation_problem("forest", N)
    return sc, sc.problem.with_constraints(clearance_constraint(0.45))


def test_the_stop_plan_meets_the_clearance_outside_the_margin_and_not_inside():
    sc, P = _nav()
    ctl = MPCController(P, sc.dt, theta0=sc.theta0, safe_plan=sc.safe_plan)
    # The first obstacle of the forest: a circle of radius 0.6 at (3, 0.3); its surface is 1.0 m away from here.
    far = np.array([3.0 - 1.6, 0.3, 0.0])
    # 0.46 m from the sensed surface: outside the margin, where the KS aggregate of the 60 equal node values
    # still exceeds their maximum by log(60) / 200 and calls the plan violated by 0.017.
    near = np.array([3.0 - 1.06, 0.3, 0.0])
    inside = np.array([3.0 - 0.9, 0.3, 0.0])  # 0.3 m from the surface: inside the 0.45 m margin
    assert surface_distance(near, sc.sense(near)) == pytest.approx(0.46)
    for x, ok in ((far, True), (near, True), (inside, False)):
        scan = sc.sense(x)
        assert len(scan)
        theta, tau = sc.safe_plan(x, 1.0, scan)
        assert all(np.array_equal(th, [0.0, 0.0]) for th in theta)
        assert ctl.plan_is_valid(1.0, theta, tau, P)
        v = nonlinear_violation(P, x, 1.0, theta, tau, scan)
        assert (v <= ctl.constraint_tol) == ok, v
        if not ok:  # the squared distance is 0.45^2 - 0.3^2 short of the margin, at least
            assert v >= 0.45**2 - 0.3**2


def test_navigation_applies_the_stop_plan_for_a_plan_into_an_obstacle():
    sc, P = _nav()
    straight = [np.array([1.5, 0.0])] * 3  # full speed straight into the circle at (3, 0.3)

    def reckless(problem, x0, t0, theta0, tau0, env=None, **kw):
        res = SQPOptimizer()(problem, x0, t0, theta0, tau0, env, **kw)
        return dataclasses.replace(res, theta=[th.copy() for th in straight])

    x = np.array([1.2, 0.3, 0.0])
    ctl = MPCController(P, sc.dt, theta0=sc.theta0, optimizer=reckless, safe_plan=sc.safe_plan,
                        env_filter=sc.env_filter)
    st = ctl.step(x, 0.0, sc.sense(x))
    assert st.safe == "safe_plan" and np.array_equal(st.theta, [0.0, 0.0])
    assert st.constraint_violation <= ctl.constraint_tol
    assert nonlinear_violation(P, x, 0.0, straight, st.result.tau, st.env) > 0.1
    # Inside the margin the stop plan is no help: the least-violating plan, flagged.
    x = np.array([2.1, 0.3, 0.0])
    st = ctl.step(x, 0.1, sc.sense(x))
    assert st.safe == "none" and "no-safe-plan" in st.faults and st.constraint_violation > 0.0


# ----------------------------------------------------------------------------- the records
def test_log_csv_and_results_csv_have_the_columns(tmp_path):
    from sqpbmpc.experiments.cases import Case
    from sqpbmpc.experiments.results import RESULT_COLUMNS, read_results, write_results
    from sqpbmpc.experiments.runner import STEP_LOG_COLUMNS, run_case, write_case

    for col in ("safe", "constraint_violation", "optimizer_violation"):
        assert col in STEP_LOG_COLUMNS
    case = Case("navigation", "forest", 2, variant="clearance only", duration=0.5, sensor_filter=False,
                multistart=False)
    res = run_case(case, progress=False, keep_plans=False)
    assert res.ok, res.row.failure_reason
    write_case(tmp_path, res, plot=False)
    with open(tmp_path / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == res.row.steps == 5
    assert all(r["safe"] in STEP_SAFE for r in rows)
    applied = [float(r["constraint_violation"]) for r in rows]
    assert max(applied) == pytest.approx(res.row.max_nonlinear_violation, rel=1e-3, abs=1e-300)
    assert [r["safe"] for r in rows].count("safe_plan") == res.row.safe_plan_steps
    for col in ("safe_plan_steps", "previous_plan_steps", "violating_steps", "max_nonlinear_violation",
                "max_optimizer_violation", "converged_fraction"):
        assert col in RESULT_COLUMNS
    assert len(set(RESULT_COLUMNS)) == len(RESULT_COLUMNS)
    for old in ("success", "sqp_iters_median", "step_median_ms", "step_p90_ms"):  # one name per column
        assert old not in RESULT_COLUMNS
    write_results(tmp_path / "results.csv", [res.row])
    again = read_results(tmp_path / "results.csv")[0]
    for col in ("safe_plan_steps", "previous_plan_steps", "violating_steps", "max_nonlinear_violation",
                "max_optimizer_violation", "task_success", "iterations_median"):
        assert getattr(again, col) == getattr(res.row, col), col
    # The constrained experiment's report shows them, from the row's own columns.
    from sqpbmpc.experiments.constrained import COLUMNS, _report

    assert set(COLUMNS) <= set(RESULT_COLUMNS)
    text = _report([res.row], [], True, "daqp", 1.0).text
    for head in ("| SQP violation | applied violation | safe plan | previous | violating |",
                 f"steps that applied the safe plan (stop) {res.row.safe_plan_steps},"):
        assert head in text


def test_the_experiments_pass_the_scenarios_safe_plan(monkeypatch):
    from sqpbmpc.problems import orbit_problem

    from sqpbmpc.experiments import runner
    from sqpbmpc.experiments.cases import Case

    built = []

    def recording(*args, **kwargs):
        built.append(runner_make(*args, **kwargs))
        return built[-1]

    runner_make = runner.make_controller
    monkeypatch.setattr(runner, "make_controller", recording)
    runner.run_case(Case("navigation", "forest", 1, duration=0.1, multistart=False), progress=False)
    assert built[-1].safe_plan is not None
    assert orbit_problem(2).safe_plan is None

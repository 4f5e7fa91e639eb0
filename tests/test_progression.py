"""Progression through the behavior string: windows of the string, the shift with the behaviors, the tail policies."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import sqpbmpc
from sqpbmpc import (
    Behavior,
    InvalidArgumentError,
    MPCController,
    RunningCost,
    SwitchCost,
    SwitchedProblem,
    TerminalCost,
    simulate_closed_loop,
)
from sqpbmpc.constraints import pinned
from sqpbmpc.experiments.runner import step_log

DT = 0.1
ZERO2 = np.zeros((2, 2))


# ----------------------------------------------------------------------------- problems
def constant_field(name: str, n_params: int) -> Behavior:
    """``dp/dt = theta[0]`` (and ``dq/dt = theta[1]`` with two parameters): RK4 integrates it exactly."""
    def f(x, th):
        return np.array([th[0], th[1] if n_params > 1 else 0.0])

    jp = np.eye(2)[:, :n_params]
    return Behavior(f, n_params, jac_x=lambda x, th: ZERO2, jac_params=lambda x, th: jp, name=name, state_dim=2)


#: "up" has one parameter, its speed in [0.5, 1]; "down" two, a speed in [-1, -0.5] and a drift in [0, 0.1].
UP, DOWN = constant_field("up", 1), constant_field("down", 2)
BOUNDS = {"up": ([0.5], [1.0]), "down": ([-1.0, 0.0], [-0.5, 0.1])}
REGULATE = RunningCost(lambda x, th, env: x[0] ** 2 + 0.01 * th @ th, lambda x, th, env: np.array([2 * x[0], 0.0]),
                       lambda x, th, env: 0.02 * th)
REGULATE_END = TerminalCost(lambda x, env: 10 * x[0] ** 2, lambda x, env: np.array([20 * x[0], 0.0]))


def updown(string, running_cost=REGULATE, **kw) -> SwitchedProblem:
    """Keep ``p`` at 0 with behaviors that push it up or down at bounded speeds: it needs both, in turn."""
    return SwitchedProblem(string, running_cost, REGULATE_END, horizon=1.0, steps_per_interval=10,
                           params_lower=[BOUNDS[b.name][0] for b in string],
                           params_upper=[BOUNDS[b.name][1] for b in string], **kw)


def attractor(name: str, point) -> Behavior:
    """``dp/dt = g (point - p)`` with the gain ``g`` its parameter."""
    c = np.asarray(point, dtype=float)
    return Behavior(lambda x, th: th[0] * (c - x), 1, jac_x=lambda x, th: -th[0] * np.eye(2),
                    jac_params=lambda x, th: (c - x)[:, None], name=name, state_dim=2)


WAYPOINT, GOAL = (1.0, 1.5), np.array([2.0, 0.0])
TO_WAYPOINT, TO_GOAL = attractor("to waypoint", WAYPOINT), attractor("to goal", GOAL)


def goal_problem(string) -> SwitchedProblem:
    """Reach ``GOAL``: the waypoint behavior alone converges to ``WAYPOINT``, 1.6 m away from it."""
    return SwitchedProblem(
        string,
        RunningCost(lambda x, th, env: (x - GOAL) @ (x - GOAL) + 0.01 * th[0] ** 2,
                    lambda x, th, env: 2 * (x - GOAL), lambda x, th, env: 0.02 * th),
        TerminalCost(lambda x, env: 10 * (x - GOAL) @ (x - GOAL), lambda x, env: 20 * (x - GOAL)),
        horizon=1.5, params_lower=[0.5], params_upper=[2.0], steps_per_interval=10)


class Recorder:
    """The default optimizer, recording the problem and the warm start of every call."""

    def __init__(self):
        self.inner, self.calls = sqpbmpc.SQPOptimizer(), []

    def __call__(self, problem, x0, t0, theta0, tau0, env=None, **kw):
        self.calls.append(SimpleNamespace(problem=problem, t=t0, theta=[np.array(th) for th in theta0],
                                          tau=np.array(tau0)))
        return self.inner(problem, x0, t0, theta0, tau0, env, **kw)


def run(problem, duration=3.0, x0=(0.3, 0.0), **kw):
    rec = Recorder()
    ctl = MPCController(problem, DT, optimizer=rec, **kw)
    if problem.state_dim is not None:  # the controller's warm-up ran the optimizer once, at construction
        assert len(rec.calls) == 1
    rec.calls.clear()
    steps = []
    original = ctl.step

    def step(*a, **k):
        steps.append(original(*a, **k))
        return steps[-1]

    ctl.step = step  # keep the MPCStep objects of the closed loop
    log = simulate_closed_loop(ctl, list(x0), 0.0, duration)
    return ctl, log, steps, rec


# ----------------------------------------------------------------------------- the goal behind the waypoint
def test_waypoint_then_goal_reaches_the_goal_that_the_waypoint_behavior_cannot():
    ctl, log, steps, _ = run(goal_problem([TO_WAYPOINT, TO_GOAL]), duration=4.0, x0=(0.0, 0.0))
    names = [s.behavior_name for s in steps]
    assert names[0] == "to waypoint" and "to goal" in names
    assert [s.behavior for s in steps if s.behavior_name == "to goal"][0] == 1
    assert [r["behavior_name"] for r in log.rows] == names
    switch = names.index("to goal")
    assert set(names[switch:]) == {"to goal"}  # the string's tail repeats the goal behavior
    assert np.hypot(*(log.x[-1] - GOAL)) < 0.05

    _, only, _, _ = run(goal_problem([TO_WAYPOINT, TO_WAYPOINT]), duration=4.0, x0=(0.0, 0.0))
    assert {r["behavior_name"] for r in only.rows} == {"to waypoint"}
    assert np.hypot(*(only.x[-1] - GOAL)) > 1.0


def test_the_string_position_advances_when_a_switch_comes_due():
    ctl, log, steps, _ = run(updown([UP, DOWN]), duration=1.5)
    for prev, cur, t in zip(steps, steps[1:], log.column("t")[1:]):
        due = int(np.sum(prev.plan_tau <= t))  # switch times of the last plan that came due
        assert cur.string_index - cur.interval == prev.string_index - prev.interval + due
    assert steps[-1].string_index >= 1 and ctl.position == steps[-1].string_index - steps[-1].interval


# ----------------------------------------------------------------------------- parameters stay with their behaviors
@pytest.mark.parametrize("string,tail", [((UP, DOWN), "repeat"), ((UP, DOWN), "cycle"),
                                         ((UP, DOWN, UP), lambda s: s % 2)], ids=["repeat", "cycle", "callback"])
def test_parameters_never_cross_behaviors(string, tail):
    P = updown(list(string))
    ctl, log, steps, rec = run(P, tail=tail)
    assert len(rec.calls) == len(steps)  # one optimization per step, nothing held
    N = P.n_switches
    for k, (st, call) in enumerate(zip(steps, rec.calls)):
        applied = P.behaviors[st.behavior]
        lo, hi = BOUNDS[applied.name]
        assert st.behavior_name == applied.name and st.theta.shape == (applied.n_params,)
        assert np.all(st.theta >= lo) and np.all(st.theta <= hi)
        assert np.array_equal(st.theta, st.plan_theta[st.interval])
        assert call.problem is st.problem
        for i, (slot, th) in enumerate(zip(st.plan_behaviors, call.theta)):  # the warm start, interval by interval
            b = P.behaviors[slot]
            assert st.problem.behaviors[i] is b and th.shape == (b.n_params,)
            assert np.all(th >= BOUNDS[b.name][0]) and np.all(th <= BOUNDS[b.name][1])
        if k == 0:
            continue
        prev = steps[k - 1]
        shift = (st.string_index - st.interval) - (prev.string_index - prev.interval)
        for i in range(N + 1):
            if i + shift <= N:  # the same string element: its own parameters from the last plan
                assert st.plan_behaviors[i] == prev.plan_behaviors[i + shift]
                np.testing.assert_array_equal(call.theta[i], prev.plan_theta[i + shift])
            else:  # a new element: the last plan's latest interval of the same behavior, if it had one
                same = [m for m in range(N + 1) if prev.plan_behaviors[m] == st.plan_behaviors[i]]
                if same:
                    np.testing.assert_array_equal(call.theta[i], prev.plan_theta[same[-1]])
    assert len({s.behavior_name for s in steps}) == 2


def test_the_tail_policy_decides_what_follows_the_string():
    """Pushed up, then down: the cycle comes back up and keeps p near 0; repeating "down" drifts away."""
    _, cyc, _, _ = run(updown([UP, DOWN]), tail="cycle")
    _, rep, _, _ = run(updown([UP, DOWN]), tail="repeat")
    assert [r["behavior_name"] for r in cyc.rows].count("up") > [r["behavior_name"] for r in rep.rows].count("up")
    assert {r["behavior_name"] for r in rep.rows[-10:]} == {"down"}
    assert abs(cyc.x[-1, 0]) < 0.3 < abs(rep.x[-1, 0])


def test_switch_times_stay_ordered_in_every_plan():
    for tail, first in (("repeat", None), ("cycle", None), ("cycle", 0.0)):
        ctl, log, steps, _ = run(updown([UP, DOWN, UP]), tail=tail, min_first_interval=first)
        for st, t in zip(steps, log.column("t")):
            assert np.all(np.diff(st.plan_tau) >= 0.0)
            assert st.plan_tau[0] >= t + ctl.min_first_interval and st.plan_tau[-1] <= t + st.problem.horizon
            assert ctl.plan_is_valid(t, st.plan_theta, st.plan_tau, st.problem)
        assert log.max_constraint_violation == 0.0


def test_the_plant_switches_inside_the_period_when_the_plan_does():
    """With ``min_first_interval = 0`` a plan may switch mid-period; the constant fields make RK4 exact."""
    ctl, log, steps, _ = run(updown([UP, DOWN]), tail="cycle", min_first_interval=0.0)
    checked = 0
    for k, st in enumerate(steps[:-1]):
        t = log.rows[k]["t"]
        if not t < st.plan_tau[0] < t + DT - 1e-9:
            continue
        tau, (a, b) = st.plan_tau[0], st.plan_theta[:2]
        expected = log.rows[k]["x"][0] + a[0] * (tau - t) + b[0] * (t + DT - tau)
        assert log.rows[k + 1]["x"][0] == pytest.approx(expected, rel=1e-12, abs=1e-13)
        assert steps[k + 1].string_index == st.string_index + 1
        assert steps[k + 1].behavior_name != st.behavior_name
        checked += 1
    assert checked >= 1


# ----------------------------------------------------------------------------- the tail policies
def test_tail_policies_define_the_string():
    P = updown([UP, DOWN])
    assert [MPCController(P, DT).window_slots(p) for p in range(3)] == [(0, 1), (1, 1), (1, 1)]
    assert [MPCController(P, DT, tail="cycle").window_slots(p) for p in range(3)] == [(0, 1), (1, 0), (0, 1)]
    seen = []

    def every_other(s):
        seen.append(s)
        return s % 2

    ctl = MPCController(updown([UP, DOWN, UP]), DT, tail=every_other)
    assert ctl.window_slots(2) == (2, 1, 0) and ctl.window_slots(3) == (1, 0, 1)
    assert seen == [3, 4, 5]  # once per element past the problem's own, in order
    ctl.reset()
    ctl.window_slots(1)
    assert seen == [3, 4, 5, 3]  # called again after a reset
    assert ctl.window(1).behaviors == (DOWN, UP, DOWN)


@pytest.mark.parametrize("tail", ["repeat ", "loop", 3, None, ("repeat",)])
def test_an_invalid_tail_is_refused(tail):
    with pytest.raises(InvalidArgumentError, match="tail must be") as info:
        MPCController(updown([UP, DOWN]), DT, tail=tail)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("value,match", [(2, "returned 2"), (-1, "non-negative integer"), (1.0, "non-negative integer"),
                                         (True, "non-negative integer"), ("1", "non-negative integer")])
def test_a_tail_callable_must_return_a_behavior_index(value, match):
    ctl = MPCController(updown([UP, DOWN]), DT, tail=lambda s: value)
    assert ctl.window_slots(0) == (0, 1)  # the problem's own string needs no tail
    with pytest.raises(InvalidArgumentError, match=match):
        ctl.window_slots(1)
    ctl = MPCController(updown([UP, DOWN]), DT, tail=lambda s: value, min_first_interval=0.0)
    ctl.step([0.3, 0.0], 0.0)
    with pytest.raises(InvalidArgumentError, match=match):  # the step reaches the tail once a switch came due
        for k in range(1, 40):
            ctl.step([0.3, 0.0], k * 0.5)


def test_the_position_restarts_with_reset():
    ctl, _, steps, _ = run(updown([UP, DOWN]), duration=1.5)
    assert ctl.position > 0
    ctl.reset()
    assert ctl.position == 0 and ctl.window() is ctl.problem
    assert ctl.step([0.3, 0.0], 5.0).string_index == 0


# ----------------------------------------------------------------------------- windows of a problem
def test_a_string_of_one_behavior_is_its_own_window():
    P = updown([DOWN, DOWN, DOWN])
    assert P.interval_classes == (0, 0, 0)
    assert P.window((2, 2, 2)) is P and P.window((1, 2, 0)) is P
    ctl, log, steps, _ = run(P, duration=1.0)
    assert all(s.problem is P for s in steps)


def test_windows_are_cached_and_take_the_behaviors_costs_and_bounds_of_their_slots():
    costs = [REGULATE, RunningCost(lambda x, th, env: 2 * x[0] ** 2)]
    P = updown([UP, DOWN], running_cost=costs)
    assert P.interval_classes == (0, 1)
    W = P.window((1, 1))
    assert W is P.window([1, 1]) and W is not P
    assert W.behaviors == (DOWN, DOWN) and W.running_costs == (costs[1], costs[1])
    np.testing.assert_array_equal(W.params_lower, [-1.0, 0.0, -1.0, 0.0])
    np.testing.assert_array_equal(W.params_upper, [-0.5, 0.1, -0.5, 0.1])
    assert W.horizon == P.horizon and W.terminal_cost is P.terminal_cost and W.name == P.name
    # the same cost as a problem built with that string by hand
    hand = updown([DOWN, DOWN], running_cost=costs[1])
    x0, theta, tau = [0.2, 0.0], [[-0.7, 0.05], [-0.6, 0.02]], [0.4]
    assert W.cost(x0, 0.0, theta, tau) == hand.cost(x0, 0.0, theta, tau)


def test_window_switch_costs_belong_to_the_switch_into_a_behavior():
    into_down = SwitchCost(lambda a, b: 1.0)
    into_up = SwitchCost(lambda a, b: 2.0)
    P = updown([UP, DOWN, UP], switch_cost=[into_down, into_up])
    W = P.window((1, 2, 1))
    assert W.switch_costs == (into_up, into_down)
    x0, tau = [0.2, 0.0], [0.3, 0.6]
    th = [[-0.7, 0.05], [0.6], [-0.6, 0.0]]
    free = updown([DOWN, UP, DOWN]).cost(x0, 0.0, th, tau)
    assert W.cost(x0, 0.0, th, tau) == pytest.approx(free + 3.0, rel=1e-12)
    assert P.window((1, 0, 1)).cost(x0, 0.0, th, tau) == pytest.approx(free + 1.0, rel=1e-12)  # into 0: free
    once = SwitchCost(lambda a, b: 0.5)
    assert updown([UP, DOWN], switch_cost=once).window((1, 0)).switch_costs == (once,)


def test_window_constraints_keep_their_places_in_the_horizon():
    P = updown([UP, DOWN], constraints=[pinned(1, 1, 0.05)])
    W = P.window((1, 1))
    np.testing.assert_array_equal(W.params_lower, [-1.0, 0.0, -1.0, 0.05])
    np.testing.assert_array_equal(W.params_upper, [-0.5, 0.1, -0.5, 0.05])
    with pytest.raises(sqpbmpc.ProblemDefinitionError, match="pinned"):
        P.window((1, 0))  # interval 1 is "up" there: it has no parameter 1
    with pytest.raises(sqpbmpc.ProblemDefinitionError, match="pinned"):
        MPCController(P, DT, tail="cycle")  # the controller builds the windows it can reach


@pytest.mark.parametrize("slots,match", [((0,), "has 1 entries"), ((0, 2), "0..1"), ((0, -1), "non-negative"),
                                         ((0, 1.0), "non-negative integer"), (3, "sequence")])
def test_window_slots_are_validated(slots, match):
    with pytest.raises(InvalidArgumentError, match=match):
        updown([UP, DOWN]).window(slots)
    P = updown([UP, DOWN])
    P.window((0, 1)), P.window((0, 0))  # remembered: bad slots that compare equal to them still fail
    with pytest.raises(InvalidArgumentError, match=match):
        P.window(slots)


def test_a_window_asked_again_is_the_same_object_however_its_slots_are_given():
    P = updown([UP, DOWN])
    W = P.window((1, 0))
    assert P.window([1, 0]) is W and P.window((np.int64(1), 0)) is W and P.window((1, 0)) is W
    assert P.window((0, 1)) is P


# ----------------------------------------------------------------------------- compiled windows
@pytest.mark.slow
def test_a_hand_written_compiled_model_is_remapped_for_a_window():
    numba = pytest.importorskip("numba")

    @numba.njit(error_model="numpy")
    def rhs(i, x, th, env):
        f = np.zeros(2)
        f[0] = th[0]
        if i == 1:
            f[1] = th[1]
        return f, x[0] ** 2 + 0.01 * (th @ th)

    @numba.njit(error_model="numpy")
    def jac(i, x, th, env):
        fp = np.zeros((2, th.shape[0]))
        fp[0, 0] = 1.0
        if i == 1:
            fp[1, 1] = 1.0
        lx = np.zeros(2)
        lx[0] = 2 * x[0]
        return np.zeros((2, 2)), fp, lx, 0.02 * th

    P = updown([UP, DOWN], compiled=sqpbmpc.CompiledModel(rhs, jac))
    W = P.window((1, 0))
    assert W.compiled is not None and W.compiled is not P.compiled
    x0, theta, tau = np.array([0.2, 0.0]), [[-0.7, 0.05], [0.6]], [0.4]
    z = np.concatenate((W.layout.pack_theta(theta), tau))
    W.validate_state(x0)  # checks the remapped model against the window's behaviors
    fast, plain = W.evaluate(x0, 0.0, z, gradient=True), updown([DOWN, UP], compiled=False).evaluate(
        x0, 0.0, z, gradient=True)
    assert fast.fun == pytest.approx(plain.fun, rel=1e-13)
    np.testing.assert_allclose(fast.grad, plain.grad, rtol=1e-11, atol=1e-14)


@pytest.mark.slow
def test_symbolic_windows_get_the_generated_model_of_their_string():
    pytest.importorskip("numba")
    import sympy as sp

    from sqpbmpc import symbolic

    p, q, c, u, w = sp.symbols("p q c u w")
    up = symbolic.behavior([p, q], [c], [c, 0], name="up")
    down = symbolic.behavior([p, q], [u, w], [u, w], name="down")
    costs = [symbolic.running_cost([p, q], [c], p ** 2 + c ** 2 / 100),
             symbolic.running_cost([p, q], [u, w], p ** 2 + (u ** 2 + w ** 2) / 100)]
    P = SwitchedProblem([up, down], costs, symbolic.terminal_cost([p, q], 10 * p ** 2), horizon=1.0,
                        params_lower=[[0.5], [-1.0, 0.0]], params_upper=[[1.0], [-0.5, 0.1]], steps_per_interval=10)
    W = P.window((1, 0))
    assert P.compiled is not None and W.compiled is not None and W.compiled is not P.compiled
    ctl = MPCController(P, DT, tail="cycle")  # compiles both windows when it is built
    assert ctl.compile_time is not None
    log = simulate_closed_loop(ctl, [0.3, 0.0], 0.0, 2.0, keep_plans=False)
    assert {r["behavior_name"] for r in log.rows} == {"up", "down"}


# ----------------------------------------------------------------------------- the step log
def test_the_step_log_shows_the_applied_behavior():
    P = updown([UP, DOWN])
    _, log, steps, _ = run(P, duration=1.5)
    records = [dict(success=True, nit=r["nit"], time_qp=0.0, qp_solves=0, qp_failures=0, max_qp_violation=0.0,
                    message="") for r in log.rows]
    header, rows = step_log(SimpleNamespace(problem=P), log, records)
    cols = {name: [row[header.index(name)] for row in rows] for name in ("behavior", "behavior_name", "string_index")}
    assert cols["behavior_name"] == [s.behavior_name for s in steps]
    assert cols["behavior"] == [s.behavior for s in steps] and cols["string_index"] == [s.string_index for s in steps]
    assert set(cols["behavior_name"]) == {"up", "down"}
    th = header.index("theta_0")
    assert header[th - 3:th] == ["behavior", "behavior_name", "string_index"]
    assert all(row[th + 1] == "" for row, s in zip(rows, steps) if s.behavior_name == "up")  # one parameter

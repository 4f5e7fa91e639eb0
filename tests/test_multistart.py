"""Multi-start plans: batched costs, seeds, hysteresis, reproducibility, and the route they buy."""

from __future__ import annotations

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem, orbit_problem

import sqpbmpc
from sqpbmpc import InvalidArgumentError, MPCController, MultiStart, SQPOptimizer, simulate_closed_loop

MIRROR = staticmethod(lambda th, i: th * np.array([1.0, -1.0]))


def _plans(P, rng, count, first=0.1):
    feas = P.feasible_set(first)
    return np.array([feas.project(np.concatenate((rng.uniform(P.params_lower, P.params_upper),
                                                  np.sort(rng.uniform(0.0, P.horizon, P.n_switches)))))
                     for _ in range(count)])


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_batched_costs_are_the_costs_of_evaluate(compiled):
    sc = navigation_problem("forest", 2, compiled=compiled, x0=(2.0, 0.3, 0.1))
    P = sc.problem
    env = sc.sense(sc.x0)
    Z = _plans(P, np.random.default_rng(5), 7)
    np.testing.assert_array_equal(P.costs(sc.x0, 1.5, Z, env), [P.evaluate(sc.x0, 1.5, z, env).fun for z in Z])
    orbit = orbit_problem(1, compiled=compiled)
    P = orbit.problem
    rng = np.random.default_rng(6)
    Z = np.array([np.concatenate((np.clip(P.layout.pack_theta(orbit.theta0) * rng.uniform(0.8, 1.2, 8),
                                          P.params_lower, P.params_upper), rng.uniform(0.5, 3.5, 1)))
                  for _ in range(3)])
    np.testing.assert_array_equal(P.costs(orbit.x0, 0.0, Z), [P.evaluate(orbit.x0, 0.0, z).fun for z in Z])


def test_batched_costs_with_switch_costs_and_a_time_dependent_terminal_cost():
    """The switch costs and the terminal cost at t0 + horizon enter each plan's batched cost as in evaluate."""
    P = sqpbmpc.SwitchedProblem([sqpbmpc.Behavior(lambda x, th: th[0] - x, 1)] * 3,
                                lambda x, th, env: float(x @ x), sqpbmpc.TerminalCost(
                                    lambda x, env, t: float(np.sin(t) * x[0] ** 2), time_dependent=True),
                                horizon=2.0, params_lower=[-1.0], params_upper=[1.0], steps_per_interval=4,
                                switch_cost=lambda a, b: float((a[0] - b[0]) ** 2), compiled=False)
    Z = _plans(P, np.random.default_rng(9), 6, first=0.0)
    J = P.costs(np.array([0.3]), 0.7, Z)
    np.testing.assert_array_equal(J, [P.evaluate(np.array([0.3]), 0.7, z).fun for z in Z])
    assert len(set(J.tolist())) == len(J)


def test_a_plan_that_cannot_be_simulated_costs_inf_and_bad_shapes_are_errors():
    P = sqpbmpc.SwitchedProblem([sqpbmpc.Behavior(lambda x, th: th[0] * x * x, 1)] * 2,
                                lambda x, th, env: 0.0, lambda x, env: float(x @ x), horizon=2.0,
                                params_lower=[0.0], params_upper=[50.0], steps_per_interval=5, compiled=False)
    c = P.costs(np.array([1.0]), 0.0, [[0.1, 0.1, 1.0], [50.0, 50.0, 1.0]])
    assert np.isfinite(c[0]) and c[1] == np.inf  # x' = 50 x^2 from x = 1 blows up
    with pytest.raises(InvalidArgumentError, match="3 entries each"):
        P.costs(np.array([1.0]), 0.0, [[0.1, 0.1]])


def test_multistart_keeps_the_warm_plan_unless_a_seed_is_clearly_better():
    sc = navigation_problem("forest", 2, x0=(1.5, 0.25, 0.0))
    env = sc.env_filter(sc.sense(sc.x0))[0]
    P = sc.problem
    theta0, tau0 = sc.theta0, sc.initial_tau(0.0)
    warm = SQPOptimizer()(P, sc.x0, 0.0, theta0, tau0, env, min_first_interval=sc.dt)
    never = MultiStart(samples=6, mirror=MIRROR, hysteresis=1e6)
    res = never(P, sc.x0, 0.0, theta0, tau0, env, min_first_interval=sc.dt)
    assert res.fun == warm.fun and never.last["chosen"] == "warm" and never.last["refined"] == 1
    eager = MultiStart(samples=6, mirror=MIRROR, hysteresis=0.0, refine=3)
    res = eager(P, sc.x0, 0.0, theta0, tau0, env, min_first_interval=sc.dt)
    assert res.fun <= warm.fun
    if eager.last["best_seed_cost"] < warm.fun:
        assert eager.last["chosen"] != "warm" and res.fun == eager.last["best_seed_cost"]
    assert eager.last["seeds"] == 6 + 2 and eager.last["refined"] == 3
    assert P.feasible_set(sc.dt).contains(np.concatenate((P.layout.pack_theta(res.theta), res.tau)))


def test_seeds_are_feasible_and_of_every_kind():
    sc = navigation_problem("gap", 2)
    P = sc.problem
    warm = SQPOptimizer()(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), None, min_first_interval=sc.dt)
    ms = MultiStart(samples=5, mirror=MIRROR)
    seeds = ms.seeds(P, warm, 0.0, sc.dt)
    assert [k for k, _ in seeds] == ["mirror", "cold"] + ["sample"] * 5
    feas = P.feasible_set(sc.dt)
    assert all(feas.contains(z) for _, z in seeds)
    np.testing.assert_array_equal(seeds[0][1][1::2][:3], -np.concatenate(warm.theta)[1::2])  # omega mirrored


def test_the_controller_seeds_with_its_own_cold_plan_and_resets_the_generator():
    sc = navigation_problem("zigzag", 2)
    ctl = MPCController(sc.problem, sc.dt, theta0=[[0.7, 0.3]] * 3, env_filter=sc.env_filter,
                        multistart=MultiStart(samples=3, mirror=MIRROR))
    warm = SQPOptimizer()(sc.problem, sc.x0, 0.0, *ctl.initial_plan(0.0), None, min_first_interval=sc.dt)
    ctl.reset()
    a = ctl.multistart.seeds(sc.problem, warm, 0.0, sc.dt)
    theta, tau = ctl.initial_plan(0.0)
    np.testing.assert_array_equal(dict(a)["cold"], np.concatenate((np.concatenate(theta), tau)))
    assert not np.array_equal(a[-1][1], ctl.multistart.seeds(sc.problem, warm, 0.0, sc.dt)[-1][1])  # new draws
    ctl.reset()
    b = ctl.multistart.seeds(sc.problem, warm, 0.0, sc.dt)
    np.testing.assert_array_equal(np.array([z for _, z in a]), np.array([z for _, z in b]))


def test_multistart_closed_loops_are_reproducible():
    def run():
        sc = navigation_problem("gap", 2)
        ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, env_filter=sc.env_filter,
                            multistart=MultiStart(samples=4, mirror=MIRROR))
        log = simulate_closed_loop(ctl, sc.x0, 0.0, 2.0, sc.sense, keep_plans=False)
        return log.x, ctl.multistart.switched

    (xa, sa), (xb, sb) = run(), run()
    np.testing.assert_array_equal(xa, xb)
    assert sa == sb


def test_arguments_are_checked():
    for kw, match in (({"samples": -1}, "samples"), ({"refine": 1.5}, "refine"), ({"hysteresis": -0.1}, ">= 0"),
                      ({"hysteresis": np.nan}, "hysteresis"), ({"mirror": 3}, "mirror"), ({"optimizer": "sqp"},
                                                                                          "optimizer"),
                      ({"distinct": -0.01}, "distinct must be >= 0"), ({"distinct": np.inf}, "distinct")):
        with pytest.raises(InvalidArgumentError, match=match):
            MultiStart(**kw)
    sc = orbit_problem(1)
    with pytest.raises(InvalidArgumentError, match="multistart must be a MultiStart"):
        MPCController(sc.problem, sc.dt, multistart=3)


@pytest.mark.slow
def test_multistart_finds_the_cheap_route_from_starts_where_the_warm_start_does_not():
    """Forest, N = 2, starts moved by < 0.2 m: warm-started alone the routes cost 75 and 116; with seeds far less."""
    for x0 in ((-0.1284, 0.056, -0.0098), (-0.0518, -0.058, 0.0872)):
        costs = {}
        for ms in (None, MultiStart(samples=8, mirror=MIRROR)):
            sc = navigation_problem("forest", 2, x0=x0)
            goal = np.asarray(sc.params["goal"])
            ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, env_filter=sc.env_filter, multistart=ms)
            log = simulate_closed_loop(ctl, sc.x0, 0.0, 60.0, sc.sense, sc.clearance, sc.robot_radius,
                                       stop=lambda t, x, g=goal: np.linalg.norm(x[:2] - g) < 0.3, keep_plans=False)
            assert np.linalg.norm(log.x[-1, :2] - goal) < 0.3 and not log.collision
            costs[ms is None] = log.closed_loop_cost
        assert costs[False] < 0.25 * costs[True], costs


def test_seeds_are_tried_at_every_kth_call_only():
    sc = navigation_problem("gap", 2)
    P, env = sc.problem, sc.env_filter(sc.sense(sc.x0))[0]
    ms = MultiStart(samples=2, mirror=MIRROR, every=3)
    seen = []
    for _ in range(7):
        ms(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), env, min_first_interval=sc.dt)
        seen.append(ms.last["seeds"])
    assert seen == [4, 0, 0, 4, 0, 0, 4]
    with pytest.raises(InvalidArgumentError, match="every must be >= 1"):
        MultiStart(every=0)


def test_only_promising_seeds_are_refined():
    """One deterministic seed (the mirror): refined exactly when its screened cost is below the bar."""
    sc = navigation_problem("forest", 2, x0=(1.5, 0.25, 0.0))
    P, env = sc.problem, sc.env_filter(sc.sense(sc.x0))[0]
    args = (P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), env)
    warm = SQPOptimizer()(*args, min_first_interval=sc.dt)
    mirror_only = dict(samples=0, cold=False, mirror=MIRROR)
    (_, z), = MultiStart(**mirror_only).seeds(P, warm, 0.0, sc.dt)
    J_seed, J_w = float(P.costs(sc.x0, 0.0, z[None, :], env)[0]), warm.fun
    p_needed = 1.0 + max(J_seed - J_w, 0.0) / max(abs(J_w), 1.0)
    for p, refined in ((p_needed * 1.001 + 1e-9, 1), (max(1.0, p_needed * 0.999), int(J_seed <= J_w))):
        ms = MultiStart(promising=p, **mirror_only)
        ms(*args, min_first_interval=sc.dt)
        assert ms.last["seeds"] == 1 and ms.last["refined"] == refined, (p, J_seed, J_w)
    with pytest.raises(InvalidArgumentError, match="promising must be >= 1"):
        MultiStart(promising=0.5)


def test_seeds_near_the_warm_plan_are_left_out():
    """A seed within `distinct` of the warm plan (scaled infinity norm) is not tried: the mirror of a straight plan."""
    import dataclasses

    sc = navigation_problem("gap", 2)
    P, env = sc.problem, sc.env_filter(sc.sense(sc.x0))[0]
    warm = SQPOptimizer()(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), env, min_first_interval=sc.dt)
    mirror_only = dict(samples=0, cold=False, mirror=MIRROR)
    w = 0.03  # the mirror moves every w by 2 w = 0.06, i.e. 0.015 of its range [-2, 2]
    straight = dataclasses.replace(warm, theta=[np.array([th[0], w]) for th in warm.theta])
    assert MultiStart(**mirror_only).seeds(P, straight, 0.0, sc.dt) == []
    (kind, z), = MultiStart(distinct=0.01, **mirror_only).seeds(P, straight, 0.0, sc.dt)
    assert kind == "mirror" and np.allclose(z[1:P.layout.n_theta:2], -w)
    # an exact copy of the warm plan (the mirror of w = 0) is never tried, not even with distinct = 0
    flat = dataclasses.replace(warm, theta=[np.array([th[0], 0.0]) for th in warm.theta])
    assert MultiStart(distinct=0.0, **mirror_only).seeds(P, flat, 0.0, sc.dt) == []
    # a seed is measured against the horizon in its switch times: samples differ from the warm plan
    ms = MultiStart(samples=4, cold=False, distinct=0.0)
    assert len(ms.seeds(P, warm, 0.0, sc.dt)) == 4


def test_the_sampling_box_and_the_distance_test_are_the_numpy_formulas():
    """The seeds' compiled helpers against their NumPy formulas (class docs), compiled and as written."""
    from sqpbmpc.multistart import _far_from, _sampling_box

    rng = np.random.default_rng(5)
    for _ in range(200):
        nt, N, H = int(rng.integers(0, 5)), int(rng.integers(0, 3)), float(rng.choice([0.0, 2.0]))
        lb = np.where(rng.random(nt) < 0.3, -np.inf, rng.uniform(-2.0, 0.0, nt))
        ub = np.where(rng.random(nt) < 0.3, np.inf, np.where(rng.random(nt) < 0.2, lb, rng.uniform(0.0, 2.0, nt)))
        th_w = rng.uniform(-1.0, 1.0, nt)
        lo, hi = np.where(np.isfinite(lb), lb, th_w - 1.0), np.where(np.isfinite(ub), ub, th_w + 1.0)
        scale = np.concatenate((np.where(hi > lo, hi - lo, 1.0), np.full(N, H if H > 0 else 1.0)))
        zw = np.concatenate((th_w, np.sort(rng.uniform(0.0, 2.0, N))))
        Z = zw + rng.choice([0.0, 0.01, 0.5], (6, nt + N)) * rng.normal(size=(6, nt + N))
        r = float(rng.choice([0.0, 0.05]))
        far = np.max(np.abs(Z - zw) / scale, axis=1, initial=0.0) > r
        for box, dist in ((_sampling_box, _far_from), (_sampling_box.py_func, _far_from.py_func)):
            for got, want in zip(box(lb, ub, th_w, N, H), (lo, hi, scale)):
                np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(dist(Z, zw, scale, r), far)


def test_a_cheaper_seed_that_violates_the_constraints_never_replaces_a_feasible_plan():
    """Feasibility first: a refined seed with a lower cost but a violated nonlinear constraint loses."""
    import dataclasses

    sc = navigation_problem("gap", 2)
    P, env = sc.problem, sc.env_filter(sc.sense(sc.x0))[0]
    calls = []

    def optimizer(*args, **kw):
        res = SQPOptimizer()(*args, **kw)
        calls.append(res)
        if len(calls) > 1:  # every refined seed: far cheaper, but violating
            return dataclasses.replace(res, fun=res.fun - 100.0, constraint_violation=0.5)
        return res

    ms = MultiStart(optimizer, samples=3, mirror=MIRROR, hysteresis=0.0, refine=2)
    res = ms(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), env, min_first_interval=sc.dt)
    assert ms.last["refined"] == 2 and ms.last["chosen"] == "warm" and res is calls[0]
    # and the other way round: a feasible seed replaces a violating warm plan whatever its cost
    calls.clear()

    def optimizer2(*args, **kw):
        res = SQPOptimizer()(*args, **kw)
        calls.append(res)
        return dataclasses.replace(res, constraint_violation=0.5) if len(calls) == 1 else \
            dataclasses.replace(res, fun=res.fun + 100.0)

    ms = MultiStart(optimizer2, samples=3, mirror=MIRROR, hysteresis=0.0, refine=2)
    res = ms(P, sc.x0, 0.0, sc.theta0, sc.initial_tau(0.0), env, min_first_interval=sc.dt)
    assert ms.last["refined"] == 2 and ms.last["chosen"] != "warm" and res.constraint_violation == 0.0

"""The benchmark's comparison machinery (not its timings: those are figures, not tests)."""

from __future__ import annotations

import numpy as np
import pytest
from sqpbmpc.problems import orbit_problem

from sqpbmpc import MPCController
from sqpbmpc.closedloop import simulate_closed_loop
from sqpbmpc.experiments.performance import same_step_controller

casadi_baseline = pytest.importorskip("sqpbmpc.experiments.casadi_baseline")
if not casadi_baseline.casadi_available():
    pytest.skip("casadi is not installed", allow_module_level=True)


@pytest.mark.slow  # 50 s: two closed loops with IPOPT
def test_same_state_comparison_follows_ipopts_own_closed_loop():
    """Solving each step with the SQP too must not change IPOPT's loop, and both solve the same step."""
    sc = orbit_problem(2)
    shadow, both_steps = same_step_controller(sc, "daqp")
    both = simulate_closed_loop(shadow, sc.x0, 0.0, 1.5, sc.sense)
    alone_ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, optimizer=casadi_baseline.CasadiIpopt(sc),
                              warm_hessian=False)
    alone = simulate_closed_loop(alone_ctl, sc.x0, 0.0, 1.5, sc.sense)
    np.testing.assert_array_equal(both.x, alone.x)
    assert both.closed_loop_cost == alone.closed_loop_cost
    ours, theirs = np.array(both_steps.pairs).T
    assert ours.shape == (len(both.rows),)
    rel = np.abs(ours / theirs - 1.0)
    assert np.median(rel) < 1e-3 and rel.max() < 5e-2  # the same steps: equal optima but for the cold first one
    assert not np.allclose(ours, theirs, rtol=1e-12, atol=0)  # two different solvers, not one result twice


def test_every_target_is_judged_in_the_direction_its_text_says():
    """'at least', '>=' and 'faster' targets need the figure at or above the limit, '<=' ones at or below."""
    from sqpbmpc.experiments.performance import TARGETS, target_met

    for key, text, limit, at_least in TARGETS:
        assert at_least == (">=" in text or "at least" in text), key
        assert at_least != ("<=" in text and ">=" not in text), key
        assert target_met(limit, limit, at_least)
        assert target_met(2.0 * limit, limit, at_least) == at_least
        assert target_met(0.5 * limit, limit, at_least) != at_least
    assert target_met(1266.15, 10.0, True)  # compile time / slowest step of a bench run, reported not met before

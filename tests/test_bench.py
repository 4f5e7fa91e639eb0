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

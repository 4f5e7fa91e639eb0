"""The adjoint gradient against finite differences, and its continuous limit (Theorem 2.1)."""

from __future__ import annotations

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem, orbit_problem
from sqpbmpc.problems.navigation import ENVIRONMENTS

import sqpbmpc

from .helpers import central_fd, random_plan

SPECIALS = [None, "zero", "start", "end"]


def _fd_check(scenario, theta, tau, env, t0=0.0):
    P = scenario.problem
    lay = P.layout
    z = np.concatenate((lay.pack_theta(theta), tau - t0))
    x0 = scenario.x0
    ev = P.evaluate(x0, t0, z, env, gradient=True)
    lower = np.concatenate((np.full(lay.n_theta, -np.inf), np.zeros(lay.n_switches)))
    upper = np.concatenate((np.full(lay.n_theta, np.inf), np.full(lay.n_switches, P.horizon)))
    # Switch times must stay ordered under the perturbation: bound each by its neighbours.
    s = z[lay.tau_slice]
    for k in range(lay.n_switches):
        lower[lay.n_theta + k] = s[k - 1] if k else 0.0
        upper[lay.n_theta + k] = s[k + 1] if k + 1 < lay.n_switches else P.horizon
    fd = central_fd(lambda w: P.cost(x0, t0, lay.unpack_theta(w), t0 + w[lay.tau_slice], env), z,
                    lower=lower, upper=upper)
    err = np.max(np.abs(ev.grad - fd)) / max(1.0, np.max(np.abs(fd)))
    return err


def _strip(scenario):
    """The same scenario with every derivative left automatic."""
    P = scenario.problem
    beh = [sqpbmpc.Behavior(b.dynamics, b.n_params, name=b.name) for b in P.behaviors]
    rc = [sqpbmpc.RunningCost(c.fun) for c in P.running_costs]
    Q = sqpbmpc.SwitchedProblem(beh, rc, sqpbmpc.TerminalCost(P.terminal_cost.fun), P.horizon,
                                params_lower=P.params_lower, params_upper=P.params_upper,
                                steps_per_interval=P.steps_per_interval)
    return type(scenario)(**{**scenario.__dict__, "problem": Q})


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4])
def test_orbit_gradient_matches_fd(n, rng):
    sc = orbit_problem(n)
    worst = 0.0
    for k in range(20):
        theta, tau = random_plan(sc, rng, t0=1.5, special=SPECIALS[k % 4])
        worst = max(worst, _fd_check(sc, theta, tau, None, t0=1.5))
    assert worst <= 1e-6, worst


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4])
def test_navigation_gradient_matches_fd(n, rng):
    sc = navigation_problem("forest", n)
    env_obj = ENVIRONMENTS["forest"]
    worst = 0.0
    for k in range(20):
        x0 = np.array([rng.uniform(0, 8), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        sck = type(sc)(**{**sc.__dict__, "x0": x0})
        scan = sc.sense(x0)
        assert len(scan) and all(env_obj.clearance(p) <= 1e-9 and np.hypot(*(p - x0[:2])) <= 3.0 for p in scan)
        theta, tau = random_plan(sck, rng, special=SPECIALS[k % 4])
        worst = max(worst, _fd_check(sck, theta, tau, scan))
    assert worst <= 1e-6, worst


@pytest.mark.parametrize("n", [0, 2, 4])
@pytest.mark.parametrize("name", ["orbit", "navigation"])
def test_automatic_derivatives_gradient_matches_fd(name, n, rng):
    sc = orbit_problem(n) if name == "orbit" else navigation_problem("gap", n, x0=(4.0, 0.2, 0.3))
    sc = _strip(sc)
    env = sc.sense(sc.x0)
    worst = 0.0
    for k in range(6):
        theta, tau = random_plan(sc, rng, special=SPECIALS[k % 4])
        worst = max(worst, _fd_check(sc, theta, tau, env))
    assert worst <= 1e-6, worst


def test_automatic_and_analytic_gradients_agree(rng):
    sc = orbit_problem(2)
    auto = _strip(sc)
    theta, tau = random_plan(sc, rng)
    J1, g1 = sc.problem.gradient(sc.x0, 0.0, theta, tau)
    J2, g2 = auto.problem.gradient(sc.x0, 0.0, theta, tau)
    assert J1 == pytest.approx(J2, rel=1e-14)
    np.testing.assert_allclose(np.concatenate(g2.theta), np.concatenate(g1.theta), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(g2.tau, g1.tau, rtol=1e-7, atol=1e-8)


def _hamiltonian_jump(P, x0, theta, tau, K_ref=1600):
    """Continuous H_{i-1}(tau_i) - H_i(tau_i) from a very fine grid's state and costate."""
    fine = sqpbmpc.SwitchedProblem(P.behaviors, list(P.running_costs), P.terminal_cost, P.horizon,
                                   steps_per_interval=K_ref)
    J, g = fine.gradient(x0, 0.0, theta, tau)
    traj = fine.simulate(x0, 0.0, theta, tau)
    jumps = []
    for i in range(1, P.n_intervals):
        node = i * K_ref
        x, lam = traj.x[node], g.costate[node]
        H = [P.running_costs[j].fun(x, theta[j], None) + lam @ P.behaviors[j].dynamics(x, theta[j])
             for j in (i - 1, i)]
        jumps.append(H[0] - H[1])
    return np.array(jumps), g, traj


def test_switch_gradient_converges_to_hamiltonian_jump_at_fourth_order():
    sc = orbit_problem(2)
    P = sc.problem
    theta = [np.array([1.0, 1.0, 0.5, 2.0]), np.array([2.0, 0.5, -1.0, 3.0]), np.array([0.5, 2.0, 1.0, 1.5])]
    tau = np.array([1.1, 2.7])
    ref, g_fine, traj = _hamiltonian_jump(P, sc.x0, theta, tau)
    errors = []
    Ks = [5, 10, 20, 40]
    for K in Ks:
        PK = sqpbmpc.SwitchedProblem(P.behaviors, list(P.running_costs), P.terminal_cost, P.horizon,
                                     steps_per_interval=K)
        _, g = PK.gradient(sc.x0, 0.0, theta, tau)
        errors.append(np.max(np.abs(g.tau - ref)))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.diff(errors) < 0), errors
    assert np.all(rates > 3.5), (errors, rates)
    # Along an autonomous interval the Hamiltonian is constant and equals dJ/dh_i.
    for i in range(P.n_intervals):
        nodes = np.nonzero(traj.interval == i)[0][:-1]
        H = np.array([P.running_costs[i].fun(traj.x[k], theta[i], None)
                      + g_fine.costate[k] @ P.behaviors[i].dynamics(traj.x[k], theta[i]) for k in nodes])
        assert np.ptp(H) < 1e-8 * max(1.0, abs(H).max())
        assert g_fine.duration[i] == pytest.approx(H.mean(), rel=1e-9, abs=1e-9)


def test_gradient_is_exact_for_coarse_grid(rng):
    """Even with very few steps the adjoint is the gradient of the computed cost."""
    sc = orbit_problem(3, steps_per_interval=2)
    theta, tau = random_plan(sc, rng)
    assert _fd_check(sc, theta, tau, None) <= 1e-6


def test_switch_cost_gradient(rng):
    sc = orbit_problem(2)
    P = sc.problem
    phi = sqpbmpc.SwitchCost(lambda a, b: 0.3 * np.sum((a - b) ** 2) + 0.1 * a[0] ** 3)
    Q = sqpbmpc.SwitchedProblem(P.behaviors, list(P.running_costs), P.terminal_cost, P.horizon,
                                switch_cost=phi, params_lower=P.params_lower, params_upper=P.params_upper)
    scq = type(sc)(**{**sc.__dict__, "problem": Q})
    theta, tau = random_plan(scq, rng)
    assert _fd_check(scq, theta, tau, None) <= 1e-6
    J0 = P.cost(sc.x0, 0.0, theta, tau)
    J1 = Q.cost(sc.x0, 0.0, theta, tau)
    expected = sum(phi.fun(theta[i + 1], theta[i]) for i in range(2))
    assert J1 - J0 == pytest.approx(expected, rel=1e-12)

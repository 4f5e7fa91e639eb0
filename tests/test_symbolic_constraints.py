"""Nonlinear constraints written once in SymPy: generated values and Jacobians, and the reference ones."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import sympy as sp
from sqpbmpc.problems import navigation_problem, orbit_problem
from sqpbmpc.problems.navigation import ENVIRONMENTS, clearance_constraint, range_scan, segment_rows

from sqpbmpc import InvalidArgumentError, ProblemDefinitionError, symbolic
from sqpbmpc.adjoint import nonlinear_constraints
from sqpbmpc.derivatives import fd_jacobian
from sqpbmpc.experiments.variants import variant

X, Y, H, V, W, OX, OY = sp.symbols("x y h v w o_x o_y")


def _fd_rows(fun, at):
    """Central differences of every node's values: (K, S, dim) from ``fun(A) -> (K, S)``."""
    h = 1e-6
    cols = []
    for j in range(at.shape[1]):
        e = np.zeros_like(at)
        e[:, j] = h
        cols.append((fun(at + e) - fun(at - e)) / (2 * h))
    return np.stack(cols, axis=2)


def test_path_constraint_values_and_jacobians_match_differences(rng):
    """A constraint of state, parameters and rows: its generated Jacobians are its derivatives."""
    c = symbolic.path_constraint([X, Y, H], [V, W], V**2 * sp.cos(H) - (X - OX) ** 2 - sp.Max(Y - OY, 0) ** 3 + W,
                                 row=(OX, OY), empty=-1.0, rho=30.0, name="mixed")
    Xn = rng.uniform(-1.0, 1.0, (7, 3))
    Th = rng.uniform(-1.0, 1.0, (7, 2))
    rows = rng.uniform(-1.0, 1.0, (4, 2))
    vals = c.fun(Xn, Th, rows)
    x1, x2, h = (Xn[:, j, None] for j in range(3))
    v, w = Th[:, :1], Th[:, 1:]
    ref = v**2 * np.cos(h) - (x1 - rows[:, 0]) ** 2 - np.maximum(x2 - rows[:, 1], 0.0) ** 3 + w
    np.testing.assert_allclose(vals, ref, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(c.grad_x(Xn, Th, rows), _fd_rows(lambda A: c.fun(A, Th, rows), Xn), atol=1e-8)
    np.testing.assert_allclose(c.grad_params(Xn, Th, rows), _fd_rows(lambda A: c.fun(Xn, A, rows), Th), atol=1e-8)
    assert c.fun(Xn, Th, np.zeros((0, 2))).tolist() == [[-1.0]] * 7  # no rows: the `empty` value


def _mixed(**kw):
    return symbolic.path_constraint([X, Y, H], [V, W], V**2 * sp.cos(H) - (X - OX) ** 2 - sp.Max(Y - OY, 0) ** 3 + W,
                                    row=(OX, OY), empty=-1.0, rho=30.0, name="mixed", **kw)


@pytest.mark.parametrize("make", [_mixed, lambda **kw: symbolic.path_constraint([X, Y, H], [V, W], X**2 + V * W - 1,
                                                                                  **kw),
                                  lambda **kw: clearance_constraint(0.45, **kw)],
                         ids=["mixed", "no rows", "clearance"])
def test_compiled_path_constraint_gives_the_plain_numbers(make, rng):
    """The numba loops and the NumPy expressions, over both sides of every Max and Piecewise.

    The same bits where the arithmetic is +, -, *, / and squares (the clearance); numba multiplies
    out the cube that NumPy's power rounds once, a last-bit difference.
    """
    compiled, plain = make(compiled=True), make(compiled=False)
    assert compiled.compiled and not plain.compiled
    width = len(compiled.row)
    for rows in (0, 1, 9):
        env = rng.uniform(-1.0, 1.0, (rows, 2))
        if rows > 1:
            env[1] = env[0]  # a repeated point: the clearance's zero-length segment (its Piecewise's other branch)
        Xn = rng.uniform(-1.0, 1.0, (40, 3))
        Th = rng.uniform(-1.0, 1.0, (40, 2))
        for name in ("fun", "grad_x", "grad_params"):
            a = getattr(compiled, name)(Xn[::2], Th[::2], env if width else None)  # strided nodes
            b = getattr(plain, name)(Xn[::2], Th[::2], env if width else None)
            assert a.shape == b.shape, name
            if make is _mixed:
                np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15, err_msg=name)
            else:
                assert np.array_equal(a, b), name


def test_compiled_path_constraint_needs_numba(monkeypatch):
    monkeypatch.setitem(sys.modules, "numba", None)
    with pytest.raises(ProblemDefinitionError, match="numba"):
        _mixed(compiled=True)
    assert not _mixed(compiled=False).compiled


def test_path_constraint_without_rows_has_one_value_per_node(rng):
    c = symbolic.path_constraint([X, Y, H], [V, W], X**2 + V * W - 1, rho=10.0)
    Xn, Th = rng.uniform(-1.0, 1.0, (5, 3)), rng.uniform(-1.0, 1.0, (5, 2))
    np.testing.assert_allclose(c.fun(Xn, Th, None)[:, 0], Xn[:, 0] ** 2 + Th[:, 0] * Th[:, 1] - 1, rtol=1e-15)
    assert c.max_rows(16) == 1 and c.rows(None).shape == (1, 0)


def test_clearance_constraint_is_the_distance_to_the_scan_segments(rng):
    """m^2 - dist^2 to every segment, computed directly, and the KS Jacobian over z against differences."""
    margin = 0.45
    c = clearance_constraint(margin)
    sc = navigation_problem("zigzag", 2)
    P = sc.problem.with_constraints(c)
    for _ in range(5):
        x = np.array([rng.uniform(1.0, 8.0), rng.uniform(-1.0, 3.0), rng.uniform(-np.pi, np.pi)])
        scan = range_scan(ENVIRONMENTS["zigzag"], x)
        R = segment_rows(scan)
        Xn = x + rng.normal(0.0, 0.5, (6, 3))
        a, b = R[:, :2], R[:, 2:]
        u = np.linspace(0.0, 1.0, 20001)[None, None, :, None]  # points along every segment
        q = a[None, :, None, :] + u * (b - a)[None, :, None, :]
        dist2 = np.min(np.sum((Xn[:, None, None, :2] - q) ** 2, axis=3), axis=2)
        np.testing.assert_allclose(c.fun(Xn, np.ones((6, 2)), scan), margin**2 - dist2, atol=1e-8)
        z = np.concatenate((rng.uniform([0.2, -1.0] * 3, [1.4, 1.0] * 3), np.sort(rng.uniform(0.2, 2.8, 2))))
        h, J = nonlinear_constraints(P.evaluate(x, 0.0, z, scan, gradient=True), jacobian=True)
        fd = fd_jacobian(lambda w, x=x, scan=scan: nonlinear_constraints(P.evaluate(x, 0.0, w, scan))[0], z)
        np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6)
    empty = c.node_values(Xn, [np.ones(2)] * 3, np.zeros(6, dtype=np.int64), np.zeros((0, 2)))
    assert empty.tolist() == [[-margin**2]] * 6


def test_goal_region_is_a_symbolic_terminal_constraint(rng):
    sc = orbit_problem(2)
    (g,) = variant("orbit", "goal region").build(sc)
    assert isinstance(g, symbolic.SymbolicTerminalConstraint)
    for _ in range(5):
        x = rng.uniform(-4.0, 4.0, 3)
        rho = np.hypot(x[0], x[1])
        np.testing.assert_allclose(g.values(x), [(rho - 2.0) ** 2 - 0.05**2], rtol=1e-13)
        np.testing.assert_allclose(g.jacobian(x), fd_jacobian(g.values, x), rtol=1e-7, atol=1e-9)


def test_the_prepared_rows_follow_the_scan_changed_in_place(rng):
    c = clearance_constraint(0.45)
    scan = range_scan(ENVIRONMENTS["forest"], np.array([2.0, 0.0, 0.0]))
    first = c.rows(scan).copy()
    scan[0] += 0.1
    assert not np.array_equal(c.rows(scan), first)
    np.testing.assert_array_equal(c.rows(scan), segment_rows(scan))


def test_bad_definitions_and_inputs_raise_the_librarys_errors():
    with pytest.raises(ProblemDefinitionError, match="give the value `empty`"):
        symbolic.path_constraint([X, Y, H], [V, W], X - OX, row=(OX,))
    with pytest.raises(ProblemDefinitionError, match="neither state"):
        symbolic.path_constraint([X, Y, H], [V, W], X - OX)
    with pytest.raises(ProblemDefinitionError, match="cannot depend on the time"):
        symbolic.path_constraint([X, Y, H], [V, W], X - symbolic.t)
    with pytest.raises(ProblemDefinitionError, match="row symbols"):
        symbolic.path_constraint([X, Y, H], [V, W], symbolic.env_sum((OX, OY), X - OX), row=(OX,), empty=0.0)
    with pytest.raises(ProblemDefinitionError, match="both row and state"):
        symbolic.path_constraint([X, Y, H], [V, W], X, row=(X,), empty=0.0)
    with pytest.raises(ProblemDefinitionError, match="rows"):
        symbolic.path_constraint([X, Y, H], [V, W], X - OX, row=(OX,), rows="segments", empty=0.0)
    with pytest.raises(ProblemDefinitionError, match="rho"):
        symbolic.path_constraint([X, Y, H], [V, W], X, rho=-1.0)
    with pytest.raises(ProblemDefinitionError, match="no expression"):
        symbolic.terminal_constraint([X, Y, H], [])
    with pytest.raises(ProblemDefinitionError, match="cannot depend on the time"):
        symbolic.terminal_constraint([X, Y, H], [X - symbolic.t])
    with pytest.raises(InvalidArgumentError, match="margin"):
        clearance_constraint(-0.1)
    c = symbolic.path_constraint([X, Y, H], [V, W], X - OX, row=(OX,), empty=0.0)
    with pytest.raises(InvalidArgumentError, match="rows of width 1"):
        c.fun(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(InvalidArgumentError, match="x has shape"):
        symbolic.terminal_constraint([X, Y, H], [X]).values(np.zeros(2))
    prepared = symbolic.path_constraint([X, Y, H], [V, W], X - OX, row=(OX,), rows=lambda env: env, empty=0.0)
    with pytest.raises(InvalidArgumentError, match="give max_rows"):
        prepared.max_rows(16)

"""Mistakes a new user makes, each a clear library error at the earliest point.

Every test asserts the library class, the built-in it derives from, and the
message. Also here: the shared validation helpers, the narrow filtering of
backend warnings, a quiet HiGHS, deterministic ProxQP, and the permissions of
written result files.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import qpsolvers
from sqpbmpc.problems import orbit_problem

import sqpbmpc
from sqpbmpc import (
    Behavior,
    InvalidArgumentError,
    MPCController,
    PathConstraint,
    ProblemDefinitionError,
    SQPOptions,
    SwitchedProblem,
    UnknownSolverError,
    constraints,
    dwell_time,
    solve_sqp,
)
from sqpbmpc import _validation as v

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def orbit():
    return orbit_problem(2)


def _raises(cls, builtin, match):
    """``pytest.raises`` for a library class that must also be the built-in ``builtin``."""
    assert issubclass(cls, builtin) and issubclass(cls, sqpbmpc.SQPBMPCError)
    return pytest.raises(cls, match=match)


# ---------------------------------------------------------------------------- the state's length
def test_x0_of_the_wrong_length_names_x0_and_the_expected_length(orbit):
    P = orbit.problem
    assert P.state_dim == 3  # declared by the unicycle behaviors
    with _raises(InvalidArgumentError, ValueError, r"^x0 has 2 components; the problem's behaviors expect 3$"):
        P.cost(np.zeros(2), 0.0, orbit.theta0, orbit.initial_tau())
    with _raises(InvalidArgumentError, ValueError, r"^x0 has 4 components; the problem's behaviors expect 3$"):
        P.gradient(np.zeros(4), 0.0, orbit.theta0, orbit.initial_tau())
    with _raises(InvalidArgumentError, ValueError, r"^x0 has 2 components; the problem's behaviors expect 3$"):
        solve_sqp(P, np.zeros(2), 0.0, orbit.theta0, orbit.initial_tau())


def test_declared_state_length():
    b = Behavior(lambda x, th: -x, 0, name="decay")
    P = SwitchedProblem([b], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 1.0, state_dim=2)
    assert P.state_dim == 2 and b.state_dim is None
    assert np.isfinite(P.cost([1.0, 1.0], 0.0, [[]], []))
    with _raises(InvalidArgumentError, ValueError, r"^x0 has 3 components; the problem's state_dim is 2$"):
        P.cost([1.0, 1.0, 1.0], 0.0, [[]], [])
    assert P.with_constraints().state_dim == 2
    c = Behavior(lambda x, th: -x, 0, state_dim=3)
    with _raises(ProblemDefinitionError, ValueError,
                 r"^state_dim = 2, but behavior 0 \(<lambda>\) declares state_dim = 3$"):
        SwitchedProblem([c], lambda x, th, e: 0.0, lambda x, e: 0.0, 1.0, state_dim=2)
    with _raises(ProblemDefinitionError, ValueError,
                 r"^the behaviors declare different state lengths: 0 .*: 3, 1 .*: 2$"):
        SwitchedProblem([c, Behavior(lambda x, th: -x, 0, state_dim=2)], lambda x, th, e: 0.0,
                        lambda x, e: 0.0, 1.0)
    with _raises(ProblemDefinitionError, ValueError, r"^state_dim must be a positive integer, got 0$"):
        Behavior(lambda x, th: -x, 0, state_dim=0)


def test_undeclared_length_is_fixed_by_the_behaviors_that_fail_on_another():
    line = Behavior(lambda x, th: np.array([th[0] - x[0]]) if x.shape == (1,) else x[5:], 1, name="line")
    P = SwitchedProblem([line], lambda x, th, e: float(x[0] ** 2), lambda x, e: 0.0, 1.0)
    assert P.state_dim is None
    # Before any state worked, nothing tells whether the state or the behavior is wrong.
    with _raises(ProblemDefinitionError, ValueError, r"^behavior 0 \(line\) returned shape \(0,\); expected "
                                                     r"\(2,\) for the state x0$"):
        P.cost([1.0, 2.0], 0.0, [[1.0]], [])
    assert np.isfinite(P.cost([1.0], 0.0, [[1.0]], []))
    with _raises(InvalidArgumentError, ValueError, r"^x0 has 2 components; the problem's behaviors expect 1$"):
        P.cost([1.0, 2.0], 0.0, [[1.0]], [])


def test_a_behavior_for_any_length_still_takes_any_length():
    b = Behavior(lambda x, th: -x, 0)
    P = SwitchedProblem([b], lambda x, th, e: float(x @ x), lambda x, e: 0.0, 1.0)
    assert P.cost([1.0], 0.0, [[]], []) == pytest.approx(P.cost([1.0, 0.0], 0.0, [[]], []))


def test_controller_step_with_a_wrong_state_shape(orbit):
    ctl = MPCController(orbit.problem, orbit.dt, theta0=orbit.theta0)
    with _raises(InvalidArgumentError, ValueError, r"^x has 2 components; the problem's behaviors expect 3$"):
        ctl.step(np.zeros(2), 0.0)
    with _raises(InvalidArgumentError, ValueError, r"^x must be one-dimensional, got shape \(3, 1\)$"):
        ctl.step(np.zeros((3, 1)), 0.0)
    assert ctl.steps == 0
    assert ctl.step(orbit.x0, 0.0).ok  # and a valid step plans normally


# ---------------------------------------------------------------------------- costs
def test_a_running_cost_returning_a_vector_is_found_at_the_probe(orbit):
    def vector_cost(x, th, env):
        return np.array([1.0, 2.0])

    good = orbit.problem.running_costs[0]
    P = SwitchedProblem(orbit.problem.behaviors, [good, vector_cost, good], orbit.problem.terminal_cost,
                        orbit.problem.horizon, params_lower=orbit.problem.params_lower,
                        params_upper=orbit.problem.params_upper)
    msg = (r"^the running cost of interval 1 \(vector_cost\) returned an array of shape \(2,\); "
           r"it must return a number$")
    with _raises(ProblemDefinitionError, ValueError, msg):
        P.cost(orbit.x0, 0.0, orbit.theta0, orbit.initial_tau())
    with _raises(ProblemDefinitionError, ValueError, msg):
        solve_sqp(P, orbit.x0, 0.0, orbit.theta0, orbit.initial_tau())
    # The unicycle problem declares its state length, so the controller's warm-up finds it when it is built.
    with _raises(ProblemDefinitionError, ValueError, msg):
        MPCController(P, orbit.dt, theta0=orbit.theta0)


def test_terminal_and_switch_costs_returning_non_numbers():
    b = Behavior(lambda x, th: th - x, 1)
    P = SwitchedProblem([b, b], lambda x, th, e: 0.0, lambda x, e: np.ones(3), 1.0)
    with _raises(ProblemDefinitionError, ValueError, r"^the terminal cost \(<lambda>\) returned an array of "
                                                     r"shape \(3,\)"):
        P.cost([0.0], 0.0, [[1.0], [1.0]], [0.5])
    Q = SwitchedProblem([b, b], lambda x, th, e: 0.0, lambda x, e: 0.0, 1.0, switch_cost=lambda a, c: None)
    with _raises(ProblemDefinitionError, ValueError, r"^the switch cost of switch 1 \(<lambda>\) returned a "
                                                     r"NoneType"):
        Q.cost([0.0], 0.0, [[1.0], [1.0]], [0.5])


def test_a_time_dependent_cost_is_probed_with_its_time():
    class TimedCost(sqpbmpc.RunningCost):
        time_dependent = True

    seen = []

    def vector_in_time(x, th, env, t):
        seen.append(t)
        return np.array([t, t])

    b = Behavior(lambda x, th: -x, 0)
    P = SwitchedProblem([b], TimedCost(vector_in_time), lambda x, e: 0.0, 1.0)
    with _raises(ProblemDefinitionError, ValueError, r"^the running cost of interval 0 \(vector_in_time\) returned "
                                                     r"an array of shape \(2,\)"):
        P.cost([1.0], 2.5, [[]], [])
    assert seen == [2.5]


def test_a_cost_that_raises_is_still_reported_by_the_evaluation():
    b = Behavior(lambda x, th: -x, 0)
    P = SwitchedProblem([b], lambda x, th, e: e["weight"] * float(x @ x), lambda x, e: 0.0, 1.0)
    with pytest.raises(TypeError):  # env None: the user's own error, unchanged
        P.cost([1.0], 0.0, [[]], [])
    assert P.cost([1.0], 0.0, [[]], [], env={"weight": 2.0}) > 0.0


# ---------------------------------------------------------------------------- constraints
@pytest.mark.parametrize("call, match", [
    (lambda: PathConstraint(3.0), r"^path constraint path: fun must be callable, got float$"),
    (lambda: PathConstraint(lambda x, th, e: x[0], grad_x="no"), r"path constraint path: grad_x must be callable"),
    (lambda: PathConstraint(lambda x, th, e: x[0], rho=0.0), r"path constraint path: rho must be a finite positive"),
    (lambda: sqpbmpc.TerminalConstraint(None), r"^terminal constraint terminal: fun must be callable, got NoneType$"),
    (lambda: dwell_time(-1.0), r"^dwell_time: min_interval must be a finite number >= 0, got -1\.0$"),
    (lambda: dwell_time(0.1, first=np.nan), r"^dwell_time: first must be a finite number >= 0, got nan$"),
    (lambda: dwell_time("long"), r"^dwell_time: min_interval must be a number, got 'long'$"),
    (lambda: sqpbmpc.pinned(0, 1.5, 0.0), r"^pinned: index must be a non-negative integer, got 1\.5$"),
    (lambda: sqpbmpc.rate_limit(0, np.nan), r"^rate_limit: max_change must be a number >= 0, got nan$"),
    (lambda: sqpbmpc.shared(0, [0, -1]), r"^shared: intervals\[1\] must be a non-negative integer, got -1$"),
])
def test_bad_constraints_fail_at_construction(call, match):
    with _raises(ProblemDefinitionError, ValueError, match):
        call()


def test_valid_constraints_keep_their_values():
    d = dwell_time(1, first=0)
    assert d == constraints.DwellTime(1.0, 0.0, None) and isinstance(d.min_interval, float)
    assert sqpbmpc.pinned(np.int64(1), 0, 2) == constraints.Pinned(1, 0, 2.0)
    assert sqpbmpc.shared(0, (np.int64(1), 2)).intervals == (1, 2)


# ---------------------------------------------------------------------------- backends
def test_qp_solver_of_the_wrong_type_is_an_invalid_argument(orbit):
    P = orbit.problem
    msg = r"^qp_solver must be a backend name or a callable, got int$"
    for call in (lambda: solve_sqp(P, orbit.x0, 0.0, orbit.theta0, orbit.initial_tau(), qp_solver=42),
                 lambda: MPCController(P, orbit.dt, qp_solver=42)):
        with _raises(InvalidArgumentError, ValueError, msg) as info:
            call()
        assert not isinstance(info.value, UnknownSolverError)
    with _raises(UnknownSolverError, ValueError, r"^unknown QP solver 'no-such-solver'; available: "):
        MPCController(P, orbit.dt, qp_solver="no-such-solver")


# ---------------------------------------------------------------------------- bounds
def test_nan_in_a_parameter_bound_says_nan():
    b = Behavior(lambda x, th: th[:1] - x, 2)
    L, T = (lambda x, th, e: 0.0), (lambda x, e: 0.0)
    with _raises(ProblemDefinitionError, ValueError, r"^params_lower contains NaN at position 1; use -inf or inf"):
        SwitchedProblem([b, b], L, T, 1.0, params_lower=[0.0, np.nan])
    with _raises(ProblemDefinitionError, ValueError, r"^params_upper contains NaN at position 3"):
        SwitchedProblem([b, b], L, T, 1.0, params_upper=np.array([1.0, 1.0, 1.0, np.nan]))
    with _raises(ProblemDefinitionError, ValueError, r"^params_lower\[1\] contains NaN; use -inf or inf"):
        SwitchedProblem([b, b], L, T, 1.0, params_lower=[None, [0.0, np.nan]])
    # None still means an unbounded interval, also where the entries are numbers of length 1.
    one = Behavior(lambda x, th: th - x, 1)
    P = SwitchedProblem([one, one], L, T, 1.0, params_lower=[0.0, None])
    np.testing.assert_array_equal(P.params_lower, [0.0, -np.inf])


# ---------------------------------------------------------------------------- time
def test_controller_time_must_not_go_back(orbit):
    ctl = MPCController(orbit.problem, orbit.dt, theta0=orbit.theta0, max_iter=3)
    ctl.step(orbit.x0, 1.0)
    with _raises(InvalidArgumentError, ValueError,
                 r"^t = 0\.5 is before the last step's time 1\.0: steps must not go back in time \(reset\(\) "
                 r"starts over\)$"):
        ctl.step(orbit.x0, 0.5)
    assert ctl.steps == 1
    assert ctl.step(orbit.x0, 1.0).ok  # the same instant again: a re-plan
    ctl.reset()
    assert ctl.step(orbit.x0, 0.5).ok


# ---------------------------------------------------------------------------- the validation helpers
@pytest.mark.parametrize("fun, value, match", [
    (v.real_number, True, r"^a must be a number, got True$"),
    (v.real_number, "1.0", r"^a must be a number, got '1\.0'$"),
    (v.real_number, float("nan"), r"^a must be a number, got nan$"),
    (v.finite_float, np.inf, r"^a must be finite, got inf$"),
    (v.finite_float, np.array([1.0]), r"^a must be a number"),
    (v.positive_float, 0.0, r"^a must be a finite positive number, got 0\.0$"),
    (v.positive_float, np.inf, r"^a must be a finite positive number, got inf$"),
    (v.non_negative_float, -1e-300, r"^a must be a finite number >= 0"),
    (v.non_negative_int, -1, r"^a must be a non-negative integer, got -1$"),
    (v.non_negative_int, 2.0, r"^a must be a non-negative integer, got 2\.0$"),
    (v.positive_int, np.int64(0), r"^a must be a positive integer, got "),
    (v.positive_int, True, r"^a must be a positive integer, got True$"),
    (v.float_vector, [[1.0], [2.0]], r"^a must be one-dimensional, got shape \(2, 1\)$"),
    (v.float_vector, [1.0, np.nan], r"^a contains non-finite values"),
    (v.float_vector, "ab", r"^a must be an array of numbers$"),
    (v.check_callable, 3, r"^a must be callable, got int$"),
])
@pytest.mark.parametrize("error", [InvalidArgumentError, ProblemDefinitionError])
def test_validation_helpers_raise_the_given_error_naming_the_value(fun, value, match, error):
    with _raises(error, ValueError, match):
        fun(value, "a", error)


def test_validation_helpers_return_converted_values():
    assert v.real_number(np.float32(0.5), "a", InvalidArgumentError) == 0.5
    assert v.real_number(-np.inf, "a", InvalidArgumentError) == -np.inf
    assert type(v.finite_float(np.array(2), "a", InvalidArgumentError)) is float
    assert v.positive_float(np.inf, "a", InvalidArgumentError, allow_inf=True) == np.inf
    assert v.non_negative_float(0, "a", InvalidArgumentError) == 0.0
    assert type(v.non_negative_int(np.int64(3), "a", InvalidArgumentError)) is int
    assert v.integer(-4, "a", InvalidArgumentError) == -4
    with pytest.raises(InvalidArgumentError, match=r"^a must be an integer >= 2, got 1$"):
        v.integer(1, "a", InvalidArgumentError, minimum=2)
    np.testing.assert_array_equal(v.float_vector(3, "a", InvalidArgumentError), [3.0])
    assert v.check_callable(None, "a", InvalidArgumentError, optional=True) is None
    assert v.check_callable(len, "a", InvalidArgumentError) is len


def test_options_keep_their_messages_and_accept_numpy_scalars():
    with _raises(InvalidArgumentError, ValueError, r"^SQPOptions\.tol must be a positive number, got 0$"):
        SQPOptions(tol=0)
    with _raises(InvalidArgumentError, ValueError, r"^SQPOptions\.max_iter must be a non-negative integer, got 1\.5"):
        SQPOptions(max_iter=1.5)
    with _raises(InvalidArgumentError, ValueError, r"^SQPOptions\.qp_tol \(or None\) must be a positive number"):
        SQPOptions(qp_tol=-1.0)
    assert SQPOptions(tol=np.float32(1e-6), max_iter=np.int64(5), max_time=np.inf).max_iter == 5


# ---------------------------------------------------------------------------- backend warnings and output
def _small_qp_problem():
    b = Behavior(lambda x, th: np.array([th[0] - x[0]]), 1)
    return SwitchedProblem([b, b], lambda x, th, e: 0.5 * (x[0] - 3.0) ** 2, lambda x, e: 0.0, 2.0,
                           params_lower=[0.0], params_upper=[1.0])


def test_an_unrelated_warning_inside_a_qp_solve_reaches_the_caller():
    def warning_backend(problem):
        warnings.warn("unrelated: the caller must see this", RuntimeWarning, stacklevel=1)
        return qpsolvers.solve_problem(problem, solver="daqp")

    with pytest.warns(RuntimeWarning, match="unrelated: the caller must see this"):
        res = solve_sqp(_small_qp_problem(), [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver=warning_backend)
    assert res.success


@pytest.mark.skipif("osqp" not in qpsolvers.available_solvers, reason="needs OSQP")
def test_the_backend_wrappers_reports_of_a_failed_solve_are_filtered():
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        res = solve_sqp(_small_qp_problem(), [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver="osqp",
                        options=SQPOptions(qp_options={"max_iter": 1}, qp_fallbacks=("daqp",), max_iter=5))
    assert res.qp_failures > 0  # OSQP stopped on its iteration limit, qpsolvers warned, the SQP recovered
    assert not [w for w in seen if "OSQP exited" in str(w.message)], [str(w.message) for w in seen]


@pytest.mark.skipif("osqp" not in qpsolvers.available_solvers, reason="needs OSQP")
def test_the_filters_hold_for_a_qp_alone_and_are_lifted_after_a_solve():
    """Entered once per SQP solve, the filter also covers a QP solved on its own, and ends with the solve."""
    from sqpbmpc.feasible import FeasibleSet
    from sqpbmpc.qp import QPSubproblem

    qp = QPSubproblem(FeasibleSet(np.zeros(2), np.ones(2), 1, 0.0, 2.0))
    z = np.array([0.5, 0.5, 1.0])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        qp.solve(np.eye(3), np.array([1.0, -1.0, 0.3]), z, "osqp", None, {"max_iter": 1, "raise_error": False})
        solve_sqp(_small_qp_problem(), [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver="osqp",
                  options=SQPOptions(qp_options={"max_iter": 1}, qp_fallbacks=("daqp",), max_iter=5))
        assert not [w for w in seen if "OSQP exited" in str(w.message)], [str(w.message) for w in seen]
        qpsolvers.solve_qp(np.eye(3), np.ones(3), solver="osqp", max_iter=1, raise_error=False)
    assert [w for w in seen if "OSQP exited" in str(w.message)]  # the caller's own call warns as before


def _prints_nothing_in_a_fresh_process(code: str) -> None:
    """Run ``code`` in a new interpreter (HiGHS prints its banner once per process) and check its standard output."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "", proc.stdout


@pytest.mark.skipif("highs" not in qpsolvers.available_solvers, reason="needs HiGHS")
def test_a_highs_solve_prints_nothing(capfd):
    res = solve_sqp(_small_qp_problem(), [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver="highs")
    assert res.success
    out, err = capfd.readouterr()
    assert out == "" and "HiGHS" not in err
    # The banner comes once per process, from the first HiGHS object: check a fresh process.
    code = ("import numpy as np, sqpbmpc\n"
            "b = sqpbmpc.Behavior(lambda x, th: np.array([th[0] - x[0]]), 1)\n"
            "P = sqpbmpc.SwitchedProblem([b, b], lambda x, th, e: 0.5 * (x[0] - 3.0) ** 2, lambda x, e: 0.0, 2.0,\n"
            "                            params_lower=[0.0], params_upper=[1.0])\n"
            "r = sqpbmpc.solve_sqp(P, [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver='highs')\n"
            "assert r.success\n")
    _prints_nothing_in_a_fresh_process(code)


@pytest.mark.skipif("highs" not in qpsolvers.available_solvers, reason="needs HiGHS")
def test_a_direct_qpsolvers_call_with_the_library_options_prints_nothing():
    """sqpbmpc bench calls qpsolvers itself with tolerance_options: no banner there either (fresh process)."""
    code = ("import numpy as np, qpsolvers\n"
            "from sqpbmpc.qp import tolerance_options\n"
            "prob = qpsolvers.Problem(np.eye(2), np.ones(2), lb=-np.ones(2), ub=np.ones(2))\n"
            "x = qpsolvers.solve_problem(prob, solver='highs', **tolerance_options('highs', 1e-10)).x\n"
            "assert np.allclose(x, -1.0)\n")
    _prints_nothing_in_a_fresh_process(code)


@pytest.mark.skipif("proxqp" not in qpsolvers.available_solvers, reason="needs ProxQP")
def test_proxqp_solves_are_reproducible_and_hit_active_bounds():
    """The same QP gives the same bits on every call (the dense backend does not), and meets its bounds."""
    from sqpbmpc.qp import tolerance_options

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    prob = qpsolvers.Problem(A @ A.T + np.eye(6), rng.normal(size=6), rng.normal(size=(3, 6)), rng.uniform(size=3),
                             None, None, -0.1 * np.ones(6), 0.1 * np.ones(6))
    opts = tolerance_options("proxqp", 1e-10)
    xs = []
    for _ in range(5):
        junk = [np.empty(int(k)) for k in rng.integers(1, 500, 30)]  # a different heap for every call
        xs.append(qpsolvers.solve_problem(prob, solver="proxqp", **opts).x)
        del junk
    assert all(np.array_equal(x, xs[0]) for x in xs)
    ref = qpsolvers.solve_problem(prob, solver="daqp").x
    assert np.max(np.abs(xs[0] - ref)) < 1e-8
    res = solve_sqp(_small_qp_problem(), [0.0], 0.0, [[0.2], [0.3]], [1.0], qp_solver="proxqp")
    assert res.theta[0][0] == 1.0 and res.theta[1][0] == 1.0


# ---------------------------------------------------------------------------- result files
@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
def test_result_files_get_the_mode_a_plain_write_gives(tmp_path):
    from sqpbmpc.experiments.io import atomic_write_json, atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.md", "report\n")
        atomic_write_json(tmp_path / "b.json", {"x": 1})
        assert (tmp_path / "a.md").stat().st_mode & 0o777 == 0o644  # world-readable, like open(..., "w")
        assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        atomic_write_text(tmp_path / "c.md", "private\n")
        assert (tmp_path / "c.md").stat().st_mode & 0o777 == 0o600
        os.umask(0o022)
        (tmp_path / "a.md").chmod(0o640)
        atomic_write_text(tmp_path / "a.md", "again\n")  # a replaced file keeps its mode
        assert (tmp_path / "a.md").stat().st_mode & 0o777 == 0o640
        assert (tmp_path / "a.md").read_text() == "again\n"
    finally:
        os.umask(old)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left

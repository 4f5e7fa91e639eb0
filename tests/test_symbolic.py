"""One-source symbolic models: exact derivatives, compiled kernels equal to the plain functions, errors."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sp = pytest.importorskip("sympy")
numba = pytest.importorskip("numba")

import sqpbmpc  # noqa: E402
from sqpbmpc import ProblemDefinitionError, SwitchedProblem, symbolic  # noqa: E402

from .helpers import central_fd  # noqa: E402

x, y, h = sp.symbols("x y h")
v, w = sp.symbols("v w")
ox, oy = sp.symbols("ox oy")
STATE = [x, y, h]
RHO3, RHO4 = 5.0, 4.0


@pytest.fixture(autouse=True, scope="module")
def _own_cache(tmp_path_factory):
    """This module's models are cached in a folder of its own, not in the user's cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SQPBMPC_CACHE_DIR", str(tmp_path_factory.mktemp("sqpbmpc-cache")))
        yield


def _arc():
    return symbolic.behavior(STATE, [v, w], [v * sp.cos(h), v * sp.sin(h), w], name="arc")


def _homing():
    """A second behavior: constant speed, turning towards the origin with gain w."""
    f = [v * sp.cos(h), v * sp.sin(h), w * (x * sp.sin(h) - y * sp.cos(h))]
    return symbolic.behavior(STATE, [v, w], f, name="homing")


def _nav_cost():
    return symbolic.running_cost(
        STATE, [v, w],
        (v - 1) ** 2 / 2 + w ** 2 / 4
        + RHO3 * symbolic.env_sum((ox, oy), sp.exp(-RHO4 * ((x - ox) ** 2 + (y - oy) ** 2))),
    )


def _rich_behavior():
    """Most supported functions, smooth where it is evaluated (|.| and the kinks away from the test points)."""
    a, b = sp.symbols("a b")
    f = [
        a * sp.tanh(y) + sp.atan2(y, x + 3) + sp.sqrt(x ** 2 + 1) * sp.exp(-h ** 2),
        b * sp.log(2 + sp.sin(x) ** 2) + sp.Abs(x - 10) + sp.Max(y, -20) + sp.cosh(h / 3) ** sp.Rational(3, 2),
        sp.Piecewise((a * x ** 2, x < -10), (a * sp.asinh(x) + b / (2 + y ** 2), True))
        + sp.Min(h, 20) * sp.acos(sp.tanh(b) / 2),
    ]
    return symbolic.behavior(STATE, [a, b], f, name="rich"), (a, b)


def _points(rng, k=8, p=2):
    for _ in range(k):
        yield rng.uniform(-2, 2, 3), rng.uniform(-1.5, 1.5, p), rng.uniform(-3, 3, (rng.integers(0, 6), 2))


# ------------------------------------------------------------------ the objects
def test_parts_are_the_library_objects():
    arc, L = _arc(), _nav_cost()
    phi = symbolic.terminal_cost(STATE, 10 * (x - 5) ** 2)
    assert isinstance(arc, sqpbmpc.Behavior) and isinstance(L, sqpbmpc.RunningCost)
    assert isinstance(phi, sqpbmpc.TerminalCost)
    assert arc.jac_x_supplied and arc.jac_params_supplied and L.grad_x_supplied and L.grad_params_supplied
    assert arc.n_params == 2 and arc.n_state == 3 and arc.name == "arc"
    assert L.env_width == 2
    P = SwitchedProblem([arc, arc, arc], running_cost=L, terminal_cost=phi, horizon=3.0)
    assert P.running_costs[0] is L and P.terminal_cost is phi
    np.testing.assert_allclose(arc.dynamics(np.array([1.0, 2.0, 0.3]), np.array([2.0, -1.0])),
                               [2 * np.cos(0.3), 2 * np.sin(0.3), -1.0], rtol=1e-15)


@pytest.mark.parametrize("make", [_arc, _homing, lambda: _rich_behavior()[0]], ids=["arc", "homing", "rich"])
def test_behavior_jacobians_are_exact(make, rng):
    beh = make()
    for xx, th, _ in _points(rng):
        checks = sqpbmpc.check_derivatives(beh, xx, th)
        assert len(checks) == 2
        assert all(c.ok(1e-8) for c in checks), [str(c) for c in checks]
        fd_x = np.array([central_fd(lambda z, i=i, th=th: beh.dynamics(z, th)[i], xx) for i in range(3)])
        np.testing.assert_allclose(beh.jac_x(xx, th), fd_x, rtol=1e-6, atol=1e-6)


def test_running_cost_gradients_are_exact_with_env_rows(rng):
    L = _nav_cost()
    for xx, th, env in _points(rng):
        env = np.vstack((env, xx[:2] + rng.normal(scale=0.3, size=(2, 2))))  # points near the robot: large terms
        checks = sqpbmpc.check_derivatives(L, xx, th, env)
        assert len(checks) == 2 and all(c.ok(1e-8) for c in checks), [str(c) for c in checks]
        want = (th[0] - 1) ** 2 / 2 + th[1] ** 2 / 4 + RHO3 * np.exp(-RHO4 * ((xx[:2] - env) ** 2).sum(1)).sum()
        assert L.fun(xx, th, env) == pytest.approx(want, rel=1e-14)
    assert L.fun(np.zeros(3), np.array([1.0, 0.0]), None) == 0.0
    np.testing.assert_array_equal(L.grad_x(np.zeros(3), np.zeros(2), np.zeros((0, 2))), np.zeros(3))


def test_terminal_and_switch_costs_are_exact(rng):
    phi = symbolic.terminal_cost(STATE, 10 * (x - 5) ** 2 + sp.cos(h) * y
                                 + symbolic.env_sum((ox, oy), 1 / (1 + (x - ox) ** 2 + (y - oy) ** 2)))
    v0, w0 = sp.symbols("v0 w0")
    sw = symbolic.switch_cost([v, w], [v0, w0], (v - v0) ** 2 + sp.exp(w * w0))
    assert isinstance(sw, sqpbmpc.SwitchCost)
    for xx, th, env in _points(rng):
        assert all(c.ok(1e-8) for c in sqpbmpc.check_derivatives(phi, xx, env=env))
        checks = sqpbmpc.check_derivatives(sw, th, rng.uniform(-1, 1, 2))
        assert len(checks) == 2 and all(c.ok(1e-8) for c in checks)


def test_terminal_values_of_many_states_are_the_one_state_values(rng):
    """``values`` runs the generated one-state arithmetic per row: the same numbers, to the last bit."""
    phi = symbolic.terminal_cost(STATE, 10 * (x - 5) ** 2 + sp.cos(h) * y ** 3
                                 + symbolic.env_sum((ox, oy), 1 / (1 + (x - ox) ** 2 + (y - oy) ** 2)))
    timed = symbolic.terminal_cost(STATE, 10 * (x - 5) ** 2 + (y - sp.sin(symbolic.t)) ** 2)
    X = rng.uniform(-20.0, 20.0, (400, 3))
    for env in (None, np.zeros((0, 2)), rng.uniform(-3.0, 3.0, (7, 2))):
        np.testing.assert_array_equal(phi.values(X, env), [phi.fun(xx, env) for xx in X])
    np.testing.assert_array_equal(timed.values(X, None, 2.5), [timed.fun(xx, None, 2.5) for xx in X])
    assert phi.values(np.zeros((0, 3)), None).shape == (0,)
    with pytest.raises(sqpbmpc.InvalidArgumentError, match=r"expects \(B, 3\)"):
        phi.values(np.zeros(3), None)


def test_same_model_in_other_symbols_is_one_model():
    a, b, c, s, o = sp.symbols("a b c s o")
    other = symbolic.behavior([a, b, c], [s, o], [s * sp.cos(c), s * sp.sin(c), o], name="arc")
    assert other._spec.key == _arc()._spec.key
    assert symbolic.compiled_model([other], symbolic.running_cost([a, b, c], [s, o], s ** 2)) is \
        symbolic.compiled_model([_arc()], symbolic.running_cost(STATE, [v, w], v ** 2))


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize("expr, words", [
    (v * sp.Symbol("k"), ["k", "neither state"]),
    (v * sp.Symbol("t"), ["t", "sqpbmpc.symbolic.t"]),
    (sp.Function("g")(x), ["undefined function g(x)"]),
    (sp.re(x) * v, ["re(x)", "not a real function"]),
    (sp.I * x, ["complex"]),
    (sp.gamma(x), ["gamma", "not supported"]),
    (sp.Integral(x, (x, 0, 1)) + v, ["Integral"]),
    (ox * v, ["ox", "env_sum"]),
])
def test_unsupported_expressions_are_named(expr, words):
    with pytest.raises(ProblemDefinitionError) as info:
        symbolic.behavior(STATE, [v, w], [expr, v, w])
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_definition_errors():
    with pytest.raises(ProblemDefinitionError, match="2 dynamics expressions for 3 states"):
        symbolic.behavior(STATE, [v], [v, v])
    with pytest.raises(ProblemDefinitionError, match="can only enter running and terminal costs"):
        symbolic.behavior(STATE, [v], [v, v, symbolic.env_sum(ox, ox * x)])
    with pytest.raises(ProblemDefinitionError, match="nested"):
        symbolic.env_sum(ox, symbolic.env_sum(oy, oy * x))
    with pytest.raises(ProblemDefinitionError, match="both state and parameter"):
        symbolic.behavior(STATE, [x], [x, x, x])
    with pytest.raises(ProblemDefinitionError, match="twice"):
        symbolic.behavior([x, x, h], [v], [v, v, v])
    with pytest.raises(ProblemDefinitionError, match="condition"):
        symbolic.running_cost(STATE, [v], x < v)
    with pytest.raises(ProblemDefinitionError, match="widths"):
        symbolic.running_cost(STATE, [v], symbolic.env_sum(ox, ox * x) + symbolic.env_sum((ox, oy), oy))
    with pytest.raises(ProblemDefinitionError, match="1 parameters, the behavior 'arc' 2"):
        symbolic.compiled_model([_arc()], symbolic.running_cost(STATE, [v], v ** 2))
    with pytest.raises(ProblemDefinitionError, match="not a SymbolicBehavior"):
        symbolic.compiled_model([sqpbmpc.Behavior(lambda a, b: a, 0)], _nav_cost())
    with pytest.raises(sqpbmpc.InvalidArgumentError, match="width 2"):
        _nav_cost().fun(np.zeros(3), np.zeros(2), np.zeros((3, 3)))
    with pytest.raises(sqpbmpc.InvalidArgumentError, match=r"expects \(3,\)"):
        _arc().dynamics(np.zeros(2), np.zeros(2))


# ------------------------------------------------------------------ the compiled model
def _string():
    """Three intervals: arc, homing, arc (two distinct pairs), and a cost per interval."""
    arc, hom = _arc(), _homing()
    L = _nav_cost()
    L2 = symbolic.running_cost(STATE, [v, w], (v - 0.5) ** 2 + w ** 2 + y ** 2)
    return [arc, hom, arc], [L, L2, L]


def test_a_problem_of_symbolic_parts_gets_its_compiled_model():
    behs, costs = _string()
    psi = symbolic.terminal_cost(STATE, x ** 2)
    P = SwitchedProblem(behs, costs, psi, 2.0)
    assert isinstance(P.compiled, sqpbmpc.CompiledModel)
    assert P.compiled is symbolic.compiled_model(behs, costs)  # one model per string and label in a process
    plain = sqpbmpc.Behavior(lambda xx, th: np.zeros(3), 2)
    assert SwitchedProblem([plain, behs[1], behs[2]], costs, psi, 2.0).compiled is None


def test_compiled_kernels_equal_the_plain_functions(rng):
    behs, costs = _string()
    model = symbolic.compiled_model(behs, costs, name="string")
    assert isinstance(model, sqpbmpc.CompiledModel) and model.in_place and model.empty_env.shape == (0, 2)
    assert model.name == "string"
    for xx, th, env in _points(rng, 12):
        for i, (b, c) in enumerate(zip(behs, costs)):
            f, L = model.rhs_values(i, xx, th, env)
            fx, fp, lx, lp = model.jac_values(i, xx, th, env)
            for got, want in ((f, b.dynamics(xx, th)), (L, c.fun(xx, th, env)), (fx, b.jac_x(xx, th)),
                              (fp, b.jac_params(xx, th)), (lx, c.grad_x(xx, th, env)),
                              (lp, c.grad_params(xx, th, env))):
                want = np.asarray(want, dtype=float)
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_rich_model_compiled_equals_plain(rng):
    beh, (a, b) = _rich_behavior()
    cost = symbolic.running_cost(STATE, [a, b], sp.Piecewise((x ** 2, x > 0), (-x ** 3, True)) + sp.Abs(a - 3) * y ** 2)
    model = symbolic.compiled_model([beh], cost)
    for xx, th, env in _points(rng, 12):
        f, L = model.rhs_values(0, xx, th, env)
        fx, fp, lx, lp = model.jac_values(0, xx, th, env)
        np.testing.assert_allclose(f, beh.dynamics(xx, th), rtol=1e-12)
        np.testing.assert_allclose(fx, beh.jac_x(xx, th), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fp, beh.jac_params(xx, th), rtol=1e-12, atol=1e-12)
        assert L == pytest.approx(cost.fun(xx, th, env), rel=1e-12)
        np.testing.assert_allclose(lx, cost.grad_x(xx, th, env), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(lp, cost.grad_params(xx, th, env), rtol=1e-12, atol=1e-12)
        assert all(c.ok(1e-8) for c in sqpbmpc.check_derivatives(cost, xx, th))


def _plan(P, rng):
    theta = [rng.uniform([0.3, -1.0], [1.5, 1.0]) for _ in range(P.n_intervals)]
    tau = np.sort(rng.uniform(0, P.horizon, P.n_switches))
    return theta, tau


def test_compiled_gradient_equals_plain_and_finite_differences(rng):
    behs, costs = _string()
    phi = symbolic.terminal_cost(STATE, 2 * ((x - 4) ** 2 + (y - 1) ** 2))
    model = symbolic.compiled_model(behs, costs)
    Pc = SwitchedProblem(behs, costs, phi, 3.0, steps_per_interval=20, compiled=model)
    Pp = SwitchedProblem(behs, costs, phi, 3.0, steps_per_interval=20)
    x0 = np.array([0.0, 0.2, 0.1])
    env = np.array([[1.5, 0.4], [2.0, -0.3], [2.5, 0.9]])
    lay = Pc.layout
    for _ in range(3):
        theta, tau = _plan(Pc, rng)
        Jc, gc = Pc.gradient(x0, 0.0, theta, tau, env)
        Jp, gp = Pp.gradient(x0, 0.0, theta, tau, env)
        assert Jc == pytest.approx(Jp, rel=1e-12)
        zc = np.concatenate(gc.theta + [gc.tau])
        zp = np.concatenate(gp.theta + [gp.tau])
        np.testing.assert_allclose(zc, zp, rtol=0, atol=1e-11 * max(1.0, np.abs(zp).max()))
        z = np.concatenate((lay.pack_theta(theta), tau))
        fd = central_fd(lambda q: Pc.evaluate(x0, 0.0, q, env).fun, z)
        assert np.max(np.abs(zc - fd)) <= 1e-6 * max(1.0, np.abs(fd).max()), (zc, fd)


def test_solve_reaches_the_optimum_of_the_hand_written_model():
    """The same small problem as symbolic objects (compiled) and as plain callables: the same SQP optimum."""
    arc = _arc()
    L = symbolic.running_cost(STATE, [v, w], (v - 1) ** 2 + w ** 2 / 2 + y ** 2)
    phi = symbolic.terminal_cost(STATE, 10 * (x - 2) ** 2 + 5 * (y - 0.5) ** 2)

    def f(s, th):
        return np.array([th[0] * np.cos(s[2]), th[0] * np.sin(s[2]), th[1]])

    def fx(s, th):
        return np.array([[0, 0, -th[0] * np.sin(s[2])], [0, 0, th[0] * np.cos(s[2])], [0, 0, 0.0]])

    def fp(s, th):
        return np.array([[np.cos(s[2]), 0], [np.sin(s[2]), 0], [0, 1.0]])

    hand = sqpbmpc.Behavior(f, 2, jac_x=fx, jac_params=fp, name="arc")
    hand_L = sqpbmpc.RunningCost(lambda s, th, e: (th[0] - 1) ** 2 + th[1] ** 2 / 2 + s[1] ** 2,
                                 lambda s, th, e: np.array([0, 2 * s[1], 0.0]),
                                 lambda s, th, e: np.array([2 * (th[0] - 1), th[1]]))
    hand_phi = sqpbmpc.TerminalCost(lambda s, e: 10 * (s[0] - 2) ** 2 + 5 * (s[1] - 0.5) ** 2,
                                    lambda s, e: np.array([20 * (s[0] - 2), 10 * (s[1] - 0.5), 0.0]))
    common = dict(horizon=2.0, steps_per_interval=20, params_lower=[0.0, -2.0], params_upper=[2.0, 2.0])
    Ps = SwitchedProblem([arc] * 3, L, phi, compiled=symbolic.compiled_model([arc] * 3, L), **common)
    Ph = SwitchedProblem([hand] * 3, hand_L, hand_phi, **common)
    opts = sqpbmpc.SQPOptions(tol=1e-10, max_iter=300)
    x0, theta0, tau0 = np.zeros(3), [np.array([1.0, 0.0])] * 3, np.array([0.6, 1.3])
    rs = sqpbmpc.solve_sqp(Ps, x0, 0.0, theta0, tau0, options=opts)
    rh = sqpbmpc.solve_sqp(Ph, x0, 0.0, theta0, tau0, options=opts)
    assert rs.success and rh.success, (rs.message, rh.message)
    assert rs.fun == pytest.approx(rh.fun, rel=1e-8, abs=1e-10)
    np.testing.assert_allclose(np.concatenate(rs.theta), np.concatenate(rh.theta), atol=1e-6)
    np.testing.assert_allclose(rs.tau, rh.tau, atol=1e-6)


# ------------------------------------------------------------------ the disk cache
_BUILD = r"""
import json, sys, time
import numpy as np, sympy as sp
import sqpbmpc
from sqpbmpc import SwitchedProblem, symbolic
start = time.perf_counter()
x, y, h, v, w, ox, oy = sp.symbols("x y h v w ox oy")
arc = symbolic.behavior([x, y, h], [v, w], [v * sp.cos(h), v * sp.sin(h), w], name="arc")
L = symbolic.running_cost([x, y, h], [v, w], (v - 1) ** 2 + w ** 2 / 2
                          + 50 * symbolic.env_sum((ox, oy), sp.exp(-4 * ((x - ox) ** 2 + (y - oy) ** 2))))
phi = symbolic.terminal_cost([x, y, h], 10 * (x - 5) ** 2 + (y - 1) ** 2)
model = symbolic.compiled_model([arc] * 3, L)
env = np.array([[1.0, 0.2], [2.0, -0.3]])
f, Lv = model.rhs_values(1, [0.3, 0.1, 0.2], [1.0, 0.5], env)
out = {"L": Lv, "f": f.tolist(), "plain": [L.fun([0.3, 0.1, 0.2], [1.0, 0.5], env), phi.fun([1.0, 2.0, 0.0], None),
                                           arc.jac_x([0.3, 0.1, 0.2], [1.0, 0.5]).tolist()]}
if "solve" in sys.argv:
    P = SwitchedProblem([arc] * 3, L, phi, horizon=3.0, compiled=model, params_lower=[0.0, -2.0],
                        params_upper=[1.5, 2.0])
    res = sqpbmpc.solve_sqp(P, np.array([0.0, 0.0, 0.1]), 0.0, [np.array([1.0, 0.1])] * 3, np.array([1.0, 2.0]), env)
    out["fun"] = res.fun
out["seconds"] = time.perf_counter() - start
out["cache"] = symbolic.cache_info()
print(json.dumps(out))
"""


def _build(cache, *args, timeout=600):
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "SQPBMPC_CACHE_DIR": str(cache)}
    proc = subprocess.run([sys.executable, "-c", _BUILD, *args], env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _entries_in(cache):
    return sorted((cache / "symbolic").glob("sqpbmpc_generated_*.py"))


def test_second_build_loads_from_the_cache_and_corrupt_entries_are_rebuilt(tmp_path):
    import concurrent.futures

    # Two processes building the same models at once into an empty cache.
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        both = list(pool.map(lambda _: _build(tmp_path), range(2)))
    cold = both[0]
    assert cold["cache"]["loaded"] + cold["cache"]["built"] == 4 and cold["cache"]["memory"] == 0
    assert both[0]["L"] == both[1]["L"] and both[0]["plain"] == both[1]["plain"]
    assert not list((tmp_path / "symbolic").glob("*.tmp"))
    files = _entries_in(tmp_path)
    assert len(files) == 4  # behavior, running and terminal costs, the model
    warm = _build(tmp_path)
    assert warm["cache"] == {"built": 0, "loaded": 4, "rebuilt": 0, "memory": 0}
    assert _entries_in(tmp_path) == files
    assert warm["L"] == cold["L"] and warm["f"] == cold["f"] and warm["plain"] == cold["plain"]
    assert cold["L"] == pytest.approx(cold["plain"][0], rel=1e-14)

    # A changed coefficient in the model's kernels (same length): the checksum fails, the entry is rebuilt.
    model = next(f for f in files if "_model_" in f.name)
    text = model.read_text()
    assert "50*_a0" in text
    model.write_text(text.replace("50*_a0", "51*_a0"))
    # numba's index of a function garbled as well: it is not trusted either.
    index = sorted((tmp_path / "symbolic" / "__pycache__").glob(f"{model.stem}.rhs-*.nbi"))
    assert index
    index[0].write_bytes(b"garbage")
    again = _build(tmp_path)
    assert again["cache"] == {"built": 0, "loaded": 3, "rebuilt": 1, "memory": 0}
    assert again["L"] == cold["L"]
    assert "51*_a0" not in model.read_text()

    # A file whose stored key is another one (a stale entry under this name) is rebuilt too.
    lines = model.read_text().split("\n")
    assert lines[1].startswith("# key: ")
    lines[1] = "# key: " + "0" * 64
    model.write_text("\n".join(lines))
    assert _build(tmp_path)["cache"]["rebuilt"] == 1
    assert _build(tmp_path)["cache"] == warm["cache"]


def test_without_a_writable_cache_models_are_made_in_memory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    run = _build(blocker / "cache")
    assert run["cache"] == {"built": 0, "loaded": 0, "rebuilt": 0, "memory": 4}


def test_cache_dir_rules(monkeypatch, tmp_path):
    monkeypatch.setenv("SQPBMPC_CACHE_DIR", str(tmp_path / "here"))
    assert symbolic.cache_dir() == tmp_path / "here"
    monkeypatch.delenv("SQPBMPC_CACHE_DIR")
    if sys.platform.startswith("linux"):
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert symbolic.cache_dir() == tmp_path / "xdg" / "sqpbmpc"
        monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
        assert symbolic.cache_dir() == Path.home() / ".cache" / "sqpbmpc"


@pytest.mark.slow
def test_warm_cache_makes_build_and_first_solve_at_least_3x_faster(tmp_path):
    cold = _build(tmp_path, "solve")
    warm = _build(tmp_path, "solve")
    assert warm["cache"]["loaded"] == 4 and cold["cache"]["built"] == 4
    assert warm["fun"] == cold["fun"]
    assert warm["seconds"] * 3 <= cold["seconds"], (cold["seconds"], warm["seconds"])


# ------------------------------------------------------------------ absolute time
T = symbolic.t


def _timed_string():
    """Dynamics and costs that depend on the absolute time: a drifting arc tracking y = sin t."""
    drift = symbolic.behavior(STATE, [v, w], [v * sp.cos(h) + sp.Rational(3, 10) * sp.cos(2 * T), v * sp.sin(h),
                                              w + sp.exp(-T) * x / 4], name="drifting arc")
    arc = _arc()
    L = symbolic.running_cost(STATE, [v, w], (v - 1) ** 2 + w ** 2 / 2 + 3 * (y - sp.sin(T)) ** 2)
    L2 = symbolic.running_cost(STATE, [v, w], (v - 1) ** 2 + (x - T) ** 2 / 4 + w ** 2)
    phi = symbolic.terminal_cost(STATE, 10 * (x - 5) ** 2 + (y - sp.sin(T)) ** 2)
    return [drift, arc, drift], [L, L2, L], phi


def test_the_target_example_of_the_issue(rng):
    arc = symbolic.behavior([x, y, h], [v, w], [v * sp.cos(h), v * sp.sin(h), w], name="arc")
    L = symbolic.running_cost([x, y, h], [v, w], (v - 1) ** 2 + w ** 2 / 2 + (y - sp.sin(symbolic.t)) ** 2)
    phi = symbolic.terminal_cost([x, y, h], 10 * (x - 5) ** 2)
    P = SwitchedProblem([arc, arc, arc], running_cost=L, terminal_cost=phi, horizon=3.0,
                        params_lower=[0.0, -2.0], params_upper=[2.0, 2.0],
                        compiled=symbolic.compiled_model([arc, arc, arc], L))
    assert L.time_dependent and not arc.time_dependent and not phi.time_dependent
    J, g = P.gradient([0.0, 0.0, 0.0], 1.0, [[1.0, 0.0]] * 3, [2.0, 3.0])
    assert np.isfinite(J) and all(np.isfinite(gi).all() for gi in g.theta) and np.isfinite(g.tau).all()
    # The cost integrates (y - sin t)^2 at the absolute time: a later start tracks another stretch.
    assert P.cost([0.0, 0.0, 0.0], 1.0, [[1.0, 0.0]] * 3, [2.0, 3.0]) != \
        P.cost([0.0, 0.0, 0.0], 2.0, [[1.0, 0.0]] * 3, [3.0, 4.0])


def test_time_derivatives_compiled_equal_plain_and_finite_differences(rng):
    behs, costs, _ = _timed_string()
    model = symbolic.compiled_model(behs, costs)
    assert model.time
    for xx, th, env in _points(rng, 6):
        tt = rng.uniform(-3, 3)
        for i, (b, c) in enumerate(zip(behs, costs)):
            f, L = model.rhs_values(i, xx, th, env, tt)
            fx, fp, lx, lp = model.jac_values(i, xx, th, env, tt)
            ft, lt = model.time_derivatives(i, xx, th, env, tt)
            np.testing.assert_allclose(f, b.dynamics(xx, th, tt), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(fx, b.jac_x(xx, th, tt), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(fp, b.jac_params(xx, th, tt), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(lx, c.grad_x(xx, th, env, tt), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(lp, c.grad_params(xx, th, env, tt), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(ft, b.jac_t(xx, th, tt), rtol=1e-12, atol=1e-12)
            assert L == pytest.approx(c.fun(xx, th, env, tt), rel=1e-12)
            assert lt == pytest.approx(c.grad_t(xx, th, env, tt), rel=1e-12, abs=1e-12)
            e = 1e-6
            np.testing.assert_allclose(ft, (b.dynamics(xx, th, tt + e) - b.dynamics(xx, th, tt - e)) / (2 * e),
                                       rtol=1e-6, atol=1e-7)
            assert lt == pytest.approx((c.fun(xx, th, env, tt + e) - c.fun(xx, th, env, tt - e)) / (2 * e),
                                       rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_time_dependent_gradient_matches_finite_differences(compiled, rng):
    """With time in the dynamics and the costs, the gradient over parameters and switch times is exact."""
    behs, costs, phi = _timed_string()
    P = SwitchedProblem(behs, costs, phi, 3.0, steps_per_interval=20,
                        compiled=symbolic.compiled_model(behs, costs) if compiled else None)
    x0 = np.array([0.0, 0.2, 0.1])
    for t0 in (0.0, 0.7, -2.3):
        theta, tau = _plan(P, rng)
        tau = t0 + tau
        J, g = P.gradient(x0, t0, theta, tau)
        grad = np.concatenate(g.theta + [g.tau])
        z = np.concatenate((P.layout.pack_theta(theta), tau - t0))
        fd = central_fd(lambda q, t0=t0: P.evaluate(x0, t0, q).fun, z, h=1e-5)
        assert np.max(np.abs(grad - fd)) <= 1e-6 * max(1.0, np.abs(fd).max()), (grad, fd)
        # The terminal cost is evaluated at the end of the horizon.
        traj = P.simulate(x0, t0, theta, tau)
        assert traj.terminal_cost == pytest.approx(10 * (traj.x[-1, 0] - 5) ** 2
                                                   + (traj.x[-1, 1] - np.sin(t0 + 3.0)) ** 2, rel=1e-14)


def test_time_dependent_compiled_gradient_equals_plain(rng):
    behs, costs, phi = _timed_string()
    Pc = SwitchedProblem(behs, costs, phi, 3.0, steps_per_interval=20, compiled=symbolic.compiled_model(behs, costs))
    Pp = SwitchedProblem(behs, costs, phi, 3.0, steps_per_interval=20)
    for _ in range(3):
        theta, tau = _plan(Pc, rng)
        Jc, gc = Pc.gradient([0.0, 0.2, 0.1], 1.3, theta, tau + 1.3)
        Jp, gp = Pp.gradient([0.0, 0.2, 0.1], 1.3, theta, tau + 1.3)
        assert Jc == pytest.approx(Jp, rel=1e-12)
        zc, zp = np.concatenate(gc.theta + [gc.tau]), np.concatenate(gp.theta + [gp.tau])
        np.testing.assert_allclose(zc, zp, rtol=0, atol=1e-11 * max(1.0, np.abs(zp).max()))


def test_hand_written_timed_model_and_the_old_forms():
    """CompiledModel(..., time=True) written by hand: the same numbers as the symbolic model; time needs in place."""

    @numba.njit(error_model="numpy")
    def rhs(i, t, x, th, env, f):
        f[0] = th[0] + np.sin(t)
        return (x[0] - t) ** 2 + th[0] ** 2

    @numba.njit(error_model="numpy")
    def jac(i, t, x, th, env, fx, fp, lx, lp, ft):
        fp[0, 0] = 1.0
        lx[0] = 2 * (x[0] - t)
        lp[0] = 2 * th[0]
        ft[0] = np.cos(t)
        return -2 * (x[0] - t)

    q, a = sp.symbols("q a")
    beh = symbolic.behavior([q], [a], [a + sp.sin(T)])
    cost = symbolic.running_cost([q], [a], (q - T) ** 2 + a ** 2)
    hand = sqpbmpc.CompiledModel(rhs, jac, in_place=True, time=True)
    with pytest.raises(ProblemDefinitionError, match="in place"):
        sqpbmpc.CompiledModel(rhs, jac, time=True)
    P1 = SwitchedProblem([beh, beh], cost, lambda s, e: s[0] ** 2, 2.0, compiled=hand)
    P2 = SwitchedProblem([beh, beh], cost, lambda s, e: s[0] ** 2, 2.0,
                         compiled=symbolic.compiled_model([beh] * 2, cost))
    J1, g1 = P1.gradient([0.5], 0.4, [[0.3], [-0.2]], [1.1])
    J2, g2 = P2.gradient([0.5], 0.4, [[0.3], [-0.2]], [1.1])
    assert J1 == pytest.approx(J2, rel=1e-13)
    np.testing.assert_allclose(np.concatenate(g1.theta + [g1.tau]), np.concatenate(g2.theta + [g2.tau]), rtol=1e-12)
    z = np.array([0.3, -0.2, 0.7])
    fd = central_fd(lambda w_: P1.evaluate(np.array([0.5]), 0.4, w_).fun, z, h=1e-5)
    np.testing.assert_allclose(np.concatenate(g1.theta + [g1.tau]), fd, rtol=1e-6, atol=1e-8)


def test_a_switch_cost_cannot_hold_time():
    v0 = sp.Symbol("v0")
    with pytest.raises(ProblemDefinitionError, match="switch cost cannot depend on the time"):
        symbolic.switch_cost([v], [v0], (v - v0) ** 2 * T)

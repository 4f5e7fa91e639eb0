"""The solver comparison: results schema, resume, recorded failures, executors, the outer methods."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem, orbit_problem

import sqpbmpc
from sqpbmpc import SQPOptions
from sqpbmpc.cli import main
from sqpbmpc.experiments.cases import Case
from sqpbmpc.experiments.compare import compare, comparison_cases, comparison_tasks
from sqpbmpc.experiments.methods import METHODS, StepRecorder, make_controller, make_optimizer
from sqpbmpc.experiments.report import shifted_geometric_mean
from sqpbmpc.experiments.results import RESULT_COLUMNS, ResultsSchemaError, read_results, write_results

ROOT = Path(__file__).resolve().parents[1]

#: Three MPC steps of the orbit: enough to exercise every column, short enough for the default suite.
TINY = [Case("orbit", None, 1, duration=0.3)]


def raising_backend(problem):
    """A QP backend that always fails."""
    raise RuntimeError("this backend is broken on purpose")


def tiny_compare(out, **kw):
    kw.setdefault("cases", TINY)
    kw.setdefault("methods", ["sqp", "projected-gradient"])
    kw.setdefault("qp_solvers", ["osqp", "clarabel"])
    kw.setdefault("qp_profiles", ["1e-10"])
    kw.setdefault("echo", lambda msg: None)
    return compare(out, **kw)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    res = tiny_compare(out, methods=["sqp", "projected-gradient", "slsqp"], qp_profiles=["default", "1e-10"])
    return out, res


# --------------------------------------------------------------------------- schema
def test_results_have_the_fixed_typed_columns(tiny_run):
    out, res = tiny_run
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == RESULT_COLUMNS
    rows = read_results(out / "results.csv")
    # one row per case x backend x profile for the SQP, one per case for the other methods
    assert len(rows) == 2 * 2 + 2 == len(res.rows)
    assert len({r.key for r in rows}) == len(rows)
    for r in rows:
        assert r.status == "ok", r.failure_reason
        assert isinstance(r.steps, int) and r.steps == 3
        assert isinstance(r.task_success, bool)
        assert r.step_time_median_s > 0 and r.step_time_p90_s >= r.step_time_median_s
        assert r.step_time_max_s >= r.step_time_p90_s
        assert r.max_plan_violation == 0.0
        assert r.relative_cost >= 1.0
        assert (out / "logs" / r.case_id).is_dir()
    sqp = [r for r in rows if r.method == "sqp"]
    assert all(r.qp_solves > 0 and 0.0 <= r.qp_success_rate <= 1.0 and r.qp_time_median_s > 0 for r in sqp)
    others = [r for r in rows if r.method != "sqp"]
    assert all(r.qp_solver == "-" and r.qp_solves == 0 and math.isnan(r.qp_success_rate) for r in others)
    assert min(r.relative_cost for r in rows) == 1.0


def test_results_round_trip_and_validation(tmp_path, tiny_run):
    out, _ = tiny_run
    rows = read_results(out / "results.csv")
    path = tmp_path / "results.csv"
    write_results(path, rows + rows)  # duplicates collapse to one row per key
    again = read_results(path)
    assert [r.key for r in again] == [r.key for r in rows]
    for a, b in zip(again, rows):
        for c in RESULT_COLUMNS:
            va, vb = getattr(a, c), getattr(b, c)
            assert va == vb or (isinstance(va, float) and math.isnan(va) and math.isnan(vb)), c
    text = path.read_text().splitlines()
    bad_value = [text[0], text[1].replace(",ok,", ",fine,", 1)]
    (tmp_path / "v.csv").write_text("\n".join(bad_value) + "\n")
    with pytest.raises(ResultsSchemaError, match="status"):
        read_results(tmp_path / "v.csv")
    cols = text[1].split(",")
    cols[RESULT_COLUMNS.index("steps")] = "three"
    (tmp_path / "t.csv").write_text(text[0] + "\n" + ",".join(cols) + "\n")
    with pytest.raises(ResultsSchemaError, match="steps"):
        read_results(tmp_path / "t.csv")
    (tmp_path / "h.csv").write_text(text[0].replace("closed_loop_cost", "cost") + "\n")
    with pytest.raises(ResultsSchemaError, match="header"):
        read_results(tmp_path / "h.csv")
    (tmp_path / "d.csv").write_text("\n".join([text[0], text[1], text[1]]) + "\n")
    with pytest.raises(ResultsSchemaError, match="duplicate"):
        read_results(tmp_path / "d.csv")


def test_shifted_geometric_mean_known_values():
    assert shifted_geometric_mean([0.02]) == pytest.approx(0.02)
    assert shifted_geometric_mean([0.0, 0.0]) == pytest.approx(0.0)
    assert shifted_geometric_mean([0.01, 0.03]) == pytest.approx(math.sqrt(0.02 * 0.04) - 0.01)
    assert shifted_geometric_mean([1.0, 4.0], shift=0.0) == pytest.approx(2.0)
    assert math.isnan(shifted_geometric_mean([]))


# --------------------------------------------------------------------------- the report
def test_report_numbers_come_from_the_results(tiny_run):
    out, res = tiny_run
    report = (out / "report.md").read_text()
    rows = read_results(out / "results.csv")
    for name in ("numpy", "scipy", "qpsolvers", "osqp", "clarabel", "CPU count", "platform"):
        assert name in report
    # The fastest configuration at equal cost, recomputed from results.csv alone.
    equal = [r for r in rows if r.relative_cost <= 1.01]
    best = min(equal, key=lambda r: r.step_time_median_s)
    assert f"fastest at equal cost: **{best.config}**" in report
    line = next(ln for ln in report.splitlines() if ln.startswith(f"| {best.config} |"))
    assert f"| {1e3 * best.step_time_median_s:.2f} |" in line  # one case: the mean is the value
    assert (out / "step_time_by_backend.png").stat().st_size > 0
    assert (out / "cost_by_method.png").stat().st_size > 0


# --------------------------------------------------------------------------- resume
class Interrupt(Exception):
    pass


def test_resume_after_an_interruption_loses_and_duplicates_nothing(tmp_path):
    cases = [Case("orbit", None, 0, duration=0.3), Case("orbit", None, 1, duration=0.3)]
    kw = dict(cases=cases, methods=["sqp", "projected-gradient"], qp_solvers=["osqp", "daqp"])
    expected = {t.key for t in comparison_tasks(cases, ["osqp", "daqp"], ["sqp", "projected-gradient"],
                                                ["1e-10"])}
    seen = []

    def stop_after_two(row):
        seen.append(row.key)
        if len(seen) == 2:
            raise Interrupt

    with pytest.raises(Interrupt):
        tiny_compare(tmp_path, on_result=stop_after_two, **kw)
    first = read_results(tmp_path / "results.csv")
    assert [r.key for r in first] == sorted(seen, key=lambda k: [r.key for r in first].index(k))
    assert len(first) == 2
    res = tiny_compare(tmp_path, **kw)
    assert res.skipped == 2 and res.ran == len(expected) - 2
    final = read_results(tmp_path / "results.csv")
    assert {r.key for r in final} == expected and len(final) == len(expected)
    kept = {r.key: r for r in final}
    for r in first:  # the rows written before the interruption are kept as they were
        assert kept[r.key].step_time_median_s == r.step_time_median_s
        assert kept[r.key].closed_loop_cost == r.closed_loop_cost
    # A third call finds everything done.
    assert tiny_compare(tmp_path, **kw).ran == 0


# --------------------------------------------------------------------------- failures
def test_failing_backends_are_recorded_not_dropped(tmp_path):
    res = tiny_compare(tmp_path, methods=["sqp"], qp_solvers=[raising_backend, "no-such-solver", "osqp"])
    rows = {r.qp_solver: r for r in read_results(tmp_path / "results.csv")}
    assert set(rows) == {"raising_backend", "no-such-solver", "osqp"} and len(res.rows) == 3
    broken = rows["raising_backend"]
    assert broken.status == "ok" and broken.qp_solves > 0
    assert broken.qp_failures == broken.qp_solves and broken.qp_success_rate == 0.0
    assert "QP solves failed" in broken.failure_reason
    unknown = rows["no-such-solver"]
    assert unknown.status == "failed" and "UnknownSolverError" in unknown.failure_reason
    assert math.isnan(unknown.step_time_median_s)
    assert rows["osqp"].status == "ok" and rows["osqp"].qp_success_rate == 1.0
    report = (tmp_path / "report.md").read_text()
    assert "no-such-solver" in report and "UnknownSolverError" in report
    # A failed run is a result: a resumed comparison keeps it unless asked to retry.
    assert tiny_compare(tmp_path, methods=["sqp"], qp_solvers=[raising_backend, "no-such-solver", "osqp"]).ran == 0
    again = tiny_compare(tmp_path, methods=["sqp"], qp_solvers=[raising_backend, "no-such-solver", "osqp"],
                         retry_failed=True)
    assert again.ran == 1


def test_bad_input_fails_at_once(tmp_path, capsys):
    with pytest.raises(Exception, match="unknown method"):
        comparison_tasks(TINY, ["osqp"], ["newton"])
    assert main(["compare", "--out", str(tmp_path), "--methods", "newton"]) == 2
    assert main(["compare", "--out", str(tmp_path), "--qp-solvers", "no-such-solver"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("sqpbmpc: error:") for line in err)
    assert not (tmp_path / "results.csv").exists()


def test_quick_suite_covers_every_environment_and_backend():
    cases = comparison_cases(quick=True)
    assert {c.env for c in cases if c.problem == "navigation"} == {"forest", "gap", "zigzag"}
    assert {c.switches for c in cases} == {1, 2} and any(c.problem == "orbit" for c in cases)
    full = comparison_cases()
    assert {c.switches for c in full} == {0, 1, 2, 3, 4} and all(c.duration is None for c in full)
    # navigation from 3 starts in the full suite (the nominal one and two perturbed), 1 in the quick one
    starts = {}
    for c in full:
        if c.problem == "navigation":
            starts.setdefault((c.env, c.switches), set()).add(dict(c.overrides).get("x0"))
    assert all(len(v) == 3 and None in v for v in starts.values()) and len(starts) == 15
    assert all(not c.overrides for c in cases)
    assert len(comparison_cases(quick=True, problems=["gap"], starts=4)) == 2 * 4
    tasks = comparison_tasks(cases, methods=["sqp", "projected-gradient", "slsqp"])
    assert {t.backend for t in tasks if t.method == "sqp"} == set(sqpbmpc.available_qp_solvers())
    assert {"osqp", "clarabel"} <= {t.backend for t in tasks}


# --------------------------------------------------------------------------- executors
def test_dask_executor_runs_the_same_rows(tmp_path):
    distributed = pytest.importorskip("distributed", reason="dask's distributed is not installed (the dask extra)")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        res = tiny_compare(tmp_path, methods=["sqp"], qp_solvers=["osqp"],
                           dask_scheduler=cluster.scheduler_address)
    rows = read_results(tmp_path / "results.csv")
    assert res.ran == 1 and len(rows) == 1 and rows[0].status == "ok" and rows[0].steps == 3
    assert "Dask scheduler" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_process_pool_and_a_killed_run_resume(tmp_path):
    """Kill the command line after its first finished run; the rerun completes the table."""
    cmd = [sys.executable, "-m", "sqpbmpc", "compare", "--out", str(tmp_path), "--problems", "orbit",
           "--switches", "0", "1", "--duration", "0.5", "--methods", "sqp", "projected-gradient",
           "--qp-solvers", "osqp", "daqp", "--qp-profiles", "1e-10", "--jobs", "2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    path = tmp_path / "results.csv"
    deadline = time.monotonic() + 180
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and len(path.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            import os

            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    first = read_results(path)  # whatever was written is a valid table
    assert 1 <= len(first)
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    final = read_results(path)
    assert len(final) == 6 and len({r.key for r in final}) == 6
    keys = {r.key: r for r in final}
    for r in first:
        assert keys[r.key].step_time_median_s == r.step_time_median_s
    assert re.search(r"\d+ resumed", done.stdout)


# --------------------------------------------------------------------------- the outer methods
@pytest.mark.parametrize("method", [m for m in METHODS if m != "casadi-ipopt"])
def test_every_method_plugs_into_the_controller_step(method):
    sc = orbit_problem(2)
    recorder = StepRecorder(make_optimizer(method, sc, "osqp"))
    ctl = make_controller(method, sc, "osqp", SQPOptions.for_mpc(max_iter=10), optimizer=recorder)
    assert type(ctl) is sqpbmpc.MPCController and ctl.optimizer is recorder  # composed, not subclassed
    x, t = sc.x0, 0.0
    costs = []
    for _ in range(3):
        step = ctl.step(x, t)
        r = step.result
        assert step.ok and r is not None
        if method != "sqp":
            assert r.message.startswith(method)  # the method solved it, not the SQP
        assert isinstance(r.status, sqpbmpc.SQPStatus) and r.success == r.status.converged
        th = np.concatenate(step.plan_theta)
        assert np.all(th >= sc.problem.params_lower) and np.all(th <= sc.problem.params_upper)
        assert step.plan_tau[0] >= t + sc.dt and np.all(np.diff(step.plan_tau) >= 0)
        assert step.plan_tau[-1] <= t + sc.problem.horizon
        assert r.fun == pytest.approx(sc.problem.cost(x, t, step.plan_theta, step.plan_tau))
        rec = recorder.records[t][-1]  # the step's call (after the warm-up's at t = 0), found by its numbers
        assert rec["fun"] == r.fun and rec["nit"] == r.nit and recorder.record(t, r.status, r.nit, r.fun) is rec
        assert recorder.record(t, r.status, r.nit + 1, r.fun) is None
        costs.append(r.fun)
        t += sc.dt
    assert sorted(recorder.records) == pytest.approx([0.0, sc.dt, 2 * sc.dt])
    # One step from the initial plan decreases the cost.
    ctl.reset()
    theta0, tau0 = ctl.initial_plan(0.0)
    J0 = sc.problem.cost(sc.x0, 0.0, theta0, tau0)
    assert ctl.step(sc.x0, 0.0).result.fun < J0


def test_nothing_subclasses_the_controller():
    """Outer methods are composed into MPCController (optimizer=), never subclasses overriding a step.

    The one subclass is the StringSelector, a controller of controllers (not an outer method): it overrides
    every public method of the controller, which tests/test_selection.py checks.
    """
    import ast

    for path in sorted((ROOT / "sqpbmpc").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and (path.name, node.name) != ("selection.py", "StringSelector"):
                bases = [ast.unparse(b) for b in node.bases]
                assert not any(b.endswith("MPCController") for b in bases), f"{path.name}: {node.name}({bases})"


def test_outer_methods_measure_violation_by_plan_violation():
    """A returned point's violation is the library's plan_violation, in absolute switch times."""
    from sqpbmpc.experiments.outer import StepProblem
    from sqpbmpc.feasible import plan_violation

    sc = orbit_problem(2)
    P = sc.problem
    step = StepProblem(P, sc.x0, 3.0, None, SQPOptions.for_mpc(), sc.dt)
    z = step.start(sc.theta0, sc.initial_tau(3.0))
    assert step.violation(z) == 0.0
    bad = z.copy()
    bad[P.layout.n_theta] = 0.5 * sc.dt  # first interval too short
    bad[0] = P.params_upper[0] + 0.25  # a parameter above its bound
    expected = plan_violation(P, 3.0, P.layout.unpack_theta(bad), 3.0 + bad[P.layout.n_theta:], sc.dt)
    assert step.violation(bad) == expected == pytest.approx(0.25)
    assert step.violation(step.project(bad)) == 0.0


@pytest.mark.slow  # 30 s: IPOPT NLP builds for every problem
def test_casadi_transcription_is_the_same_cost():
    pytest.importorskip("casadi", reason="casadi is not installed (the casadi extra)")
    from sqpbmpc.experiments.casadi_baseline import CasadiIpopt, CasadiStepSolver, solve_mpc_step

    rng = np.random.default_rng(7)
    for sc, x0 in ((orbit_problem(2), np.array([-1.0, 0.5, 0.3])),
                   (navigation_problem("forest", 2), np.array([2.0, 0.2, 0.1]))):
        P = sc.problem
        env = sc.sense(x0)
        solver = CasadiStepSolver(sc, 0.1)
        for _ in range(3):
            z = np.concatenate((rng.uniform(P.params_lower, P.params_upper),
                                np.sort(rng.uniform(0.0, P.horizon, P.n_switches))))
            assert solver.cost(x0, z, env) == pytest.approx(P.evaluate(x0, 0.0, z, env).fun, rel=1e-12)
    sc = orbit_problem(2)
    ctl = sqpbmpc.MPCController(sc.problem, sc.dt, options=SQPOptions(max_iter=50), theta0=sc.theta0,
                                optimizer=CasadiIpopt(sc), warm_hessian=False)
    step = ctl.step(sc.x0, 0.0)
    assert step.ok and step.result.message.startswith("casadi-ipopt")
    theta0, tau0 = ctl.initial_plan(0.0)
    assert step.result.fun < sc.problem.cost(sc.x0, 0.0, theta0, tau0)
    one = solve_mpc_step(sc, sc.x0, 0.0, theta0, tau0, options=SQPOptions(max_iter=50))
    assert one.fun == step.result.fun

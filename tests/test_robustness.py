"""The route-robustness experiment: its starts, cases, statistics, targets, report, figure and resumption."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sqpbmpc import InvalidArgumentError
from sqpbmpc.cli import main
from sqpbmpc.experiments import robustness as rb
from sqpbmpc.experiments.cases import ENV_NAMES, Case
from sqpbmpc.experiments.results import read_results
from sqpbmpc.experiments.runner import failure_row, step_log_path

ROOT = Path(__file__).resolve().parents[1]


def quiet(msg):
    pass


# --------------------------------------------------------------------------- starts and cases
def test_starts_are_deterministic_nominal_first_and_within_the_bounds():
    s = rb.robustness_starts(8)
    assert s == rb.robustness_starts(8)  # deterministic
    assert s[0] == (0.0, 0.0, 0.0)
    assert len(s) == 8 == len(set(s))
    d = np.abs(np.asarray(s[1:]))
    assert np.all(d <= np.asarray(rb.PERTURBATION) + 1e-12)
    assert np.all(d.max(axis=0) > 0.5 * np.asarray(rb.PERTURBATION))  # they do spread over the bounds
    assert all(v == round(v, 4) for st in s for v in st)
    assert all(math.copysign(1.0, v) > 0 for st in s for v in st if v == 0)  # no -0.0 in a case id
    assert rb.robustness_starts(3) == s[:3]  # the quick run's starts are the first of the full run's
    assert rb.robustness_starts(8, seed=rb.SEED + 1)[1:] != s[1:]
    for bad in (0, -1, 2.5, True):
        with pytest.raises(InvalidArgumentError):
            rb.robustness_starts(bad)


def test_cases_cover_every_environment_start_and_configuration():
    cases = rb.robustness_cases(casadi=True)
    assert len(cases) == len(ENV_NAMES) * 8 * 3
    assert len({c.key for c in cases}) == len(cases)
    starts = rb.robustness_starts(8)
    for env in ENV_NAMES:
        mine = [c for c in cases if c.env == env]
        for cfg in rb.CONFIGURATIONS:
            got = [dict(c.overrides)["x0"] for c in mine if rb.config_of(c) == cfg]
            assert got == starts, (env, cfg)
    assert all(c.switches == 2 and c.duration is None and c.problem == "navigation" for c in cases)
    ms = [c for c in cases if rb.config_of(c) == "multistart"]
    assert all(c.multistart and c.method == "sqp" for c in ms)
    assert all(not c.multistart for c in cases if rb.config_of(c) == "warmonly")
    # the configurations of one start follow each other
    assert [rb.config_of(c) for c in cases[:3]] == list(rb.CONFIGURATIONS)
    quick = rb.robustness_cases(quick=True, casadi=False)
    assert {c.env for c in quick} == {"forest"} and len(quick) == 3 * 2
    assert "ipopt" not in {rb.config_of(c) for c in quick}
    with pytest.raises(InvalidArgumentError):
        rb.robustness_cases(environments=["moon"])


def test_settings_change_every_run_but_not_the_starts():
    cases = rb.robustness_cases(starts=2, environments=["gap"], casadi=True, settings={"n_rays": 32, "rho3": 30.0})
    assert len(cases) == 2 * 3
    assert all(dict(c.overrides)["n_rays"] == 32 and dict(c.overrides)["rho3"] == 30.0 for c in cases)
    assert [dict(c.overrides)["x0"] for c in cases[::3]] == rb.robustness_starts(2)
    assert all(rb.start_of(failure_row(c, "", 0.0)) == dict(c.overrides)["x0"] for c in cases)
    with pytest.raises(InvalidArgumentError, match="x0 is set by the experiment's starts"):
        rb.robustness_cases(settings={"x0": (0.0, 0.0, 0.0)})


def test_rows_give_back_their_configuration_and_start():
    for case in rb.robustness_cases(starts=3, environments=["gap"], casadi=True):
        row = failure_row(case, "", 0.0)
        assert rb.config_of(row) == rb.config_of(case)
        assert rb.start_of(row) == dict(case.overrides)["x0"]
    assert rb.start_of(failure_row(Case("navigation", "gap", 2), "", 0.0)) == (0.0, 0.0, 0.0)
    with pytest.raises(InvalidArgumentError):
        rb.config_of(failure_row(Case("navigation", "gap", 2, method="slsqp"), "", 0.0))


# --------------------------------------------------------------------------- synthetic rows
def synthetic(env, cfg, start_index, cost, *, success=True, collision=False, ok=True):
    """A finished (or failed) row of the experiment with the given outcome."""
    starts = rb.robustness_starts(max(8, start_index + 1))
    kw = dict(overrides={"x0": starts[start_index]})
    kw.update({"multistart": dict(), "warmonly": dict(multistart=False), "ipopt": dict(method="casadi-ipopt")}[cfg])
    row = failure_row(Case("navigation", env, 2, **kw), "boom", 1.0)
    if not ok:
        return row
    return dataclasses.replace(row, status="ok", failure_reason="", closed_loop_cost=float(cost),
                               task_success=bool(success), reached_goal=bool(success), collision=bool(collision),
                               steps=10)


def synthetic_experiment(rng, env="forest", n=8, ours=None, ipopt=None, warm=None, t_ours=0.002, t_ipopt=0.03):
    """Rows and step times of one environment: costs per configuration, step times around t_* (s)."""
    ours = rng.uniform(5, 9, n) if ours is None else ours
    ipopt = rng.uniform(6, 12, n) if ipopt is None else ipopt
    warm = rng.uniform(5, 80, n) if warm is None else warm
    rows, times = [], {}
    for cfg, costs, t in (("multistart", ours, t_ours), ("warmonly", warm, t_ours / 3), ("ipopt", ipopt, t_ipopt)):
        for i, c in enumerate(costs):
            r = synthetic(env, cfg, i, c)
            rows.append(r)
            times[r.key] = t * rng.uniform(0.5, 1.5, 20 + i)
    return rows, times


def test_statistics_agree_with_numpy(rng):
    rows, times = synthetic_experiment(rng)
    rows.append(synthetic("gap", "multistart", 0, 3.0, success=False))
    rows.append(synthetic("gap", "multistart", 1, 4.0, collision=True, success=False))
    rows.append(synthetic("gap", "multistart", 2, 0.0, ok=False))
    stats = rb.robustness_statistics(rows, times)
    assert [(s.env, s.config) for s in stats] == [("forest", c) for c in rb.CONFIGURATIONS] + [("gap", "multistart")]
    for s in stats[:3]:
        mine = [r for r in rows if r.env == s.env and rb.config_of(r) == s.config]
        costs = np.array([r.closed_loop_cost for r in mine])
        pooled = np.concatenate([times[r.key] for r in mine])
        assert s.runs == s.finished == 8 == s.successes and s.collisions == 0
        assert s.cost_median == pytest.approx(np.median(costs), rel=1e-15)
        assert s.cost_p90 == pytest.approx(np.percentile(costs, 90), rel=1e-15)
        assert (s.cost_worst, s.cost_best) == (costs.max(), costs.min())
        assert s.step_median_s == pytest.approx(np.median(pooled), rel=1e-15)
        assert s.step_p90_s == pytest.approx(np.percentile(pooled, 90), rel=1e-15)
        assert s.steps == pooled.size
    gap = stats[3]
    assert (gap.runs, gap.finished, gap.successes, gap.collisions) == (3, 2, 0, 1)
    assert gap.cost_median == 3.5 and gap.cost_worst == 4.0 and gap.cost_best == 3.0
    assert math.isnan(gap.step_median_s) and gap.steps == 0  # no step logs given
    ratios = rb.step_time_ratios(stats)
    assert ratios["forest"] == pytest.approx(stats[2].step_median_s / stats[0].step_median_s)
    assert math.isnan(ratios["gap"])


#: The targets of one environment, in the order robustness_targets gives them.
TARGETS = ("starts", "median", "p90", "goal", "speed")


def test_the_per_start_ratio_is_the_median_of_each_starts_own_ratio():
    rows = []
    for i, (ours, ipopt) in enumerate([(1.0, 10.0), (2.0, 10.0), (1.0, 30.0), (4.0, 4.0)]):
        rows.append(dataclasses.replace(synthetic("zigzag", "multistart", i, 5.0), step_time_median_s=ours))
        rows.append(dataclasses.replace(synthetic("zigzag", "ipopt", i, 5.0), step_time_median_s=ipopt))
    rows.append(dataclasses.replace(synthetic("zigzag", "multistart", 4, 5.0), step_time_median_s=1.0))  # unpaired
    rows.append(synthetic("zigzag", "ipopt", 5, 5.0, ok=False))
    assert rb.paired_step_time_ratios(rows) == {"zigzag": float(np.median([10.0, 5.0, 30.0, 1.0]))}


def targets_of(rows, times):
    """The targets of the one environment of the rows, by a short name."""
    targets = rb.robustness_targets(rows, rb.robustness_statistics(rows, times))
    assert len(targets) == len(TARGETS)
    return dict(zip(TARGETS, targets))


def test_targets_are_met_when_every_figure_is_within_its_limit(rng):
    rows, times = synthetic_experiment(rng)
    t = targets_of(rows, times)
    assert all(x.met for x in t.values()), t
    assert all(x.status == "met" for x in t.values())


def test_each_target_fails_on_its_own(rng):
    n = 8
    base = dict(ours=np.full(n, 10.0), ipopt=np.full(n, 11.0), warm=np.full(n, 10.0))
    # median cost above IPOPT's
    rows, times = synthetic_experiment(rng, **{**base, "ipopt": np.full(n, 9.0)})
    t = targets_of(rows, times)
    assert t["median"].met is False and t["median"].status == "**not met**"
    assert "10.00 vs 9.00 (8 starts)" in t["median"].measured
    assert t["p90"].met and t["goal"].met and t["speed"].met
    # p90 above twice the lowest cost from any start (here a warm-start run)
    rows, times = synthetic_experiment(rng, **{**base, "warm": np.r_[4.9, np.full(n - 1, 10.0)]})
    t = targets_of(rows, times)
    assert t["p90"].met is False and "2 x 4.90 = 9.80" in t["p90"].measured
    rows, times = synthetic_experiment(rng, **{**base, "warm": np.r_[5.0, np.full(n - 1, 10.0)]})
    assert targets_of(rows, times)["p90"].met  # exactly twice is within the limit
    # one run short of the goal, one colliding, one failed
    for bad in (dict(success=False), dict(collision=True, success=False), dict(ok=False)):
        rows, times = synthetic_experiment(rng, **base)
        k = next(i for i, r in enumerate(rows) if rb.config_of(r) == "multistart")
        rows[k] = synthetic("forest", "multistart", 0, 10.0, **bad)
        t = targets_of(rows, times)
        assert t["goal"].met is False, bad
    # too slow against IPOPT, and too few starts
    rows, times = synthetic_experiment(rng, **base, t_ours=0.004, t_ipopt=0.03)
    t = targets_of(rows, times)
    assert t["speed"].met is False and t["starts"].met
    rows, times = synthetic_experiment(rng, n=3, ours=np.full(3, 10.0), ipopt=np.full(3, 11.0),
                                       warm=np.full(3, 10.0))
    assert targets_of(rows, times)["starts"].met is False


def test_targets_without_ipopt_are_not_measured(rng):
    rows, times = synthetic_experiment(rng)
    rows = [r for r in rows if rb.config_of(r) != "ipopt"]
    t = targets_of(rows, times)
    assert t["median"].met is None and t["speed"].met is None
    assert t["median"].status == "not measured"
    assert t["p90"].met and t["goal"].met


def test_the_median_against_ipopt_is_over_the_starts_where_both_finished(rng):
    n = 8
    rows, times = synthetic_experiment(rng, ours=np.r_[100.0, np.full(n - 1, 5.0)], ipopt=np.full(n, 6.0),
                                       warm=np.full(n, 5.0))
    k = next(i for i, r in enumerate(rows) if rb.config_of(r) == "ipopt")
    rows[k] = synthetic("forest", "ipopt", 0, 0.0, ok=False)  # IPOPT failed from start 0
    t = targets_of(rows, times)
    assert t["median"].met and "(7 starts)" in t["median"].measured


# --------------------------------------------------------------------------- files
def test_report_json_and_figure_from_synthetic_rows_and_step_logs(tmp_path, rng):
    pytest.importorskip("matplotlib")
    from sqpbmpc.experiments.io import atomic_write_csv
    from sqpbmpc.experiments.runner import step_log_path

    rows, times = synthetic_experiment(rng, ours=np.full(8, 30.0), ipopt=np.full(8, 20.0))
    for r in rows:  # step logs as the runner writes them: a state and a step time per step
        n = len(times[r.key])
        xs = np.linspace(0, 10, n)
        atomic_write_csv(step_log_path(tmp_path, r), ["step", "x1", "x2", "x3", "step_time_s"],
                         ([k, xs[k], np.sin(xs[k]), 0.0, times[r.key][k]] for k in range(n)))
    settings = dict(quick=False, starts=[list(s) for s in rb.robustness_starts(8)], qp_solver="daqp", casadi=True,
                    wall_time_s=1.0, ran=len(rows), skipped=0, executor="this process",
                    command="sqpbmpc experiment robustness")
    data = rb.write_robustness_report(tmp_path, rows, settings)
    text = (tmp_path / "report.md").read_text()
    assert text.startswith("# Route robustness")
    assert "| forest | median cost <= CasADi + IPOPT's (same starts) | 30.00 vs 20.00 (8 starts) | **not met** |" \
        in text
    assert "![" in text and (tmp_path / "trajectories.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "robustness.json").read_text())
    assert saved["step_time_ratio"] == data["step_time_ratio"]
    assert saved["step_time_ratio"]["forest"] == pytest.approx(
        np.median(np.concatenate([times[r.key] for r in rows if rb.config_of(r) == "ipopt"]))
        / np.median(np.concatenate([times[r.key] for r in rows if rb.config_of(r) == "multistart"])))
    assert {t["status"] for t in saved["targets"]} == {"met", "not met"}
    assert [s["config"] for s in saved["stats"]] == list(rb.CONFIGURATIONS)


# --------------------------------------------------------------------------- routes
GAP_THROUGH = np.array([[0.0, 0.0], [4.0, 0.0], [6.0, 0.0], [10.0, 2.5]])
GAP_OVER = np.array([[0.0, 0.0], [4.0, 4.5], [6.0, 4.5], [10.0, 2.5]])


def test_a_route_names_the_side_of_every_obstacle():
    from sqpbmpc.problems.navigation import ENVIRONMENTS, Environment

    gap, forest = ENVIRONMENTS["gap"], ENVIRONMENTS["forest"]
    np.testing.assert_array_equal(gap.landmarks(), [[5.0, -2.3], [5.0, 2.3]])
    assert gap.route(GAP_THROUGH) == "rl" and gap.route(GAP_OVER) == "rr"
    assert gap.route(GAP_THROUGH[::-1]) == "lr"  # driven the other way, left and right swap
    # y = 0 passes the forest's circles at y = 0.3, -1.2, 1.0, -0.2, 2.2 on the left, right, left, right, left
    assert forest.route([[0.0, 0.0], [10.0, 0.0]]) == "lrlrl"
    assert forest.route([[0.0, -3.0], [10.0, -3.0]]) == "lllll"
    assert forest.route([[0.0, 0.0], [3.0, 1.5], [10.0, 0.0]]) == "rrlrl"  # over the first circle
    # the letters are a homotopy class: a path that wiggles without crossing a landmark keeps them
    x = np.linspace(0.0, 10.0, 400)
    assert forest.route(np.c_[x, 0.15 * np.sin(7 * x)]) == "lrlrl"
    # the state's further columns are ignored; no obstacles, no letters
    assert gap.route(np.c_[GAP_OVER, np.zeros(4)]) == "rr"
    assert Environment("empty", goal=(1.0, 0.0)).route([[0.0, 0.0], [1.0, 0.0]]) == ""
    for bad in ([[0.0, 0.0]], [[0.0, 0.0], [np.nan, 1.0]], [0.0, 1.0]):
        with pytest.raises(InvalidArgumentError, match="at least two finite positions"):
            gap.route(bad)


def test_costs_split_by_route_in_the_statistics_json_and_report(tmp_path):
    from sqpbmpc.experiments.io import atomic_write_csv

    # gap, 4 starts: ours through the gap (costs 4, 5, 6) once over the wall (3.5); IPOPT over the wall (4.4)
    ours = [(GAP_THROUGH, 4.0), (GAP_THROUGH, 6.0), (GAP_OVER, 3.5), (GAP_THROUGH, 5.0)]
    rows, paths = [], {}
    for i, (path, cost) in enumerate(ours):
        for cfg, p, c in (("multistart", path, cost), ("ipopt", GAP_OVER, 4.4)):
            r = synthetic("gap", cfg, i, c)
            rows.append(r)
            paths[r.key] = p
    rows.append(synthetic("gap", "warmonly", 0, 0.0, ok=False))  # a failed run has no route
    routes, stats = rb.route_statistics(rows, paths)
    assert sorted(routes.values()) == ["rl"] * 3 + ["rr"] * 5
    assert [(s.route, s.config, s.runs, s.cost_median, s.cost_best, s.cost_worst) for s in stats] == [
        ("rl", "multistart", 3, 5.0, 4.0, 6.0), ("rr", "multistart", 1, 3.5, 3.5, 3.5),
        ("rr", "ipopt", 4, 4.4, 4.4, 4.4)]
    for r in rows:  # the same paths as step logs, as the runner writes them
        if r.key in paths:
            atomic_write_csv(step_log_path(tmp_path, r), ["step", "x1", "x2", "x3", "step_time_s"],
                             ([k, *paths[r.key][k], 0.0, 0.001] for k in range(len(paths[r.key]))))
    settings = dict(quick=False, starts=[list(s) for s in rb.robustness_starts(4)], qp_solver="daqp", casadi=True,
                    wall_time_s=1.0, ran=len(rows), skipped=0, executor="this process",
                    command="sqpbmpc experiment robustness")
    data = rb.write_robustness_report(tmp_path, rows, settings)
    assert [s["route"] for s in data["route_stats"]] == ["rl", "rr", "rr"]
    assert sorted((d["config"], d["route"], d["closed_loop_cost"]) for d in data["routes"])[:2] == [
        ("ipopt", "rr", 4.4), ("ipopt", "rr", 4.4)]
    text = (tmp_path / "report.md").read_text()
    assert "gap: wall (5, -4)-(5, -0.6), wall (5, 0.6)-(5, 4)" in text
    assert "| gap | `rl` | 3: 5.00 (4.00-6.00) | - |" in text
    assert "| gap | `rr` | 1: 3.50 (3.50-3.50) | 4: 4.40 (4.40-4.40) |" in text


def test_a_tiny_run_writes_its_files_and_resumes(tmp_path):
    """The forest, 2 starts, 0.5 s closed loops, no IPOPT: ran once, then resumed, then one start more."""
    kw = dict(starts=2, environments=["forest"], duration=0.5, casadi=False, echo=quiet)
    res = rb.run_robustness(tmp_path, **kw)
    assert (res.ran, res.skipped) == (4, 0) and all(r.ok for r in res.rows)
    for name in ("report.md", "results.csv", "robustness.json"):
        assert (tmp_path / name).is_file()
    first = {r.key: r for r in read_results(tmp_path / "results.csv")}
    assert len(first) == 4
    assert [s.config for s in res.stats] == ["multistart", "warmonly"]
    assert all(s.steps == 2 * 5 for s in res.stats)  # 5 steps of 0.1 s per run, pooled over 2 starts
    text = (tmp_path / "report.md").read_text()
    assert "left out of this run" in text and "| forest | at least 8 starts | 2 starts | **not met** |" in text
    again = rb.run_robustness(tmp_path, **kw)
    assert (again.ran, again.skipped) == (0, 4)
    assert {r.key: r.closed_loop_cost for r in again.rows} == {k: r.closed_loop_cost for k, r in first.items()}
    assert [s.step_median_s for s in again.stats] == [s.step_median_s for s in res.stats]  # from the step logs
    # A results table without its step logs (logs/ is not committed): those runs are run again, not reported empty.
    lost = step_log_path(tmp_path, res.rows[0])
    lost.unlink()
    again = rb.run_robustness(tmp_path, **kw)
    assert (again.ran, again.skipped) == (1, 3) and lost.is_file()
    assert all(s.steps == 2 * 5 for s in again.stats)  # every run's steps pooled again
    more = rb.run_robustness(tmp_path, **{**kw, "starts": 3})
    assert (more.ran, more.skipped) == (2, 4) and len(read_results(tmp_path / "results.csv")) == 6
    forced = rb.run_robustness(tmp_path, **kw, force=True)
    assert (forced.ran, forced.skipped) == (4, 0)
    pytest.importorskip("matplotlib")
    assert (tmp_path / "trajectories.png").is_file()


def test_a_run_with_changed_settings_says_so_and_uses_them(tmp_path):
    res = rb.run_robustness(tmp_path, starts=1, environments=["gap"], duration=0.3, casadi=False, echo=quiet,
                            settings={"n_rays": 8})
    assert all(r.ok and "n_rays=8" in r.overrides for r in res.rows)
    text = (tmp_path / "report.md").read_text()
    assert "every run with the navigation settings `n_rays = 8` in place of the defaults" in text
    assert "`sqpbmpc experiment robustness --env gap --starts 1 --set n_rays=8 --no-casadi`" in text
    assert json.loads((tmp_path / "robustness.json").read_text())["problem_settings"] == {"n_rays": 8}


def test_without_casadi_the_report_says_so(tmp_path, monkeypatch):
    import sqpbmpc.experiments.casadi_baseline as cb

    monkeypatch.setattr(cb, "casadi_available", lambda: False)
    messages = []
    res = rb.run_robustness(tmp_path, starts=1, environments=["gap"], duration=0.2, echo=messages.append)
    assert not res.casadi and {rb.config_of(r) for r in res.rows} == {"multistart", "warmonly"}
    assert any("casadi is not installed" in m for m in messages)
    assert "**not run: casadi is not installed**" in (tmp_path / "report.md").read_text()


# --------------------------------------------------------------------------- command line and docs
def test_command_line_passes_its_options(monkeypatch, tmp_path, capsys):
    seen = {}

    def fake(out, **kw):
        seen.update(kw, out=out)
        return rb.RobustnessResult([], [], [rb.Target("forest", "x", "1", True)], {}, 0, 0, True, Path(out))

    monkeypatch.setattr(rb, "run_robustness", fake)
    assert main(["experiment", "robustness", "--quick", "--out", str(tmp_path), "--jobs", "2", "--qp-solver",
                 "osqp", "--force"]) == 0
    assert seen["out"] == str(tmp_path) and seen["quick"] and seen["jobs"] == 2 and seen["force"]
    assert seen["qp_solver"] == "osqp"
    assert "1 of 1 targets met" in capsys.readouterr().out
    assert seen["environments"] is None and seen["starts"] is None and seen["casadi"] is None
    assert seen["settings"] == {}
    assert main(["experiment", "robustness"]) == 0 and seen["out"] == "robustness" and not seen["quick"]
    assert main(["experiment", "robustness", "--env", "gap", "zigzag", "--starts", "24", "--set", "n_rays=32",
                 "--set", "rho3=30", "--no-casadi"]) == 0
    assert seen["environments"] == ["gap", "zigzag"] and seen["starts"] == 24 and seen["casadi"] is False
    assert seen["settings"] == {"n_rays": 32, "rho3": 30.0}
    assert main(["experiment", "robustness", "--qp-solver", "no-such-backend"]) == 2
    for bad, message in ((["--set", "x0=0,0,0"], "the experiment's starts set x0"),
                         (["--set", "n_rays=abc"], "n_rays takes an integer"),
                         (["--set", "orbit_radius=2"], "unknown navigation setting")):
        assert main(["experiment", "robustness", *bad]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse's own check
        main(["experiment", "robustness", "--starts", "0"])
    assert "expected a positive integer" in capsys.readouterr().err
    # the constrained experiment refuses the options that are the robustness experiment's
    assert main(["experiment", "constrained", "--starts", "3", "--no-casadi"]) == 2
    assert "--starts, --no-casadi: for the robustness experiment only" in capsys.readouterr().err


def test_docs_page_includes_the_committed_report_and_its_figure():
    page = (ROOT / "docs" / "results_robustness.md").read_text()
    assert "{include} results/robustness/report.md" in page
    report = (ROOT / "docs" / "results" / "robustness" / "report.md").read_text()
    figures = [line.split("](")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]
    assert figures and all((ROOT / "docs" / "results" / "robustness" / f).is_file() for f in figures)
    assert (ROOT / "docs" / "results" / "robustness" / "results.csv").is_file()
    assert "results_robustness" in (ROOT / "docs" / "results.rst").read_text()

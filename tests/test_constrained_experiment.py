"""The cases of ``sqpbmpc experiment constrained``: IPOPT beside the SQP on the constrained variants."""

from __future__ import annotations

from sqpbmpc.experiments.constrained import constrained_cases
from sqpbmpc.experiments.variants import variants


def test_ipopt_runs_the_nonlinear_variants_quick_and_every_variant_in_full():
    quick = constrained_cases(quick=True, casadi=True)
    sqp = [c for c in quick if c.method == "sqp" and not c.overrides]
    ipopt = [c for c in quick if c.method == "casadi-ipopt"]
    assert len(sqp) == len(variants("orbit")) + 3 * len(variants("navigation"))
    assert sorted({c.variant for c in ipopt}) == ["clearance + cost", "clearance only", "goal region"]
    assert len(ipopt) == 1 + 3 * 2 and all(not c.sensor_filter or c.problem == "orbit" for c in ipopt)
    assert {c.case_id for c in ipopt} <= {c.case_id for c in sqp}  # the same closed loops, side by side
    full = constrained_cases(quick=False, casadi=True)
    assert sum(c.method == "casadi-ipopt" for c in full) == sum(c.method == "sqp" and not c.overrides for c in full)
    assert all(c.method == "sqp" for c in constrained_cases(quick=True, casadi=False))


def test_step_vs_baseline_divides_by_the_baseline_of_the_same_closed_loop():
    import dataclasses
    import math

    from sqpbmpc.experiments.cases import Case
    from sqpbmpc.experiments.constrained import step_vs_baseline
    from sqpbmpc.experiments.runner import failure_row

    def row(env, variant, step, ok=True, method="sqp"):
        r = failure_row(Case("navigation", env, 2, variant=variant, method=method), "boom", 1.0)
        return dataclasses.replace(r, status="ok", failure_reason="", step_time_median_s=step) if ok else r

    rows = [row("forest", "baseline", 0.004), row("forest", "clearance only", 0.010),
            row("gap", "baseline", 0.002), row("gap", "clearance only", 0.005),
            row("gap", "clearance only", 0.008, method="casadi-ipopt"),  # no IPOPT baseline in the quick run
            row("zigzag", "baseline", 0.004, ok=False), row("zigzag", "clearance only", 0.006)]
    got = step_vs_baseline(rows)
    assert got[rows[0].key] == 1.0 and got[rows[1].key] == 2.5 and got[rows[3].key] == 2.5
    assert math.isnan(got[rows[4].key]) and math.isnan(got[rows[6].key]) and math.isnan(got[rows[5].key])


def test_the_navigation_variants_with_nonlinear_constraints_run_from_every_start():
    from sqpbmpc.experiments.constrained import STARTS
    from sqpbmpc.experiments.robustness import robustness_starts

    for quick in (True, False):
        extra = [c for c in constrained_cases(quick=quick, casadi=True) if c.overrides]
        hard = sorted(v.name for v in variants("navigation") if v.nonlinear)
        assert len(extra) == 3 * len(hard) * (STARTS - 1)
        assert all(c.method == "sqp" and c.problem == "navigation" and c.switches == 2 and not c.sensor_filter
                   for c in extra)
        for env in ("forest", "gap", "zigzag"):
            for v in hard:
                x0s = [dict(c.overrides)["x0"] for c in extra if c.env == env and c.variant == v]
                assert x0s == list(robustness_starts(STARTS)[1:])  # the nominal start is the nominal case
    assert len(constrained_cases(quick=True, starts=3)) == len(constrained_cases(quick=True, starts=1)) + 3 * 2 * 2


def test_margin_steps_splits_the_steps_by_the_distance_to_the_sensed_surface():
    from types import SimpleNamespace

    import numpy as np

    from sqpbmpc import SQPStatus
    from sqpbmpc.experiments.constrained import margin_steps

    wall = np.array([[1.0, -0.2], [1.0, 0.3]])  # a wall at x = 1, seen only from x > 0.5

    def sense(x):
        return wall if x[0] > 0.5 else np.zeros((0, 2))

    S = SQPStatus
    steps = [((0.0, 0.0), S.MAX_ITER, 0.0),  # the wall not seen: outside
             ((0.7, 0.0), S.CONVERGED, 0.0),  # 0.30 m, the scan before empty: newly seen
             ((0.75, 0.1), S.LOCALLY_INFEASIBLE, 0.0),  # 0.25 m, seen before, right after a step inside
             ((0.2, 0.0), S.SMALL_DECREASE, 0.0),  # outside
             ((0.6, 0.0), S.CONVERGED, 0.0),  # 0.40 m, newly seen again
             ((0.52, 0.0), S.CONVERGED, 0.0),  # 0.48 m: outside, its plan met the clearance at its nodes
             ((0.58, 0.0), S.CONVERGED, 0.0),  # 0.42 m of a surface seen before: between the last plan's nodes
             ((0.53, 0.0), S.MAX_ITER, 0.02),  # 0.47 m: outside, its applied plan violated (flagged)
             ((0.57, 0.0), S.CONVERGED, 0.0)]  # 0.43 m after a flagged plan: none of the three kinds
    rows = [dict(t=0.1 * k, x=np.array([*x, 0.0]), status=st, constraint_violation=cv)
            for k, (x, st, cv) in enumerate(steps)]
    log = SimpleNamespace(rows=rows, column=lambda k: np.array([r[k] for r in rows]))
    got = margin_steps(SimpleNamespace(scenario=SimpleNamespace(sense=sense), log=log))
    assert {k: got[k] for k in ("inside", "newly_seen", "after_inside", "between_nodes", "outside",
                                "converged_outside")} == dict(inside=5, newly_seen=2, after_inside=1, between_nodes=1,
                                                              outside=4, converged_outside=2)
    assert got["closest_t"] == 0.2 and np.isclose(got["closest_m"], 0.25)
    assert np.isclose(got["closest_previous_m"], 0.25)


def test_the_section_on_starts_pools_the_steps():
    import dataclasses

    from sqpbmpc.experiments.cases import Case
    from sqpbmpc.experiments.constrained import _starts_section
    from sqpbmpc.experiments.report import Report
    from sqpbmpc.experiments.runner import failure_row

    def row(x0, steps, conv, sensed):
        case = Case("navigation", "gap", 2, overrides={"x0": x0} if x0 else (), variant="clearance only",
                    sensor_filter=False)
        r = failure_row(case, "", 1.0)
        return dataclasses.replace(r, status="ok", steps=steps, converged_fraction=conv, min_sensed_distance_m=sensed,
                                   closed_loop_cost=2.0, step_time_median_s=0.01)

    rows = [row(None, 100, 0.99, 0.45), row((0.1, 0.0, 0.0), 100, 0.97, 0.38)]
    margins = {rows[0].case_id: dict(inside=0, newly_seen=0, after_inside=0, between_nodes=0, outside=100,
                                     converged_outside=99, closest_t=1.0, closest_m=0.45, closest_previous_m=0.5),
               rows[1].case_id: dict(inside=2, newly_seen=1, after_inside=0, between_nodes=1, outside=98,
                                     converged_outside=97, closest_t=3.2, closest_m=0.38, closest_previous_m=0.47)}
    R = Report()
    _starts_section(R, rows, margins)
    text = R.text
    assert "| gap | clearance only | 2 | 200 | 98.0% | 2 (1 / 0 / 1) | 99.0% | 0.380 | 1 |" in text
    assert "below 99 %: gap clearance only 98.0%." in text
    assert ("gap clearance only from x0=(0.1, 0.0, 0.0): 0.3800 m at t = 3.2 s, a surface the scan before put "
            "outside the margin, 0.4700 m away.") in text
    R = Report()
    _starts_section(R, rows[:1], margins)  # one start: nothing to pool
    assert "Over several starts" not in R.text


def test_paired_step_ratios_alternate_the_runs_and_take_the_median_ratio():
    from sqpbmpc.experiments.cases import Case
    from sqpbmpc.experiments.constrained import paired_step_ratios

    base, hard = Case("orbit", variant="baseline"), Case("orbit", variant="goal region")
    order, drift = [], iter([1.0, 2.0, 1.5, 3.6, 2.0, 4.0])  # the machine slows down as the runs go on

    def run(case):
        order.append(case.variant)
        return next(drift)

    got = paired_step_ratios([(hard, base)], repeats=3, run=run)
    assert order == ["baseline", "goal region"] * 3
    assert got == {hard.case_id: dict(ratio=2.0, ratios=[2.0, 2.4, 2.0])}

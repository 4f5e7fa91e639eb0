"""The cases of ``sqpbmpc experiment constrained``: IPOPT beside the SQP on the constrained variants."""

from __future__ import annotations

from sqpbmpc.experiments.constrained import constrained_cases
from sqpbmpc.experiments.variants import variants


def test_ipopt_runs_the_nonlinear_variants_quick_and_every_variant_in_full():
    quick = constrained_cases(quick=True, casadi=True)
    sqp = [c for c in quick if c.method == "sqp"]
    ipopt = [c for c in quick if c.method == "casadi-ipopt"]
    assert len(sqp) == len(variants("orbit")) + 3 * len(variants("navigation"))
    assert sorted({c.variant for c in ipopt}) == ["clearance + cost", "clearance only", "goal region"]
    assert len(ipopt) == 1 + 3 * 2 and all(not c.sensor_filter or c.problem == "orbit" for c in ipopt)
    assert {c.case_id for c in ipopt} <= {c.case_id for c in sqp}  # the same closed loops, side by side
    full = constrained_cases(quick=False, casadi=True)
    assert sum(c.method == "casadi-ipopt" for c in full) == sum(c.method == "sqp" for c in full)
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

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

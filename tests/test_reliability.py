"""Reliability: faults injected into the control loop, bad inputs, the sensor filter, atomic writes.

The fault campaign itself is :mod:`tests.fault_campaign`; every entry is one
test here, and :func:`test_reliability_table_is_current` checks that the table
of ``docs/reliability.rst`` holds exactly what the campaign measures.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from sqpbmpc.problems import navigation_problem
from sqpbmpc.problems.navigation import clean_scan

import sqpbmpc
from sqpbmpc import InvalidArgumentError, MPCController, SimulationError
from sqpbmpc.mpc import STEP_FAULTS, STEP_STATUS

from . import fault_campaign as fc

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("entry", list(fc.CAMPAIGN))
def test_fault_is_survived(entry):
    rec = fc.run(entry)
    assert rec.tries > 0
    assert rec.crashes == 0, rec.errors
    assert rec.bad_plans == 0, rec.errors
    assert rec.reported == rec.tries, rec.errors
    assert rec.recovered in (None, rec.tries), rec.errors
    assert rec.outcome == "survived"


def test_reliability_table_is_current():
    """The committed table is what the campaign measures now; regenerate with ``python -m tests.fault_campaign``."""
    rows = fc.records()
    committed = json.loads(fc.JSON_PATH.read_text(encoding="utf-8"))
    assert [r["id"] for r in committed] == list(fc.CAMPAIGN), "entries changed: python -m tests.fault_campaign"
    for now, then in zip(rows, committed):
        assert now == then, f"{now['id']} is stale in {fc.JSON_PATH.name}: python -m tests.fault_campaign"
    assert fc.TABLE_PATH.read_text(encoding="utf-8") == fc.render_table(committed), \
        f"{fc.TABLE_PATH.name} is not the rendering of {fc.JSON_PATH.name}: python -m tests.fault_campaign"
    assert all(r["outcome"] == "survived" for r in committed)


def test_reliability_page_includes_the_table():
    page = (ROOT / "docs" / "reliability.rst").read_text(encoding="utf-8")
    assert ".. include:: _generated/reliability_table.inc" in page
    assert re.search(r"^\s+reliability$", (ROOT / "docs" / "index.rst").read_text(encoding="utf-8"), re.M)
    for key in list(STEP_STATUS) + list(STEP_FAULTS):  # every status and fault is explained there
        assert f"``{key}``" in page, key


def test_a_failing_entry_is_not_survived():
    """The outcome is not a tautology: any missing report, crash, bad plan or recovery fails it."""
    good = dict(id="x", category="c", fault="f", handled_as="h", tries=3, reported=3, recovered=3)
    assert fc.Record(**good).outcome == "survived"
    for change in (dict(crashes=1), dict(bad_plans=1), dict(reported=2), dict(recovered=2), dict(tries=0, reported=0,
                                                                                                   recovered=0)):
        assert fc.Record(**{**good, **change}).outcome == "FAILED", change


# ---------------------------------------------------------------------------- sensor filter
def test_clean_scan_policy():
    pts = np.array([[1.0, 2.0], [np.nan, 0.0], [3.0, 4.0], [1.0, 2.0], [np.inf, 1.0], [0.0, -np.inf]])
    out, note = clean_scan(pts)
    np.testing.assert_array_equal(out, [[1.0, 2.0], [3.0, 4.0]])
    assert note == "dropped 3 non-finite and 1 duplicated of 6 scan points"
    assert out.flags.c_contiguous and out.dtype == np.float64
    # Of equal points the first stays, in scan order (0.0 and -0.0 are one value).
    pts = np.array([[2.0, 1.0], [0.0, 1.0], [2.0, 1.0], [-0.0, 1.0], [1.0, 1.0], [0.0, 1.0], [1.0, 0.0]])
    out, note = clean_scan(pts)
    np.testing.assert_array_equal(out, [[2.0, 1.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    assert not np.signbit(out[1, 0]) and note == "dropped 3 duplicated of 7 scan points"
    # A clean scan comes back unchanged, same order: the same costs.
    sc = navigation_problem("forest", 1)
    scan = sc.sense(np.array([2.0, 0.0, 0.3]))
    assert scan.shape[0] > 3
    out, note = clean_scan(scan)
    assert note == "" and np.array_equal(out, scan)
    for empty in (None, [], np.zeros((0, 2))):
        out, note = clean_scan(empty)
        assert out.shape == (0, 2) and note == ""
    for bad in (np.zeros((2, 3)), "scan", [[1.0, 2.0], [3.0]], np.zeros(4), [[1.0, "a"]]):
        with pytest.raises(InvalidArgumentError, match="scan"):
            clean_scan(bad)


@pytest.mark.parametrize("compiled", [True, False])
def test_nan_in_the_scan_is_never_a_nan_cost(compiled):
    sc = navigation_problem("forest", 1, compiled=compiled)
    P = sc.problem
    scan = sc.sense(sc.x0)
    bad = np.vstack((scan, [[np.nan, 0.5]]))
    theta, tau = sc.theta0, sc.initial_tau()
    with pytest.raises(SimulationError):
        P.cost(sc.x0, 0.0, theta, tau, bad)
    with pytest.raises(SimulationError):
        P.gradient(sc.x0, 0.0, theta, tau, np.vstack((scan, [[np.inf, 0.5]])))
    # Filtered, the cost is finite and equal to the cost of the clean scan.
    assert P.cost(sc.x0, 0.0, theta, tau, clean_scan(bad)[0]) == P.cost(sc.x0, 0.0, theta, tau, scan)


def test_closed_loop_with_faulty_sensor_has_finite_cost_and_counts_faults():
    sc = navigation_problem("forest", 2)
    rng = np.random.default_rng(3)

    def noisy(x):
        pts = sc.sense(x)
        if rng.random() < 0.5:
            pts = np.vstack((pts, [[np.nan, 1.0]]))
        return pts

    for env_filter in (sc.env_filter, None):
        ctl = MPCController(sc.problem, sc.dt, theta0=sc.theta0, env_filter=env_filter)
        log = sqpbmpc.simulate_closed_loop(ctl, sc.x0, 0.0, 1.5, noisy, sc.clearance, sc.robot_radius)
        assert np.isfinite(log.closed_loop_cost) and log.max_constraint_violation == 0.0
        faulty = sum(1 for r in log.rows if r["faults"])
        assert faulty > 0 and sum(log.status_counts.values()) == len(log.rows)
        if env_filter is None:  # every NaN scan holds the plan; the others plan
            assert log.status_counts.get("held", 0) == log.fault_counts["simulation"] == faulty
        else:
            assert "held" not in log.status_counts and log.fault_counts["sensor"] == faulty


def test_the_true_plant_blowing_up_is_a_simulation_error():
    b = sqpbmpc.Behavior(lambda x, th: th[0] * x ** 2, 1)
    P = sqpbmpc.SwitchedProblem([b], lambda x, th, e: 0.0, lambda x, e: 0.0, 0.5, params_lower=[1e3],
                                params_upper=[2e3])
    ctl = MPCController(P, 0.25)
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.raises(SimulationError, match="true plant"):
            sqpbmpc.simulate_closed_loop(ctl, [10.0], 0.0, 2.0)


# ---------------------------------------------------------------------------- outputs
_WRITE = re.compile(r"""open\([^)]*['"][wax]b?\+?['"]|\.write_text\(|\.write_bytes\(|\bjson\.dump\(|\.savefig\(|"""
                    r"""\bnp\.save|\.to_csv\(|\bcsv\.writer\(open""")


def test_every_writer_goes_through_the_atomic_helpers():
    """No library module writes a file except through the atomic helpers (sqpbmpc._atomic, experiments.io)."""
    offenders = []
    helpers = {ROOT / "sqpbmpc" / "_atomic.py", ROOT / "sqpbmpc" / "experiments" / "io.py"}
    for path in sorted((ROOT / "sqpbmpc").rglob("*.py")) + sorted((ROOT / "problems").rglob("*.py")):
        if path in helpers:
            continue
        for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _WRITE.search(line.split("#")[0]):
                offenders.append(f"{path.relative_to(ROOT)}:{no}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_atomic_write_syncs_the_file_and_then_its_folder(tmp_path, monkeypatch):
    """Durable on POSIX: the data is synced before the rename, the folder after it."""
    import os

    from sqpbmpc.experiments import io as sio

    synced = []
    real_fsync = os.fsync

    def spy(fd):
        synced.append(os.path.isdir(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else None)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", spy)
    target = tmp_path / "out" / "report.md"
    sio.atomic_write_text(target, "hello\n")
    assert target.read_text() == "hello\n"
    if os.name == "posix" and os.path.exists("/proc/self/fd"):
        assert synced == [False, True]  # the temporary file, then the folder
    assert not [p for p in target.parent.iterdir() if p.name.endswith(".tmp")]

"""Packaging and layering: what is installed, and which library module may import which."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_reference_problems_import_as_sqpbmpc_problems_from_outside_the_checkout(tmp_path):
    proc = _run("from sqpbmpc.problems import orbit_problem, navigation_problem; "
                "print(orbit_problem(1).problem.n_switches)", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "1"


def test_no_top_level_problems_package_is_installed(tmp_path):
    proc = _run("import problems", tmp_path)
    assert proc.returncode != 0
    assert "No module named 'problems'" in proc.stderr

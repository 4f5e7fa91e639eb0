"""The linters are part of the test command: ruff (with the numpy docstring rules) and mypy.

Both run as subprocesses from the repository root with the configuration of
``pyproject.toml``: ``[tool.ruff]``, and ``[tool.mypy]``, whose ``files`` are
the public packages ``sqpbmpc`` and ``problems`` (as the shipped ``py.typed``
promises). A failure prints the tool's report. Both tools come with the
``lint`` extra, which the ``test`` extra includes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_is_clean():
    proc = _run("ruff", "check", ".", "--output-format", "concise")
    assert proc.returncode == 0, f"ruff check . failed:\n{proc.stdout}{proc.stderr}"


def test_mypy_is_clean():
    proc = _run("mypy")
    assert proc.returncode == 0, f"mypy failed:\n{proc.stdout}{proc.stderr}"

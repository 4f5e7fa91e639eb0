r"""The one report writer of every experiment: markdown built from results, with one number formatter.

:func:`fmt` formats every number of every report (``sqpbmpc reproduce``,
``compare``, ``experiment constrained``, ``bench``): missing and non-finite
values as ``-``, booleans as ``yes``/``no``, seconds as milliseconds with
``spec="ms"``. :class:`Report` collects a report's markdown (headings,
paragraphs, tables, figures) and writes it atomically; :meth:`Report.machine`
adds the machine and the versions of every package, as qpbenchmark's reports
do. Times summarized over cases use the shifted geometric mean
:math:`\left(\prod_k (t_k + s)\right)^{1/n} - s` (:func:`shifted_geometric_mean`).
"""

from __future__ import annotations

import importlib.metadata
import math
import os
import platform
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .. import __version__
from .io import atomic_write_text

__all__ = ["fmt", "Report", "shifted_geometric_mean", "geometric_mean", "machine_line", "package_versions",
           "TIME_SHIFT"]

#: Shift of the shifted geometric mean of times (s), as in qpbenchmark.
TIME_SHIFT = 0.010
#: Packages whose versions a report lists.
_PACKAGES = ("numpy", "scipy", "numba", "qpsolvers", "matplotlib", "casadi", "dask", "distributed")
#: Distribution names of qpsolvers backends whose package is named otherwise.
_BACKEND_DISTRIBUTIONS = {"highs": "highspy", "proxqp": "proxsuite", "gurobi": "gurobipy", "mosek": "Mosek",
                          "qpoases": "qpoases", "kvxopt": "kvxopt", "hpipm": "hpipm"}


def fmt(value: Any, spec: str | None = None, *, scale: float = 1.0) -> str:
    """Format one value of a report.

    Parameters
    ----------
    value : number, bool, str or None
        The value. ``None`` and non-finite numbers give ``"-"``, booleans
        ``"yes"``/``"no"``, strings themselves.
    spec : str, optional
        A format specification (``".3f"``, ``".1e"``, ``".0%"``, ``"+.1e"``)
        applied to ``scale * value``, or ``"ms"``: seconds as milliseconds, with
        two decimals below 100 ms and none above. Without it, integers are
        written as they are and other numbers with ``".3f"``.
    scale : float, default 1
        Factor applied before formatting (``1e3`` for milliseconds, ``1e6`` for microseconds).

    Examples
    --------
    >>> fmt(0.0123, "ms"), fmt(1.5, "ms"), fmt(float("nan")), fmt(True), fmt(7), fmt(2.0, ".1f", scale=1e3)
    ('12.30', '1500', '-', 'yes', '7', '2000.0')
    """
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)) and spec is None:
        return str(int(value))
    v = float(value)
    if not math.isfinite(v):
        return "-"
    if spec == "ms":
        return format(1e3 * v, ".2f" if v < 0.1 else ".0f")
    return format(scale * v, ".3f" if spec is None else spec)


def shifted_geometric_mean(values: Iterable[float], shift: float = TIME_SHIFT) -> float:
    r"""Shifted geometric mean :math:`\exp(\mathrm{mean}\,\log(v_k + s)) - s` (``nan`` for no values)."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def geometric_mean(values: Iterable[float]) -> float:
    """Geometric mean of the finite positive values (``nan`` for none)."""
    v = np.asarray([x for x in values if math.isfinite(x) and x > 0], dtype=float)
    return float(np.exp(np.mean(np.log(v)))) if v.size else math.nan


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def package_versions(backends: Sequence[str] = ()) -> list[tuple[str, str]]:
    """``(package, version)`` of sqpbmpc, Python, the numerical packages and the named QP backends."""
    from ..qp import available_qp_solvers

    out = [("sqpbmpc", __version__), ("python", platform.python_version())]
    out += [(p, _version(p)) for p in _PACKAGES]
    for b in backends:
        dist = _BACKEND_DISTRIBUTIONS.get(b, b)
        v = _version(dist)
        if v != "not installed" or b in available_qp_solvers():
            out.append((f"{dist} (backend {b})", v))
    return out


def machine_line() -> str:
    """``sqpbmpc X, Python Y, platform``: the first line of a report's provenance."""
    return f"sqpbmpc {__version__}, Python {sys.version.split()[0]}, {platform.platform()}"


class Report:
    """A markdown report under construction.

    Parameters
    ----------
    title : str, optional
        The level-1 heading.

    Attributes
    ----------
    lines : list of str
        The markdown so far.
    """

    def __init__(self, title: str | None = None):
        self.lines: list[str] = []
        if title is not None:
            self.heading(title, level=1)

    def add(self, line: str = "") -> None:
        """One line as it is."""
        self.lines.append(line)

    def heading(self, text: str, level: int = 2) -> None:
        """A heading and the blank line after it."""
        self.lines += [f"{'#' * level} {text}", ""]

    def paragraph(self, text: str) -> None:
        """A paragraph and the blank line after it."""
        self.lines += [text, ""]

    def bullets(self, items: Iterable[str]) -> None:
        """A bulleted list and the blank line after it."""
        self.lines += [f"- {item}" for item in items] + [""]

    def table(self, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
        """A table (cells through :func:`fmt` unless they are strings already) and the blank line after it."""
        self.lines.append("| " + " | ".join(header) + " |")
        self.lines.append("|" + "|".join("---" for _ in header) + "|")
        for r in rows:
            self.lines.append("| " + " | ".join(fmt(c).replace("|", "/") for c in r) + " |")
        self.lines.append("")

    def figure(self, path: str, caption: str | None = None) -> None:
        """An image (relative path) with an optional caption line."""
        self.lines += [f"![{caption or path}]({path})", ""]
        if caption:
            self.lines += [f"*{caption}.*", ""]

    def machine(self, backends: Sequence[str] = ()) -> None:
        """The section "Machine and versions": platform, processor, CPU count, Python, package versions."""
        self.heading("Machine and versions")
        self.bullets([f"platform: {platform.platform()}", f"processor: {platform.processor() or platform.machine()}",
                      f"CPU count: {os.cpu_count()}",
                      f"Python: {sys.version.split()[0]} ({platform.python_implementation()})"])
        self.table(["package", "version"], package_versions(backends))

    @property
    def text(self) -> str:
        """The markdown, ending with one newline."""
        return "\n".join(self.lines).rstrip("\n") + "\n"

    def write(self, path) -> Path:
        """Write the markdown atomically to ``path``."""
        path = Path(path)
        atomic_write_text(path, self.text)
        return path

r"""Solver comparison: QP backends and outer methods on the same closed loops, side by side.

In the spirit of qpbenchmark: a suite of cases (:class:`CompareCase`, a
closed loop of a reference problem), a set of compared configurations (an
outer method of :mod:`sqpbmpc.experiments.methods` and, for the SQP, a QP
backend at one of the tolerance profiles :data:`QP_PROFILES`), and one row of
measurements per case and configuration (:class:`ComparisonRow`) in a tidy
table, ``results.csv``, with fixed, typed columns.

Every configuration runs the full closed loop of its case, so every QP and
every outer solve of a real run is measured; every method starts each step
from the same warm start (:meth:`~sqpbmpc.MPCController.shifted_plan`) and
uses the same :class:`~sqpbmpc.SQPOptions` (tolerance, budgets). The SQP runs
each backend without fallbacks (``qp_fallbacks=()``), so that a backend's
failures show as its own.

Runs resume: a row already in ``results.csv`` is not run again, and the file
is rewritten atomically after every finished run, so an interrupted
comparison loses nothing it wrote. Exceptions are caught only at the boundary
of one run (:func:`run_task`) and become a row with ``status = "failed"`` and
the reason. Runs go through an executor: in this process (``jobs = 1``),
local processes (``jobs > 1``), or a Dask cluster (``dask_scheduler``).

Times are summarized over cases by the shifted geometric mean
:math:`\left(\prod_k (t_k + s)\right)^{1/n} - s` with the shift
:math:`s` = 10 ms (:data:`TIME_SHIFT`), as qpbenchmark does, and normalized
to the best configuration.
"""

from __future__ import annotations

import csv
import importlib.metadata
import io
import math
import os
import platform
import re
import sys
import time
from collections import Counter
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .. import __version__
from ..exceptions import InvalidArgumentError, SQPBMPCError
from ..qp import available_qp_solvers, tolerance_options
from ..options import SQPOptions
from .io import atomic_savefig, atomic_write_csv, atomic_write_text
from .methods import METHODS, QP_METHODS, make_controller
from .runner import DEFAULT_MPC_OPTIONS, ENV_NAMES, PROBLEMS, CaseSpec, run_case

__all__ = ["CompareCase", "CompareTask", "ComparisonRow", "ComparisonResult", "TaskOutcome", "ResultsSchemaError",
           "RESULT_COLUMNS", "QP_PROFILES", "TIME_SHIFT", "EQUAL_COST_RTOL", "QUICK_DURATION", "comparison_cases",
           "comparison_tasks", "available_methods", "run_task", "read_results", "write_results", "log_path",
           "shifted_geometric_mean", "compare", "write_report"]

#: QP tolerance profiles: the backends' own defaults, and one common tolerance mapped to
#: each backend's option names by :func:`~sqpbmpc.tolerance_options`.
QP_PROFILES: dict[str, float | None] = {"default": None, "1e-10": 1e-10}
#: Shift of the shifted geometric mean of times (s), as in qpbenchmark.
TIME_SHIFT = 0.010
#: A configuration is at "equal cost" when the geometric mean over a problem's cases of its
#: closed-loop cost relative to the best run is within this of the lowest such mean.
EQUAL_COST_RTOL = 0.01
#: Closed-loop length of the quick comparison (s).
QUICK_DURATION = 5.0
#: Placeholder of the backend and profile columns for methods without QP subproblems.
NO_QP = "-"


class ResultsSchemaError(SQPBMPCError, ValueError):
    """A ``results.csv`` whose columns or values do not match :class:`ComparisonRow`."""


# ----------------------------------------------------------------------------- cases and tasks
@dataclass(frozen=True)
class CompareCase:
    """One closed loop of the suite.

    Attributes
    ----------
    problem : str
        ``"orbit"`` or ``"navigation"``.
    env : str or None
        Navigation environment.
    switches : int
        ``N``.
    duration : float or None
        Closed-loop length (s); ``None``: the scenario's own (navigation stops at the goal).
    """

    problem: str
    env: str | None = None
    switches: int = 2
    duration: float | None = None

    def __post_init__(self):
        # CaseSpec validates the problem, environment, N and duration.
        spec = CaseSpec(self.problem, self.env, self.switches, duration=self.duration)
        object.__setattr__(self, "env", spec.env)
        object.__setattr__(self, "duration", spec.duration)

    @property
    def id(self) -> str:
        """A file-system friendly name: ``orbit_N2``, ``navigation_gap_N1_d3``."""
        parts = [self.problem] + ([self.env] if self.env else []) + [f"N{self.switches}"]
        if self.duration is not None:
            parts.append(f"d{self.duration:g}")
        return "_".join(parts)

    @property
    def label(self) -> str:
        """The problem as reported: ``orbit`` or ``navigation``."""
        return self.problem


@dataclass(frozen=True)
class CompareTask:
    """One configuration on one case: a row of ``results.csv``.

    Attributes
    ----------
    case : CompareCase
        The closed loop.
    method : str
        One of :data:`~sqpbmpc.experiments.methods.METHODS`.
    qp_solver : str, callable or None
        QP backend (methods with QP subproblems only).
    qp_profile : str
        A key of :data:`QP_PROFILES` (``"-"`` for methods without QPs).
    options : SQPOptions
        Tolerance and budgets of every step (the QP settings are set from the profile).
    """

    case: CompareCase
    method: str
    qp_solver: Any = None
    qp_profile: str = NO_QP
    options: SQPOptions = DEFAULT_MPC_OPTIONS

    @property
    def backend(self) -> str:
        """The backend's name (a callable's ``__name__``), ``"-"`` without QPs."""
        return _backend_name(self.qp_solver)

    @property
    def key(self) -> tuple[str, str, str, str]:
        """``(case_id, method, qp_solver, qp_profile)``: what identifies a row."""
        return (self.case.id, self.method, self.backend, self.qp_profile)

    @property
    def config(self) -> str:
        """``method`` or ``method/backend/profile``."""
        return _config(self.method, self.backend, self.qp_profile)

    def step_options(self) -> SQPOptions:
        """The SQP options of every step: the profile's QP tolerance, no fallbacks."""
        if self.method in QP_METHODS:
            return self.options.replace(qp_tol=QP_PROFILES[self.qp_profile], qp_fallbacks=())
        return self.options


def _backend_name(qp_solver: Any) -> str:
    if qp_solver is None:
        return NO_QP
    if isinstance(qp_solver, str):
        return qp_solver
    return getattr(qp_solver, "__name__", type(qp_solver).__name__)


def _config(method: str, backend: str, profile: str) -> str:
    return method if backend == NO_QP else f"{method}/{backend}/{profile}"


def available_methods() -> list[str]:
    """The methods whose dependencies are installed (``casadi-ipopt`` needs casadi)."""
    from .casadi_baseline import casadi_available

    return [m for m in METHODS if m != "casadi-ipopt" or casadi_available()]


def comparison_cases(quick: bool = False, problems: Sequence[str] | None = None,
                     switches: Sequence[int] | None = None, duration: float | None = None) -> list[CompareCase]:
    """The suite.

    Full: the orbit and navigation in each environment with N = 0..4, each
    closed loop at its scenario's own length. Quick: N = 1 and 2 of each,
    :data:`QUICK_DURATION` seconds long.

    Parameters
    ----------
    quick : bool
        The short suite.
    problems : sequence of str, optional
        Any of ``orbit``, ``navigation`` (every environment), ``forest``, ``gap``, ``zigzag``.
    switches : sequence of int, optional
        Overrides the values of N.
    duration : float, optional
        Overrides the closed-loop length.
    """
    names = list(problems) if problems else ["orbit", "navigation"]
    Ns = list(switches) if switches is not None else ([1, 2] if quick else [0, 1, 2, 3, 4])
    d = duration if duration is not None else (QUICK_DURATION if quick else None)
    cases: list[CompareCase] = []
    for name in names:
        if name == "orbit":
            cases += [CompareCase("orbit", None, n, d) for n in Ns]
        elif name == "navigation":
            cases += [CompareCase("navigation", env, n, d) for env in ENV_NAMES for n in Ns]
        elif name in ENV_NAMES:
            cases += [CompareCase("navigation", name, n, d) for n in Ns]
        else:
            raise InvalidArgumentError(f"unknown problem {name!r}; choose from orbit, navigation, "
                                       f"{', '.join(ENV_NAMES)}")
    seen: dict[str, CompareCase] = {}
    for c in cases:
        seen.setdefault(c.id, c)
    return list(seen.values())


def comparison_tasks(cases: Sequence[CompareCase], qp_solvers: Sequence[Any] | None = None,
                     methods: Sequence[str] | None = None, qp_profiles: Sequence[str] | None = None,
                     options: SQPOptions = DEFAULT_MPC_OPTIONS) -> list[CompareTask]:
    """Every configuration on every case.

    Parameters
    ----------
    cases : sequence of CompareCase
        The suite.
    qp_solvers : sequence of str or callable, optional
        QP backends of the SQP; default every backend qpsolvers finds installed.
        Names that are not installed are kept: their runs are recorded as failures.
    methods : sequence of str, optional
        Outer methods; default :func:`available_methods`.
    qp_profiles : sequence of str, optional
        Keys of :data:`QP_PROFILES`; default all.
    options : SQPOptions
        Tolerance and budgets of every step.

    Raises
    ------
    InvalidArgumentError
        For an unknown method or profile, or a duplicated backend name.
    """
    methods = list(methods) if methods else available_methods()
    for m in methods:
        if m not in METHODS:
            raise InvalidArgumentError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    backends = list(qp_solvers) if qp_solvers else available_qp_solvers()
    profiles = list(qp_profiles) if qp_profiles else list(QP_PROFILES)
    for p in profiles:
        if p not in QP_PROFILES:
            raise InvalidArgumentError(f"unknown QP profile {p!r}; choose from {', '.join(QP_PROFILES)}")
    dup = [n for n, c in Counter(_backend_name(b) for b in backends).items() if c > 1]
    if dup:
        raise InvalidArgumentError(f"QP backend named twice: {', '.join(dup)}")
    tasks = []
    for case in cases:
        for m in dict.fromkeys(methods):
            if m in QP_METHODS:
                tasks += [CompareTask(case, m, b, p, options) for b in backends for p in profiles]
            else:
                tasks.append(CompareTask(case, m, None, NO_QP, options))
    return tasks


# ----------------------------------------------------------------------------- the results table
@dataclass
class ComparisonRow:
    """One row of ``results.csv``: one configuration on one case.

    Times are seconds. Rates are fractions in [0, 1] (``nan`` when there is
    nothing to count, e.g. QP rates of a method without QPs). Per-step
    statistics (median, p90, max) are over the MPC steps of the closed loop.
    """

    #: The case (:attr:`CompareCase.id`).
    case_id: str
    #: ``orbit`` or ``navigation``.
    problem: str
    #: Navigation environment ("" for the orbit).
    env: str
    #: Number of switch times N.
    switches: int
    #: Closed-loop length asked for (nan: the scenario's own).
    duration_s: float
    #: Outer method.
    method: str
    #: QP backend ("-" without QPs).
    qp_solver: str
    #: QP tolerance profile ("-" without QPs).
    qp_profile: str
    #: ``ok`` (the closed loop ran) or ``failed`` (it raised; see ``failure_reason``).
    status: str
    #: Why the run failed, or what went wrong in its steps ("" when nothing did).
    failure_reason: str
    #: MPC steps run.
    steps: int
    #: Steps whose plan did not come from the method (the previous plan was kept).
    failed_steps: int
    #: QP solves attempted.
    qp_solves: int
    #: QP solves that failed (no solution, or a point violating the constraints).
    qp_failures: int
    #: 1 - qp_failures / qp_solves.
    qp_success_rate: float
    #: Steps whose outer solve reported convergence by its own tests.
    outer_success_rate: float
    #: Steps whose applied plan has a projected-gradient norm chi <= tol (the same test for every method).
    kkt_converged_rate: float
    #: Median over steps of chi at the applied plan.
    kkt_residual_median: float
    #: Median outer iterations per step.
    iterations_median: float
    #: Outer iterations over the run.
    iterations_total: int
    #: Cost evaluations over the run.
    nfev_total: int
    #: Gradient evaluations over the run.
    njev_total: int
    #: Median over steps of the time spent in the QP backend per step.
    qp_time_median_s: float
    #: 90th percentile over steps of the QP time per step.
    qp_time_p90_s: float
    #: Median over steps of the mean time of one QP solve.
    qp_time_per_solve_median_s: float
    #: Median MPC step time (the controller's whole step).
    step_time_median_s: float
    #: 90th percentile of the MPC step time.
    step_time_p90_s: float
    #: Largest MPC step time.
    step_time_max_s: float
    #: Largest constraint violation of any point a QP backend (or the outer method) returned, before projection.
    max_qp_violation: float
    #: Largest violation of bounds or ordering by an applied plan (after projection; 0 when exact).
    max_plan_violation: float
    #: Closed-loop cost along the true trajectory.
    closed_loop_cost: float
    #: closed_loop_cost / the best finished run of the same case in this file.
    relative_cost: float
    #: The task's own success (orbit reached / goal reached without collision).
    task_success: bool
    #: Whether the robot collided.
    collision: bool
    #: Seconds to build the controller and run one warm-up step (not part of any step time).
    setup_time_s: float
    #: Wall time of the closed loop.
    wall_time_s: float
    #: Outer tolerance on chi.
    tol: float
    #: Outer iteration budget per step.
    max_iter: int
    #: Relative-decrease stopping test (0: off).
    ftol: float

    @property
    def key(self) -> tuple[str, str, str, str]:
        """``(case_id, method, qp_solver, qp_profile)``."""
        return (self.case_id, self.method, self.qp_solver, self.qp_profile)

    @property
    def config(self) -> str:
        """``method`` or ``method/backend/profile``."""
        return _config(self.method, self.qp_solver, self.qp_profile)

    @property
    def ok(self) -> bool:
        """Whether the closed loop ran."""
        return self.status == "ok"


_FIELDS = fields(ComparisonRow)
#: The columns of ``results.csv``, in order.
RESULT_COLUMNS = tuple(f.name for f in _FIELDS)
_TYPES = {f.name: f.type for f in _FIELDS}

def _format(value: Any, kind: str) -> str:
    if kind == "bool":
        return "true" if value else "false"
    if kind == "float":
        v = float(value)
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if kind == "int":
        return str(int(value))
    return str(value)


def _parse(text: str, kind: str, where: str) -> Any:
    try:
        if kind == "bool":
            if text not in ("true", "false"):
                raise ValueError(text)
            return text == "true"
        if kind == "float":
            return float(text)
        if kind == "int":
            return int(text)
    except ValueError:
        raise ResultsSchemaError(f"{where}: {text!r} is not a valid {kind}") from None
    return text


def write_results(path, rows: Iterable[ComparisonRow]) -> None:
    """Atomically write ``results.csv`` (rows sorted by case and configuration, no duplicates)."""
    by_key = {r.key: r for r in rows}
    order = {m: k for k, m in enumerate(METHODS)}
    ordered = sorted(by_key.values(), key=lambda r: (r.case_id, order.get(r.method, len(order)), r.method,
                                                     r.qp_solver, r.qp_profile))
    atomic_write_csv(path, RESULT_COLUMNS,
                     ([_format(getattr(r, c), _TYPES[c]) for c in RESULT_COLUMNS] for r in ordered))


def read_results(path) -> list[ComparisonRow]:
    """Read and validate ``results.csv``.

    Raises
    ------
    ResultsSchemaError
        If the header is not :data:`RESULT_COLUMNS`, a value does not parse as
        its column's type, or a key ``(case_id, method, qp_solver, qp_profile)`` repeats.
    """
    text = Path(path).read_text(encoding="utf-8")
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(header) != RESULT_COLUMNS:
        raise ResultsSchemaError(f"{path}: the header does not match the results schema "
                                 f"(expected {len(RESULT_COLUMNS)} columns: {', '.join(RESULT_COLUMNS)})")
    rows, seen = [], set()
    for lineno, values in enumerate(reader, start=2):
        if not values:
            continue
        if len(values) != len(RESULT_COLUMNS):
            raise ResultsSchemaError(f"{path}:{lineno}: {len(values)} values for {len(RESULT_COLUMNS)} columns")
        row = ComparisonRow(**{c: _parse(v, _TYPES[c], f"{path}:{lineno}: column {c}")
                               for c, v in zip(RESULT_COLUMNS, values)})
        if row.status not in ("ok", "failed"):
            raise ResultsSchemaError(f"{path}:{lineno}: status must be 'ok' or 'failed', got {row.status!r}")
        if row.key in seen:
            raise ResultsSchemaError(f"{path}:{lineno}: duplicate row {row.key}")
        seen.add(row.key)
        rows.append(row)
    return rows


def _update_relative_costs(rows: Sequence[ComparisonRow]) -> None:
    best: dict[str, float] = {}
    for r in rows:
        if r.ok and math.isfinite(r.closed_loop_cost):
            best[r.case_id] = min(best.get(r.case_id, math.inf), r.closed_loop_cost)
    for r in rows:
        b = best.get(r.case_id)
        r.relative_cost = (r.closed_loop_cost / b if r.ok and b is not None and b > 0
                           and math.isfinite(r.closed_loop_cost) else math.nan)


# ----------------------------------------------------------------------------- one run
@dataclass
class TaskOutcome:
    """What one run hands back to the process that writes the files: its row and its step log."""

    row: ComparisonRow
    log_header: list = field(default_factory=list)
    log_rows: list = field(default_factory=list)


def _base_row(task: CompareTask) -> dict:
    c = task.case
    opt = task.options
    return dict(case_id=c.id, problem=c.problem, env=c.env or "", switches=c.switches,
                duration_s=math.nan if c.duration is None else c.duration, method=task.method,
                qp_solver=task.backend, qp_profile=task.qp_profile, tol=opt.tol, max_iter=opt.max_iter,
                ftol=float(getattr(opt, "ftol", 0.0)))


def _failure_row(task: CompareTask, reason: str, wall: float) -> ComparisonRow:
    nan = math.nan
    return ComparisonRow(
        **_base_row(task), status="failed", failure_reason=reason, steps=0, failed_steps=0, qp_solves=0,
        qp_failures=0, qp_success_rate=nan, outer_success_rate=nan, kkt_converged_rate=nan,
        kkt_residual_median=nan, iterations_median=nan, iterations_total=0, nfev_total=0, njev_total=0,
        qp_time_median_s=nan, qp_time_p90_s=nan, qp_time_per_solve_median_s=nan, step_time_median_s=nan,
        step_time_p90_s=nan, step_time_max_s=nan, max_qp_violation=nan, max_plan_violation=nan,
        closed_loop_cost=nan, relative_cost=nan, task_success=False, collision=False, setup_time_s=nan,
        wall_time_s=wall)


def _reasons(records: list[dict], log_rows: list[dict], qp_solves: int, qp_failures: int) -> str:
    """What went wrong in the steps of a run that finished, most frequent first."""
    parts = []
    if qp_failures:
        parts.append(f"{qp_failures} of {qp_solves} QP solves failed")
    kept = sum(1 for r in log_rows if not r["ok"])
    if kept:
        parts.append(f"{kept} steps kept the previous plan")
    msgs = Counter(_short(r["message"]) for r in records if not r["success"])
    parts += [f"{n}x {m}" for m, n in msgs.most_common(3)]
    return "; ".join(parts)


def _short(msg: str, width: int = 140) -> str:
    msg = " ".join(str(msg).split())
    return msg if len(msg) <= width else msg[: width - 3] + "..."


def _pct(a, q) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan


def run_task(task: CompareTask) -> TaskOutcome:
    """Run one configuration on one case; any exception becomes a ``failed`` row with the reason.

    This is the runner's boundary: nothing inside a run is caught elsewhere,
    and nothing escapes from here except :class:`KeyboardInterrupt` and
    :class:`SystemExit`. The controller is built and warmed up by one step
    (compiling the problem's kernels, loading the backend), then reset,
    before the timed closed loop.
    """
    tic = time.perf_counter()
    try:
        return _run(task)
    except Exception as exc:  # the runner's boundary: record, never drop
        return TaskOutcome(_failure_row(task, _short(f"{type(exc).__name__}: {exc}", 400),
                                        time.perf_counter() - tic))


def _run(task: CompareTask) -> TaskOutcome:
    case = task.case
    opts = task.step_options()
    qp_solver = task.qp_solver if task.method in QP_METHODS else "osqp"
    if task.method in QP_METHODS and task.qp_solver is None:
        raise InvalidArgumentError(f"method {task.method!r} needs a QP backend")
    spec = CaseSpec(case.problem, case.env, case.switches, qp_solver, options=opts, duration=case.duration)
    holder: dict = {}

    def factory(sc):
        t = time.perf_counter()
        ctl = make_controller(task.method, sc, qp_solver, opts)
        ctl.step(sc.x0, 0.0, sc.sense(sc.x0))  # warm-up: compile, load, first-call costs
        ctl.reset()
        holder.update(ctl=ctl, setup=time.perf_counter() - t)
        return ctl

    res = run_case(spec, progress=False, controller=factory)
    ctl, log = holder["ctl"], res.log
    recs = ctl.records
    if len(recs) != len(log.rows):
        raise SQPBMPCError(f"the controller recorded {len(recs)} steps for {len(log.rows)} logged steps")
    step_t = log.column("solve_time")
    qp_t = np.array([r["time_qp"] for r in recs])
    per_qp = np.array([r["time_qp"] / r["qp_solves"] for r in recs if r["qp_solves"]])
    nit = np.array([r["nit"] for r in recs])
    kkt = np.array([r["kkt_residual"] for r in recs])
    qp_solves = int(sum(r["qp_solves"] for r in recs))
    qp_failures = int(sum(r["qp_failures"] for r in recs))
    s = res.summary
    row = ComparisonRow(
        **_base_row(task), status="ok", failure_reason=_reasons(recs, log.rows, qp_solves, qp_failures),
        steps=len(recs), failed_steps=int(sum(1 for r in log.rows if not r["ok"])), qp_solves=qp_solves,
        qp_failures=qp_failures, qp_success_rate=(1.0 - qp_failures / qp_solves) if qp_solves else math.nan,
        outer_success_rate=float(np.mean([r["success"] for r in recs])),
        kkt_converged_rate=float(np.mean(kkt <= opts.tol)), kkt_residual_median=_pct(kkt, 50),
        iterations_median=_pct(nit, 50), iterations_total=int(nit.sum()),
        nfev_total=int(sum(r["nfev"] for r in recs)), njev_total=int(sum(r["njev"] for r in recs)),
        qp_time_median_s=_pct(qp_t, 50) if qp_solves else math.nan,
        qp_time_p90_s=_pct(qp_t, 90) if qp_solves else math.nan,
        qp_time_per_solve_median_s=_pct(per_qp, 50), step_time_median_s=_pct(step_t, 50),
        step_time_p90_s=_pct(step_t, 90), step_time_max_s=float(step_t.max()),
        max_qp_violation=float(max((r["max_qp_violation"] for r in recs), default=0.0)),
        max_plan_violation=float(log.max_constraint_violation), closed_loop_cost=float(log.closed_loop_cost),
        relative_cost=math.nan, task_success=bool(s["success"]), collision=bool(s["collision"]),
        setup_time_s=float(holder["setup"]), wall_time_s=float(s["wall_time_s"]))
    header = ["step", "t", "x1", "x2", "x3", "behavior", "ok", "status", "success", "nit", "nfev", "njev",
              "step_time_s", "qp_time_s", "qp_solves", "qp_failures", "max_qp_violation", "kkt_residual",
              "predicted_cost", "plan_violation", "message"]
    rows = []
    for lr, r in zip(log.rows, recs):
        x = list(lr["x"]) + [math.nan] * max(0, 3 - len(lr["x"]))
        rows.append([lr["step"], f"{lr['t']:.6f}", *(f"{v:.10g}" for v in x[:3]), lr["behavior"], int(lr["ok"]),
                     r["status"], int(r["success"]), r["nit"], r["nfev"], r["njev"], f"{lr['solve_time']:.6g}",
                     f"{r['time_qp']:.6g}", r["qp_solves"], r["qp_failures"], f"{r['max_qp_violation']:.3e}",
                     f"{r['kkt_residual']:.3e}", f"{r['fun']:.10g}", f"{lr['plan_violation']:.3e}",
                     _short(r["message"], 200)])
    return TaskOutcome(row, header, rows)


# ----------------------------------------------------------------------------- executors
class _Inline:
    """Runs in this process (``jobs = 1``): results in task order."""

    def map(self, tasks):
        for t in tasks:
            yield t, run_task(t)

    def close(self):
        pass


class _Pool:
    """A :class:`concurrent.futures.Executor` (process pool or Dask's): results as they finish."""

    def __init__(self, executor: Executor, owner=None):
        self.executor = executor
        self.owner = owner

    def map(self, tasks):
        futures = {self.executor.submit(run_task, t): t for t in tasks}
        try:
            for fut in as_completed(futures):
                try:
                    outcome = fut.result()
                except Exception as exc:  # the executor itself failed (a worker died): not a result
                    raise SQPBMPCError(f"the executor failed on {futures[fut].config} of {futures[fut].case.id}: "
                                       f"{type(exc).__name__}: {exc}; rerun to resume") from exc
                yield futures[fut], outcome
        finally:
            for fut in futures:
                fut.cancel()

    def close(self):
        if isinstance(self.executor, ProcessPoolExecutor):
            self.executor.shutdown(wait=True, cancel_futures=True)
        else:
            self.executor.shutdown(wait=False)
        if self.owner is not None:
            self.owner.close()


def _executor(jobs: int, dask_scheduler: str | None):
    if dask_scheduler:
        try:
            from distributed import Client
        except ImportError as exc:
            raise SQPBMPCError("--dask-scheduler needs dask's distributed: pip install 'sqpbmpc[dask]'") from exc
        try:
            client = Client(dask_scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise SQPBMPCError(f"cannot reach the Dask scheduler at {dask_scheduler}: {exc}") from exc
        return _Pool(client.get_executor(pure=False), owner=client), f"Dask scheduler {dask_scheduler}"
    if jobs <= 1:
        return _Inline(), "this process"
    return _Pool(ProcessPoolExecutor(max_workers=jobs)), f"{jobs} local processes"


# ----------------------------------------------------------------------------- the comparison
def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name)


def log_path(outdir, row_or_task) -> Path:
    """Where the step log of a run goes: ``OUT/logs/CASE/METHOD__BACKEND__PROFILE.csv``."""
    key = row_or_task.key
    return Path(outdir) / "logs" / _safe(key[0]) / f"{_safe(key[1])}__{_safe(key[2])}__{_safe(key[3])}.csv"



@dataclass
class ComparisonResult:
    """What :func:`compare` did.

    Attributes
    ----------
    rows : list of ComparisonRow
        The rows of this comparison's tasks (finished now or earlier).
    ran : int
        Runs done now.
    skipped : int
        Runs found finished in ``results.csv`` and not run again.
    report : Path or None
        ``report.md``, when written.
    """

    rows: list
    ran: int
    skipped: int
    report: Path | None



def compare(out="compare", *, quick: bool = False, qp_solvers: Sequence[Any] | None = None,
            methods: Sequence[str] | None = None, cases: Sequence[CompareCase] | None = None,
            problems: Sequence[str] | None = None, switches: Sequence[int] | None = None,
            duration: float | None = None, qp_profiles: Sequence[str] | None = None,
            options: SQPOptions = DEFAULT_MPC_OPTIONS, jobs: int = 1, dask_scheduler: str | None = None,
            force: bool = False, retry_failed: bool = False, report: bool = True,
            echo: Callable[[str], None] = print,
            on_result: Callable[[ComparisonRow], None] | None = None) -> ComparisonResult:
    """Run the comparison and write ``results.csv``, the step logs and ``report.md``.

    Parameters
    ----------
    out : path
        Output folder; a ``results.csv`` already there is resumed.
    quick : bool
        The quick suite (:func:`comparison_cases`).
    qp_solvers : sequence of str or callable, optional
        QP backends (default: every installed one).
    methods : sequence of str, optional
        Outer methods (default: :func:`available_methods`).
    cases : sequence of CompareCase, optional
        The suite (overrides ``quick``, ``problems``, ``switches``, ``duration``).
    problems, switches, duration
        Narrow the suite (see :func:`comparison_cases`).
    qp_profiles : sequence of str, optional
        Keys of :data:`QP_PROFILES` (default: all).
    options : SQPOptions
        Tolerance and budgets of every step of every method.
    jobs : int
        Local processes (1: this process).
    dask_scheduler : str, optional
        Address of a Dask scheduler; the runs go to its workers instead.
    force : bool
        Start over: forget the rows of an earlier run in ``out``.
    retry_failed : bool
        Run again the rows recorded as ``failed``.
    report : bool
        Write ``report.md`` and its figures at the end.
    echo : callable
        Where progress lines go.
    on_result : callable, optional
        Called with every new row after it is written.

    Returns
    -------
    ComparisonResult
    """
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs < 1:
        raise InvalidArgumentError(f"jobs must be a positive integer, got {jobs!r}")
    if cases is None:
        cases = comparison_cases(quick, problems, switches, duration)
    tasks = comparison_tasks(cases, qp_solvers, methods, qp_profiles, options)
    outdir = Path(out)
    if outdir.exists() and not outdir.is_dir():
        raise InvalidArgumentError(f"output path {outdir} exists and is not a folder")
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / "results.csv"
    rows: dict = {}
    if path.exists() and not force:
        rows = {r.key: r for r in read_results(path)}
    keys = {t.key for t in tasks}
    todo = [t for t in tasks if t.key not in rows or (retry_failed and not rows[t.key].ok)]
    skipped = len(tasks) - len(todo)
    if skipped:
        echo(f"resuming {path}: {skipped} of {len(tasks)} runs already finished")
    tic = time.perf_counter()
    ran = 0
    runner, where = _executor(int(jobs), dask_scheduler)
    try:
        for task, outcome in runner.map(todo):
            if outcome.log_rows:
                atomic_write_csv(log_path(outdir, task), outcome.log_header, outcome.log_rows)
            rows[task.key] = outcome.row
            all_rows = list(rows.values())
            _update_relative_costs(all_rows)
            write_results(path, all_rows)
            ran += 1
            r = outcome.row
            detail = (f"median step {1e3 * r.step_time_median_s:.1f} ms, cost {r.closed_loop_cost:.4g}"
                      if r.ok else f"FAILED: {r.failure_reason}")
            echo(f"[{skipped + ran}/{len(tasks)}] {r.case_id} {r.config}: {detail}")
            if on_result is not None:
                on_result(r)
    finally:
        runner.close()
    wall = time.perf_counter() - tic
    mine = [r for k, r in rows.items() if k in keys]
    _update_relative_costs(mine)
    report_path = None
    if report:
        settings = dict(quick=quick, cases=[c.id for c in cases], methods=list(dict.fromkeys(t.method for t in tasks)),
                        qp_solvers=list(dict.fromkeys(t.backend for t in tasks if t.backend != NO_QP)),
                        qp_profiles=list(dict.fromkeys(t.qp_profile for t in tasks if t.qp_profile != NO_QP)),
                        options=options, executor=where, wall_time_s=wall, ran=ran, skipped=skipped,
                        argv=" ".join(sys.argv))
        report_path = write_report(outdir, mine, settings)
    return ComparisonResult(mine, ran, skipped, report_path)


# ----------------------------------------------------------------------------- summaries
def shifted_geometric_mean(values: Iterable[float], shift: float = TIME_SHIFT) -> float:
    r"""Shifted geometric mean :math:`\exp(\mathrm{mean}\,\log(v_k + s)) - s` (``nan`` for no values)."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def _geomean(values: Iterable[float]) -> float:
    v = np.asarray([x for x in values if math.isfinite(x) and x > 0], dtype=float)
    return float(np.exp(np.mean(np.log(v)))) if v.size else math.nan


@dataclass
class _ConfigSummary:
    config: str
    method: str
    qp_solver: str
    qp_profile: str
    n_cases: int
    n_ok: int
    outer_success: float
    kkt_converged: float
    qp_success: float
    step_median: float
    step_p90: float
    step_max: float
    qp_median: float
    per_qp_median: float
    iterations: float
    max_violation: float
    cost_geomean: float
    cost_worst: float
    task_success: int
    failures: int

    @property
    def finished(self) -> bool:
        return self.n_ok == self.n_cases


def _summaries(rows: Sequence[ComparisonRow]) -> list[_ConfigSummary]:
    groups: dict[str, list[ComparisonRow]] = {}
    for r in rows:
        groups.setdefault(r.config, []).append(r)
    out = []
    for cfg, rs in groups.items():
        ok = [r for r in rs if r.ok]
        solves = sum(r.qp_solves for r in ok)
        fails = sum(r.qp_failures for r in ok)
        steps = sum(r.steps for r in ok)
        out.append(_ConfigSummary(
            config=cfg, method=rs[0].method, qp_solver=rs[0].qp_solver, qp_profile=rs[0].qp_profile,
            n_cases=len(rs), n_ok=len(ok),
            outer_success=sum(r.outer_success_rate * r.steps for r in ok) / steps if steps else math.nan,
            kkt_converged=sum(r.kkt_converged_rate * r.steps for r in ok) / steps if steps else math.nan,
            qp_success=1.0 - fails / solves if solves else math.nan,
            step_median=shifted_geometric_mean(r.step_time_median_s for r in ok),
            step_p90=shifted_geometric_mean(r.step_time_p90_s for r in ok),
            step_max=shifted_geometric_mean(r.step_time_max_s for r in ok),
            qp_median=shifted_geometric_mean(r.qp_time_median_s for r in ok),
            per_qp_median=shifted_geometric_mean(r.qp_time_per_solve_median_s for r in ok),
            iterations=float(np.median([r.iterations_median for r in ok])) if ok else math.nan,
            max_violation=max((r.max_qp_violation for r in ok), default=math.nan),
            cost_geomean=_geomean(r.relative_cost for r in ok),
            cost_worst=max((r.relative_cost for r in ok if math.isfinite(r.relative_cost)), default=math.nan),
            task_success=sum(r.task_success for r in ok),
            failures=len(rs) - len(ok) + sum(1 for r in ok if r.failed_steps or r.qp_failures)))
    return out


def _headline(summ: list[_ConfigSummary]) -> dict:
    """Fastest configuration, backend and method at equal cost, and the time-cost Pareto front.

    Among the configurations that finished every case, those whose cost
    geometric mean is within :data:`EQUAL_COST_RTOL` of the lowest are at
    equal cost. When the reference runs (the QP methods at a tight QP
    tolerance, which solve the same QPs to the same accuracy) spread wider
    than that among themselves, the closed loop itself makes costs differ by
    that much, and every configuration no costlier than the costliest
    reference run is at equal cost. The fastest configuration at equal cost
    (shifted geometric mean of the median step time) wins.
    """
    fin = [s for s in summ if s.finished and math.isfinite(s.cost_geomean) and math.isfinite(s.step_median)]
    if not fin:
        return dict(equal=[], overall=None, backend=None, methods={}, pareto=[], best_gm=math.nan,
                    threshold=math.nan, noise=False)
    best_gm = min(s.cost_geomean for s in fin)
    threshold = best_gm * (1.0 + EQUAL_COST_RTOL)
    ref = [s.cost_geomean for s in fin if s.method in QP_METHODS and QP_PROFILES.get(s.qp_profile) is not None]
    noise = bool(ref) and max(ref) > threshold
    if noise:
        threshold = max(ref)
    equal = [s for s in fin if s.cost_geomean <= threshold]
    fastest = min(equal, key=lambda s: s.step_median)
    qp = [s for s in equal if s.method in QP_METHODS]
    methods = {}
    for s in sorted(fin, key=lambda s: s.step_median):
        methods.setdefault(s.method, s)
    pareto = [s for s in sorted(fin, key=lambda s: (s.step_median, s.cost_geomean))
              if not any((o.step_median <= s.step_median and o.cost_geomean < s.cost_geomean)
                         or (o.step_median < s.step_median and o.cost_geomean <= s.cost_geomean) for o in fin)]
    return dict(equal=equal, overall=fastest, backend=min(qp, key=lambda s: s.step_median) if qp else None,
                methods=methods, pareto=pareto, best_gm=best_gm, threshold=threshold, noise=noise)


def _spread(rows: Sequence[ComparisonRow]) -> float:
    """Largest ratio, over the cases, of the highest to the lowest closed-loop cost of the SQP runs
    at a tight QP tolerance: how much the closed loop alone, not the method, moves the cost."""
    tight = [p for p, v in QP_PROFILES.items() if v is not None]
    worst = math.nan
    for c in {r.case_id for r in rows}:
        v = [r.closed_loop_cost for r in rows if r.case_id == c and r.ok and r.method in QP_METHODS
             and r.qp_profile in tight and math.isfinite(r.closed_loop_cost) and r.closed_loop_cost > 0]
        if len(v) > 1:
            worst = max(worst, max(v) / min(v)) if math.isfinite(worst) else max(v) / min(v)
    return worst


# ----------------------------------------------------------------------------- the report
_PACKAGES = ("numpy", "scipy", "numba", "qpsolvers", "matplotlib", "casadi", "dask", "distributed")
#: Distribution names of qpsolvers backends whose package is named otherwise.
_BACKEND_DISTRIBUTIONS = {"highs": "highspy", "proxqp": "proxsuite", "gurobi": "gurobipy", "mosek": "Mosek",
                          "qpoases": "qpoases", "kvxopt": "kvxopt", "hpipm": "hpipm"}


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _versions(backends: Sequence[str]) -> list[tuple[str, str]]:
    out = [("sqpbmpc", __version__), ("python", platform.python_version())]
    out += [(p, _version(p)) for p in _PACKAGES]
    for b in backends:
        dist = _BACKEND_DISTRIBUTIONS.get(b, b)
        v = _version(dist)
        if v != "not installed" or b in available_qp_solvers():
            out.append((f"{dist} (backend {b})", v))
    return out


def _ms(v: float) -> str:
    return "-" if not math.isfinite(v) else (f"{1e3 * v:.2f}" if v < 0.1 else f"{1e3 * v:.0f}")


def _f(v: float, fmt: str = ".3f") -> str:
    return "-" if not math.isfinite(v) else format(v, fmt)


def _pct_s(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.0f}%"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows]
    return lines


def _figures(outdir: Path, by_problem: dict, rows: Sequence[ComparisonRow]) -> dict:
    from .plots import _plt, figure

    try:
        plt = _plt()
    except SQPBMPCError:  # matplotlib is the optional 'plot' extra: a report without figures
        return {}

    figs = {}
    probs = list(by_problem)
    # Time per MPC step by backend (SQP), one group of bars per backend, one bar per profile.
    fig, axes = figure(len(probs), 1, size=(6.0, 4.0))
    for ax, prob in zip(axes.ravel(), probs):
        summ = [s for s in by_problem[prob] if s.method in QP_METHODS]
        backends = sorted({s.qp_solver for s in summ})
        profiles = [p for p in QP_PROFILES if any(s.qp_profile == p for s in summ)]
        width = 0.8 / max(1, len(profiles))
        for j, p in enumerate(profiles):
            vals = []
            for b in backends:
                s = next((s for s in summ if s.qp_solver == b and s.qp_profile == p), None)
                vals.append(1e3 * s.step_median if s is not None and math.isfinite(s.step_median) else np.nan)
            ax.bar(np.arange(len(backends)) + (j - (len(profiles) - 1) / 2) * width, vals, width,
                   label=f"QP tolerance: {p}")
        for s in by_problem[prob]:
            if s.method not in QP_METHODS and math.isfinite(s.step_median):
                ax.axhline(1e3 * s.step_median, ls="--", lw=1, color="0.4")
                ax.text(len(backends) - 0.5, 1e3 * s.step_median, s.method, fontsize=7, va="bottom", ha="right")
        ax.set_xticks(np.arange(len(backends)), backends, rotation=30)
        ax.set_ylabel("MPC step time, shifted geometric mean of medians (ms)")
        ax.set_title(f"{prob}: SQP step time by QP backend (dashed: other methods)", fontsize=9)
        ax.legend(fontsize=7)
    figs["time"] = "step_time_by_backend.png"
    atomic_savefig(fig, outdir / figs["time"])
    plt.close(fig)
    # Closed-loop cost by method, per case (the median over a method's configurations).
    case_ids = sorted({r.case_id for r in rows})
    methods = [m for m in METHODS if any(r.method == m for r in rows)]
    fig, axes = figure(1, 1, size=(max(6.0, 0.9 * len(case_ids) + 2), 4.0))
    ax = axes[0, 0]
    width = 0.8 / max(1, len(methods))
    for j, m in enumerate(methods):
        vals = []
        for c in case_ids:
            v = [r.relative_cost for r in rows if r.case_id == c and r.method == m and math.isfinite(r.relative_cost)]
            vals.append(float(np.median(v)) if v else np.nan)
        ax.bar(np.arange(len(case_ids)) + (j - (len(methods) - 1) / 2) * width, vals, width, label=m)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(case_ids)), case_ids, rotation=35, ha="right", fontsize=7)
    ax.set_ylabel("closed-loop cost / best on the case (log scale)")
    ax.set_title("Closed-loop cost by method (median over a method's configurations)", fontsize=9)
    ax.legend(fontsize=7)
    figs["cost"] = "cost_by_method.png"
    atomic_savefig(fig, outdir / figs["cost"])
    plt.close(fig)
    return figs


def write_report(outdir, rows: Sequence[ComparisonRow], settings: Mapping[str, Any]) -> Path:
    """Write ``report.md`` (and its figures) from the rows of a comparison.

    Every number in the report is computed here from ``rows``; nothing is written by hand.
    """
    outdir = Path(outdir)
    rows = list(rows)
    by_problem: dict[str, list[_ConfigSummary]] = {}
    for prob in sorted({r.problem for r in rows}, key=lambda p: (PROBLEMS.index(p) if p in PROBLEMS else 99, p)):
        by_problem[prob] = _summaries([r for r in rows if r.problem == prob])
    figs = _figures(outdir, by_problem, rows) if rows else {}
    opt: SQPOptions = settings.get("options", DEFAULT_MPC_OPTIONS)
    L: list[str] = ["# Solver comparison: QP backends and outer methods", ""]
    L += [f"Generated by `sqpbmpc compare` (sqpbmpc {__version__}). Every number below is computed from "
          "`results.csv` in this folder, one row per case and configuration; the step logs are in `logs/`.", ""]
    # Headline
    L += ["## Fastest at equal cost", ""]
    L += ["Per problem, among the configurations that finished every case. The cost of a configuration is the "
          "geometric mean over the cases of its closed-loop cost relative to the best run of the case; "
          f"configurations within {100 * EQUAL_COST_RTOL:g}% of the lowest are *at equal cost*. When the "
          "reference runs (the SQP at the tight QP tolerance, with every backend: the same QPs solved to the "
          "same accuracy) spread wider than that among themselves, the closed loop alone moves the cost that "
          "much, and every configuration no costlier than the costliest reference run is at equal cost. The "
          "fastest configuration at equal cost wins; speed is the shifted geometric mean (shift "
          f"{1e3 * TIME_SHIFT:g} ms) over the cases of the median MPC step time.", ""]
    for prob, summ in by_problem.items():
        h = _headline(summ)
        L.append(f"- **{prob}**:")
        o = h["overall"]
        if o is None:
            L.append("  - no configuration finished every case.")
            continue
        rule = (f"no costlier than the costliest reference run, {_f(h['threshold'], '.4f')} x the best: the "
                "reference runs spread wider than "
                f"{100 * EQUAL_COST_RTOL:g}%" if h["noise"] else
                f"within {100 * EQUAL_COST_RTOL:g}% of the lowest cost, {_f(h['best_gm'], '.4f')} x the best")
        L.append(f"  - equal cost here means {rule}; {len(h['equal'])} of {len(summ)} configurations are at "
                 "equal cost.")
        L.append(f"  - fastest at equal cost: **{o.config}**, {_ms(o.step_median)} ms per MPC step, cost "
                 f"{_f(o.cost_geomean, '.4f')} x the best.")
        b = h["backend"]
        L.append("  - fastest QP backend at equal cost: " + (
            f"**{b.qp_solver}** (QP tolerance `{b.qp_profile}`), {_ms(b.step_median)} ms per step of which "
            f"{_ms(b.qp_median)} ms in the backend." if b is not None else "no SQP configuration is at equal cost."))
        L.append(f"  - fastest outer method at equal cost: **{o.method}**. Each method's fastest configuration: "
                 + "; ".join(f"{m} {_ms(s.step_median)} ms at cost {_f(s.cost_geomean, '.4f')}"
                             f"{' (equal cost)' if s in h['equal'] else ''}" for m, s in h["methods"].items()) + ".")
        L.append("  - Pareto front (no other configuration both faster and cheaper): "
                 + "; ".join(f"{s.config} ({_ms(s.step_median)} ms, {_f(s.cost_geomean, '.4f')})"
                             for s in h["pareto"]) + ".")
        sp = _spread([r for r in rows if r.problem == prob])
        if math.isfinite(sp) and sp > 1.0 + EQUAL_COST_RTOL:
            L.append(f"  - On one case the reference runs differ among themselves by {sp:.2f}x in closed-loop "
                     "cost: the problem is non-convex, and the closed loop turns rounding-level differences "
                     "into different local optima (passing an obstacle on one side or the other).")
    L.append("")
    # Per problem tables
    for prob, summ in by_problem.items():
        summ = sorted(summ, key=lambda s: (not s.finished, s.step_median if math.isfinite(s.step_median) else 1e9))
        best_t = min((s.step_median for s in summ if s.finished and math.isfinite(s.step_median)), default=math.nan)
        L += [f"## {prob}: configurations over {len({r.case_id for r in rows if r.problem == prob})} cases", ""]
        L += ["Times in ms: shifted geometric means over the cases of each case's per-step statistic. "
              "`x best`: step time over the fastest configuration that finished every case. "
              "Success rates are over all MPC steps. Cost: closed-loop cost over the best run of the case "
              "(geometric mean and worst case).", ""]
        L += _table(
            ["configuration", "runs ok", "outer success", "chi <= tol", "QP success", "step median", "x best",
             "step p90", "step max", "QP per step", "per QP", "iter median", "max QP viol.", "cost (gm)",
             "cost (worst)", "task success", "runs with failures"],
            ([s.config, f"{s.n_ok}/{s.n_cases}", _pct_s(s.outer_success), _pct_s(s.kkt_converged),
              _pct_s(s.qp_success), _ms(s.step_median),
              _f(s.step_median / best_t if math.isfinite(best_t) and best_t > 0 else math.nan, ".2f"),
              _ms(s.step_p90), _ms(s.step_max), _ms(s.qp_median), _ms(s.per_qp_median), _f(s.iterations, ".1f"),
              _f(s.max_violation, ".1e"), _f(s.cost_geomean, ".4f"), _f(s.cost_worst, ".4f"),
              f"{s.task_success}/{s.n_ok}", str(s.failures)] for s in summ))
        L += ["", "`chi <= tol`: steps whose applied plan meets the SQP's first-order test (the same test for "
              "every method); `outer success`: steps whose solver reported convergence by its own tests."]
        L.append("")
    if figs:
        L += ["## Figures", ""]
        if "time" in figs:
            L += [f"![MPC step time by QP backend]({figs['time']})", ""]
        if "cost" in figs:
            L += [f"![Closed-loop cost by method]({figs['cost']})", ""]
    # Per case
    L += ["## Every run", "", "Times in ms (per MPC step: median / p90 / max; QP time per step median / p90; "
          "one QP solve median). Evaluations are totals over the closed loop.", ""]
    order = {m: k for k, m in enumerate(METHODS)}
    L += _table(
        ["case", "configuration", "status", "steps", "step ms", "QP ms", "per QP ms", "iter med", "nfev",
         "njev", "outer success", "QP success", "max QP viol.", "cost", "cost / best", "task success"],
        ([r.case_id, r.config, r.status, str(r.steps),
          f"{_ms(r.step_time_median_s)} / {_ms(r.step_time_p90_s)} / {_ms(r.step_time_max_s)}",
          f"{_ms(r.qp_time_median_s)} / {_ms(r.qp_time_p90_s)}", _ms(r.qp_time_per_solve_median_s),
          _f(r.iterations_median, ".1f"), str(r.nfev_total), str(r.njev_total), _pct_s(r.outer_success_rate),
          _pct_s(r.qp_success_rate), _f(r.max_qp_violation, ".1e"), _f(r.closed_loop_cost, ".4f"),
          _f(r.relative_cost, ".4f"), "yes" if r.task_success else "no"]
         for r in sorted(rows, key=lambda r: (r.case_id, order.get(r.method, 99), r.qp_solver, r.qp_profile))))
    L.append("")
    # Failures
    failed = [r for r in rows if not r.ok]
    troubled = [r for r in rows if r.ok and r.failure_reason]
    L += ["## Failures", "", f"{len(failed)} runs failed (raised); {len(troubled)} finished runs had steps that "
          "did not converge, QP failures or kept plans (reasons: most frequent first).", ""]
    if failed or troubled:
        L += _table(["case", "configuration", "status", "reason"],
                    ([r.case_id, r.config, r.status, r.failure_reason] for r in failed + troubled))
        L.append("")
    # Settings, machine, versions
    backends = list(settings.get("qp_solvers", []))
    L += ["## Settings", ""]
    L += [f"- cases ({len(settings.get('cases', []))}): {', '.join(settings.get('cases', []))}",
          f"- methods: {', '.join(settings.get('methods', []))}",
          f"- QP backends of the SQP: {', '.join(backends)} (no fallbacks: each backend's failures are its own)",
          "- QP tolerance profiles: " + ", ".join(
              f"`{p}` ({'backend defaults' if QP_PROFILES[p] is None else f'qp_tol = {QP_PROFILES[p]:g}'})"
              for p in settings.get("qp_profiles", [])),
          f"- outer settings of every method: tol = {opt.tol:g} (projected-gradient norm), max_iter = "
          f"{opt.max_iter}, ftol = {getattr(opt, 'ftol', 0.0):g}, max_time = {opt.max_time:g} s; every step "
          "warm-started from the previous plan, shifted; first interval at least one control period",
          f"- equal-cost tolerance: {100 * EQUAL_COST_RTOL:g}% on the geometric mean of the relative cost; time "
          "shift of the geometric means: "
          f"{1e3 * TIME_SHIFT:g} ms",
          f"- executor: {settings.get('executor', '?')}; wall time of this invocation "
          f"{settings.get('wall_time_s', math.nan):.1f} s ({settings.get('ran', 0)} runs done now, "
          f"{settings.get('skipped', 0)} resumed from results.csv)",
          f"- command: `{settings.get('argv', '')}`", ""]
    tight = [p for p in settings.get("qp_profiles", []) if QP_PROFILES[p] is not None]
    if tight and backends:
        L += [f"Backend options of the profile `{tight[0]}` (from `sqpbmpc.tolerance_options`):", ""]
        L += _table(["backend", "options"], ([b, ", ".join(f"{k}={v}" for k, v in
                                                           tolerance_options(b, QP_PROFILES[tight[0]]).items())
                                              or "(none: solves to machine precision or unknown)"]
                                             for b in backends))
        L.append("")
    L += ["## Machine and versions", ""]
    L += [f"- platform: {platform.platform()}", f"- processor: {platform.processor() or platform.machine()}",
          f"- CPU count: {os.cpu_count()}", f"- Python: {sys.version.split()[0]} ({platform.python_implementation()})",
          ""]
    L += _table(["package", "version"], _versions(backends))
    L.append("")
    path = outdir / "report.md"
    atomic_write_text(path, "\n".join(L))
    return path

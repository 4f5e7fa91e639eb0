"""The one runner of every experiment: run cases, measure them, record every outcome, resume.

:func:`run_case` runs one :class:`~sqpbmpc.experiments.cases.Case`: it builds
the scenario and the controller of the case's method
(:func:`~sqpbmpc.experiments.methods.make_controller`, with the scenario's
multi-start plans for the ``sqp`` method unless the case turns them off, its
optimizer wrapped in a :class:`~sqpbmpc.experiments.methods.StepRecorder`), warms it up by one
step (compiling the problem's kernels, loading the backend, building an NLP:
reported as ``setup_time_s``, not as step time), resets it, runs the closed
loop and measures it: one :class:`~sqpbmpc.experiments.results.ResultRow` and
the step log (:data:`STEP_LOG_COLUMNS`).

:func:`run_cases` runs many, in the spirit of qpbenchmark: through an
executor (this process, local processes, or a Dask cluster); it resumes from
a ``results.csv`` (a case whose row is there is not run again), rewrites the
file atomically after every finished case, so that an interrupted run loses
nothing it wrote; exceptions are caught only at the boundary of one case
(:func:`run_guarded`) and become a row with ``status = "failed"`` and the
reason, never a dropped row. Only the process that calls :func:`run_cases`
writes files.
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..closedloop import ClosedLoopLog, simulate_closed_loop
from ..exceptions import InvalidArgumentError, SQPBMPCError
from ..result import SQPStatus
from .cases import Case, build_scenario
from .io import atomic_savefig, atomic_write_csv, atomic_write_json
from .methods import StepRecorder, make_controller, step_record
from .results import ResultRow, read_results, summary, update_relative_columns, write_results

__all__ = ["CaseResult", "Sweep", "run_case", "run_guarded", "run_cases", "write_case", "step_log",
           "step_log_path", "failure_row", "converged_steps", "STEP_LOG_COLUMNS"]

#: The statuses that count as converged (:attr:`sqpbmpc.SQPStatus.converged`).
_CONVERGED = tuple(int(s) for s in SQPStatus if s.converged)
#: The columns of a step log, after the state, parameter and switch-time columns (see :func:`step_log`).
STEP_LOG_COLUMNS = ("predicted_cost", "sqp_iters", "nfev", "njev", "solve_time_s", "status", "ok", "kkt_residual",
                    "qp_violation", "plan_violation", "clearance", "step_status", "faults", "safe",
                    "constraint_violation", "optimizer_violation", "success", "nit", "step_time_s", "qp_time_s",
                    "qp_solves", "qp_failures", "max_qp_violation", "message")


@dataclass
class CaseResult:
    """A finished case: its row, step log and (in the process that ran it) its closed-loop log.

    Attributes
    ----------
    case : Case
        The case.
    row : ResultRow
        Its measurements (``status = "failed"`` with the reason if it raised).
    step_log : tuple of (header, rows)
        The step log as a table (:func:`write_case` and the comparison's ``logs/`` write it); empty for a failure.
    log : ClosedLoopLog or None
        The closed loop (``None`` for a failure, or when the runner was not asked to keep it).
    """

    case: Case
    row: ResultRow
    step_log: tuple = ((), ())
    log: ClosedLoopLog | None = None
    _scenario: Any = field(default=None, repr=False)

    @property
    def scenario(self):
        """The case's scenario (built again where the case ran in another process)."""
        if self._scenario is None:
            self._scenario = build_scenario(self.case)
        return self._scenario

    @property
    def summary(self) -> dict:
        """The content of ``summary.json`` (:func:`~sqpbmpc.experiments.results.summary`)."""
        return summary(self.case, self.row)

    @property
    def ok(self) -> bool:
        """Whether the closed loop ran."""
        return self.row.ok


# ----------------------------------------------------------------------------- one case
def _terminal_progress(label: str) -> Callable[[int, int], None] | None:
    if not sys.stderr.isatty():
        return None
    start = time.perf_counter()

    def show(k: int, n: int) -> None:
        if k == n or k % 5 == 0:
            el = time.perf_counter() - start
            sys.stderr.write(f"\r  {label}: step {k}/{n} ({el:.1f} s)")
            if k == n:
                sys.stderr.write("\n")
            sys.stderr.flush()

    return show


def _short(msg: str, width: int = 140) -> str:
    msg = " ".join(str(msg).split())
    return msg if len(msg) <= width else msg[: width - 3] + "..."


def _pct(a, q) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan


def _goal_stop(sc) -> Callable[[float, np.ndarray], bool] | None:
    if sc.name != "navigation":
        return None
    goal = np.asarray(sc.params["goal"])
    tol = float(sc.params["goal_tolerance"])
    return lambda t, x: bool(np.hypot(*(x[:2] - goal)) < tol)


def run_case(case: Case, progress: bool | Callable[[int, int], None] = True, keep_plans: bool = True) -> CaseResult:
    """Run one case's closed loop and measure it.

    Parameters
    ----------
    case : Case
        The case.
    progress : bool or callable
        ``True`` shows progress on a terminal; a callable receives ``(step, total)``.
    keep_plans : bool
        Keep every step's planned trajectory in the log (for figures).

    Returns
    -------
    CaseResult
        With the row, the step log and the closed-loop log.

    Raises
    ------
    SQPBMPCError
        Whatever the case raises (an unknown backend, a plant that blows up, ...);
        :func:`run_guarded` records it instead.
    """
    sc = build_scenario(case)
    opts = case.step_options()
    tic = time.perf_counter()
    ctl = make_controller(case.method, sc, case.qp_solver, opts,
                          env_filter=sc.env_filter if case.sensor_filter else None,
                          multistart=sc.multistart if case.multistart and case.method == "sqp" else None,
                          safe_plan=sc.safe_plan)
    recorder = StepRecorder(ctl.optimizer)  # outermost: it records the plan each step applies
    ctl.optimizer = recorder
    ctl.step(sc.x0, 0.0, sc.sense(sc.x0))  # warm-up: compile, load, first-call costs
    ctl.reset()
    recorder.clear()
    setup = time.perf_counter() - tic
    prog = _terminal_progress(case.id) if progress is True else (progress or None)
    tic = time.perf_counter()
    duration = sc.duration if case.duration is None else case.duration
    log = simulate_closed_loop(ctl, sc.x0, 0.0, duration, sc.sense, sc.clearance, sc.robot_radius,
                               stop=_goal_stop(sc), progress=prog, keep_plans=keep_plans)
    wall = time.perf_counter() - tic
    records = _step_records(log, recorder)
    row = _measure(case, sc, log, records, setup, wall)
    return CaseResult(case, row, step_log(sc, log, records), log, sc)


def converged_steps(log: ClosedLoopLog) -> np.ndarray:
    """Per step, whether the applied result met a convergence test; a held plan did not.

    The test is :attr:`SQPStatus.converged <sqpbmpc.SQPStatus.converged>` of the step's status.
    """
    return np.isin(log.column("status"), _CONVERGED)


def _step_records(log: ClosedLoopLog, recorder: StepRecorder) -> list[dict]:
    """The record of the result applied at every step (:meth:`StepRecorder.record`), if the step is ``ok``."""
    out = []
    for lr in log.rows:
        if lr["ok"]:
            rec = recorder.record(float(lr["t"]), lr["status"], lr["nit"], lr["predicted_cost"])
            if rec is None:
                raise SQPBMPCError(f"no optimizer result was recorded for the step at t = {lr['t']}")
        else:
            rec = {**step_record(None), "status": lr["status"]}  # no result: the plan was held
        out.append({**rec, "ok": bool(lr["ok"]), "message": lr["message"]})
    return out


def _reasons(records: list[dict], qp_solves: int, qp_failures: int) -> str:
    """What went wrong in the steps of a run that finished, most frequent first."""
    parts = []
    if qp_failures:
        parts.append(f"{qp_failures} of {qp_solves} QP solves failed")
    kept = sum(1 for r in records if not r["ok"])
    if kept:
        parts.append(f"{kept} steps kept the previous plan")
    msgs = Counter(_short(r["message"]) for r in records if not r["success"])
    parts += [f"{n}x {m}" for m, n in msgs.most_common(3)]
    return "; ".join(parts)


def _orbit_metrics(sc, log: ClosedLoopLog) -> dict:
    """Radius and speed errors over the last 5 s of the run (on the fine trajectory)."""
    c = np.asarray(sc.params["center"], dtype=float)
    r_d, v_star = float(sc.params["r_d"]), float(sc.params["v_star"])
    t, x, sample_step = log.t, log.x, log.sample_step
    assert t is not None and x is not None and sample_step is not None  # filled in by the closed loop
    window = t >= t[-1] - 5.0 - 1e-9
    radius = np.hypot(x[window, 0] - c[0], x[window, 1] - c[1])
    idx = np.nonzero(window)[0]
    speed = np.array([sc.controls(x[j], log.rows[sample_step[j]]["theta"])[0] for j in idx])
    r_err = float(np.max(np.abs(radius - r_d)))
    v_err = float(np.max(np.abs(speed - v_star)))
    return dict(task_success=bool(r_err <= 0.1 and v_err <= 0.1), final_radius_error=r_err,
                final_speed_error=v_err, final_mean_radius=float(np.mean(radius)), v_star=v_star)


def _min_sensed_distance(sc, log: ClosedLoopLog) -> float:
    """Smallest distance from the robot to the surface its scan sees, over the steps."""
    from sqpbmpc.problems.navigation import surface_distance

    return min((surface_distance(r["x"], sc.sense(r["x"])) for r in log.rows), default=np.inf)


def _base_row(case: Case) -> dict:
    opt = case.step_options()
    return dict(case_id=case.case_id, problem=case.problem, env=case.env or "", switches=case.switches,
                duration_s=math.nan if case.duration is None else case.duration, method=case.method,
                qp_solver=case.backend, qp_profile=case.qp_profile, tol=opt.tol, max_iter=opt.max_iter,
                ftol=float(getattr(opt, "ftol", 0.0)), variant=case.variant or "", overrides=case.overrides_text)


_NAN_MEASURES: dict[str, Any] = dict(
    qp_success_rate=math.nan, outer_success_rate=math.nan, kkt_converged_rate=math.nan,
    kkt_residual_median=math.nan, iterations_median=math.nan, qp_time_median_s=math.nan, qp_time_p90_s=math.nan,
    qp_time_per_solve_median_s=math.nan, step_time_median_s=math.nan, step_time_p90_s=math.nan,
    step_time_max_s=math.nan, max_qp_violation=math.nan, max_plan_violation=math.nan, closed_loop_cost=math.nan,
    relative_cost=math.nan, setup_time_s=math.nan, converged_fraction=math.nan, max_nonlinear_violation=math.nan,
    max_optimizer_violation=math.nan, min_clearance_m=math.nan, min_sensed_distance_m=math.nan, time_to_goal_s=math.nan,
    final_goal_distance=math.nan, final_radius_error=math.nan, final_speed_error=math.nan,
    final_mean_radius=math.nan, v_star=math.nan, cost_vs_baseline=math.nan)


def failure_row(case: Case, reason: str, wall: float) -> ResultRow:
    """The row of a case that raised."""
    return ResultRow(**_base_row(case), **_NAN_MEASURES, status="failed", failure_reason=reason, steps=0,
                     failed_steps=0, qp_solves=0, qp_failures=0, iterations_total=0, iterations_max=0,
                     nfev_total=0, njev_total=0, task_success=False, collision=False, wall_time_s=wall,
                     held_steps=0, step_status_counts="", reached_goal=False, safe_plan_steps=0,
                     previous_plan_steps=0, violating_steps=0)


def _measure(case: Case, sc, log: ClosedLoopLog, recs: list[dict], setup: float, wall: float) -> ResultRow:
    opts = case.step_options()
    step_t = log.column("solve_time")
    qp_t = np.array([r["time_qp"] for r in recs])
    per_qp = np.array([r["time_qp"] / r["qp_solves"] for r in recs if r["qp_solves"]])
    nit = np.array([r["nit"] for r in recs])
    kkt = np.array([r["kkt_residual"] for r in recs])
    qp_solves = int(sum(r["qp_solves"] for r in recs))
    qp_failures = int(sum(r["qp_failures"] for r in recs))
    step_status = log.column("step_status")
    counts = dict(zip(*np.unique(step_status, return_counts=True)))
    m = dict(_NAN_MEASURES)
    m.update(
        qp_success_rate=(1.0 - qp_failures / qp_solves) if qp_solves else math.nan,
        outer_success_rate=float(np.mean([r["success"] for r in recs])),
        kkt_converged_rate=float(np.mean(kkt <= opts.tol)), kkt_residual_median=_pct(kkt, 50),
        iterations_median=_pct(nit, 50),
        qp_time_median_s=_pct(qp_t, 50) if qp_solves else math.nan,
        qp_time_p90_s=_pct(qp_t, 90) if qp_solves else math.nan,
        qp_time_per_solve_median_s=_pct(per_qp, 50), step_time_median_s=_pct(step_t, 50),
        step_time_p90_s=_pct(step_t, 90), step_time_max_s=float(step_t.max()),
        max_qp_violation=float(max((r["max_qp_violation"] for r in recs), default=0.0)),
        max_plan_violation=float(log.max_constraint_violation), closed_loop_cost=float(log.closed_loop_cost),
        setup_time_s=float(setup),
        converged_fraction=float(np.mean(converged_steps(log))),
        max_nonlinear_violation=float(log.max_nonlinear_violation),
        max_optimizer_violation=float(np.nanmax(log.column("optimizer_violation"), initial=0.0)),
    )
    task = {}
    if sc.name == "orbit":
        task = _orbit_metrics(sc, log)
        reached = False
    else:
        goal = np.asarray(sc.params["goal"])
        reached = bool(log.stopped_early)
        assert log.t is not None and log.x is not None  # filled in by the closed loop
        task = dict(task_success=reached and not log.collision,
                    time_to_goal_s=float(log.t[-1]) if reached else math.nan,
                    final_goal_distance=float(np.hypot(*(log.x[-1, :2] - goal))),
                    min_clearance_m=float(log.min_clearance), min_sensed_distance_m=_min_sensed_distance(sc, log))
    success = task.pop("task_success")
    m.update(task)
    return ResultRow(
        **_base_row(case), **m, status="ok", failure_reason=_reasons(recs, qp_solves, qp_failures),
        steps=len(recs), failed_steps=int(sum(1 for r in recs if not r["ok"])), qp_solves=qp_solves,
        qp_failures=qp_failures, iterations_total=int(nit.sum()), iterations_max=int(nit.max()),
        nfev_total=int(sum(r["nfev"] for r in recs)), njev_total=int(sum(r["njev"] for r in recs)),
        task_success=bool(success), collision=bool(log.collision), wall_time_s=float(wall),
        held_steps=int(np.sum(step_status == "held")),
        step_status_counts=";".join(f"{k}={int(v)}" for k, v in counts.items()), reached_goal=reached,
        safe_plan_steps=log.safe_counts.get("safe_plan", 0), previous_plan_steps=log.safe_counts.get("previous", 0),
        violating_steps=log.safe_counts.get("none", 0))


def step_log(sc, log: ClosedLoopLog, records: list[dict]) -> tuple[list, list]:
    """The step log as ``(header, rows)``: one row per MPC step.

    Columns: ``step``, ``t``, the state ``x1..xn``, the applied behavior
    (``behavior``, its index in the problem's behaviors; ``behavior_name``;
    ``string_index``, its position in the behavior string, see
    :class:`~sqpbmpc.MPCStep`), the applied parameters ``theta_0..``, the
    planned switch times ``tau_1..``, then
    :data:`STEP_LOG_COLUMNS`: the closed-loop log's (``predicted_cost``,
    ``sqp_iters``, ``nfev``, ``njev``, ``solve_time_s``, ``status``, ``ok``,
    ``kkt_residual``, ``qp_violation``, ``plan_violation``, ``clearance``,
    ``step_status``, ``faults``; ``safe``, the plan applied in place of one
    violating the nonlinear constraints, :attr:`MPCStep.safe
    <sqpbmpc.MPCStep.safe>`, empty for none; ``constraint_violation``, the
    applied plan's nonlinear violation, and ``optimizer_violation``, the
    optimizer's plan's, empty for a held plan) and the applied result's (``success``,
    ``nit``, ``step_time_s``, ``qp_time_s``, ``qp_solves``, ``qp_failures``,
    ``max_qp_violation``, ``message``; ``nit``, ``step_time_s`` and
    ``max_qp_violation`` repeat ``sqp_iters``, ``solve_time_s`` and
    ``qp_violation`` under the names of the comparison's step logs).
    """
    P = sc.problem
    n_th = max((len(th) for th in P.layout.unpack_theta(np.zeros(P.layout.n_theta))), default=0)
    n_x = log.x.shape[1] if log.x is not None and log.x.ndim == 2 else 0
    header = ["step", "t", *(f"x{k + 1}" for k in range(n_x)), "behavior", "behavior_name", "string_index"]
    header += [f"theta_{k}" for k in range(n_th)]
    header += [f"tau_{i + 1}" for i in range(P.n_switches)]
    header += list(STEP_LOG_COLUMNS)
    rows = []
    for lr, r in zip(log.rows, records):
        th = list(lr["theta"]) + [""] * (n_th - len(lr["theta"]))
        rows.append([lr["step"], f"{lr['t']:.6f}", *(f"{v:.10g}" for v in lr["x"]), lr["behavior"],
                     lr["behavior_name"], lr["string_index"], *th,
                     *(f"{v:.10g}" for v in lr["tau"]), f"{lr['predicted_cost']:.10g}", lr["nit"], lr["nfev"],
                     lr["njev"], f"{lr['solve_time']:.6g}", int(lr["status"]), int(lr["ok"]),
                     f"{lr['kkt_residual']:.3e}", f"{lr['qp_violation']:.3e}", f"{lr['plan_violation']:.3e}",
                     f"{lr['clearance']:.6g}", lr["step_status"], lr["faults"], lr["safe"],
                     f"{lr['constraint_violation']:.3e}",
                     "" if math.isnan(lr["optimizer_violation"]) else f"{lr['optimizer_violation']:.3e}",
                     int(r["success"]), r["nit"],
                     f"{lr['solve_time']:.6g}", f"{r['time_qp']:.6g}", r["qp_solves"], r["qp_failures"],
                     f"{r['max_qp_violation']:.3e}", _short(r["message"], 200)])
    return header, rows


def run_guarded(case: Case, keep_log: bool = True, progress: bool = False, keep_scenario: bool = False) -> CaseResult:
    """:func:`run_case` at the runner's boundary: any exception becomes a ``failed`` row with the reason.

    Nothing inside a run is caught elsewhere, and nothing escapes from here
    except :class:`KeyboardInterrupt` and :class:`SystemExit`. Without
    ``keep_log`` the closed-loop log and the scenario are left out of the
    result (what travels back from a worker process is then the row and the
    step log); the scenario is kept only with ``keep_scenario`` (scenarios hold
    closures, which do not travel between processes).
    """
    tic = time.perf_counter()
    try:
        res = run_case(case, progress=progress, keep_plans=keep_log)
    except Exception as exc:  # the runner's boundary: record, never drop
        return CaseResult(case, failure_row(case, _short(f"{type(exc).__name__}: {exc}", 400),
                                            time.perf_counter() - tic))
    if not keep_log:
        res.log = None
    if not keep_scenario:
        res._scenario = None
    return res


def write_case(outdir, result: CaseResult, plot: bool = True) -> None:
    """Write ``log.csv``, ``summary.json`` and (with matplotlib, for a run that finished) ``trajectory.png``."""
    out = Path(outdir)
    header, rows = result.step_log
    if header:
        atomic_write_csv(out / "log.csv", header, rows)
    atomic_write_json(out / "summary.json", result.summary)
    if plot and result.ok and result.log is not None:
        from .plots import plot_case

        atomic_savefig(plot_case(result), out / "trajectory.png")


# ----------------------------------------------------------------------------- executors
class _Inline:
    """Runs in this process (``jobs = 1``): results in case order, with progress on a terminal."""

    def __init__(self, keep_log: bool):
        self.keep_log = keep_log

    def map(self, cases):
        for c in cases:
            yield c, run_guarded(c, self.keep_log, progress=True, keep_scenario=self.keep_log)

    def close(self):
        pass


class _Pool:
    """A :class:`concurrent.futures.Executor` (process pool or Dask's): results as they finish."""

    def __init__(self, executor: Executor, keep_log: bool, owner=None):
        self.executor = executor
        self.keep_log = keep_log
        self.owner = owner

    def map(self, cases):
        futures = {self.executor.submit(run_guarded, c, self.keep_log): c for c in cases}
        try:
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except Exception as exc:  # the executor itself failed (a worker died): not a result
                    c = futures[fut]
                    raise SQPBMPCError(f"the executor failed on {c.config} of {c.case_id}: "
                                       f"{type(exc).__name__}: {exc}; rerun to resume") from exc
                yield futures[fut], result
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


def _executor(jobs: int, dask_scheduler: str | None, keep_log: bool):
    if dask_scheduler:
        try:
            from distributed import Client
        except ImportError as exc:
            raise SQPBMPCError("--dask-scheduler needs dask's distributed: pip install 'sqpbmpc[dask]'") from exc
        try:
            client = Client(dask_scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise SQPBMPCError(f"cannot reach the Dask scheduler at {dask_scheduler}: {exc}") from exc
        return _Pool(client.get_executor(pure=False), keep_log, owner=client), f"Dask scheduler {dask_scheduler}"
    if jobs <= 1:
        return _Inline(keep_log), "this process"
    return _Pool(ProcessPoolExecutor(max_workers=jobs), keep_log), f"{jobs} local processes"


# ----------------------------------------------------------------------------- many cases
def step_log_path(outdir, case_or_row) -> Path:
    """Where a comparison keeps the step log of a case: ``OUT/logs/CASE/METHOD__BACKEND__PROFILE.csv``."""
    from .cases import _slug

    case_id, method, backend, profile = case_or_row.key
    return Path(outdir) / "logs" / _slug(case_id) / f"{_slug(method)}__{_slug(backend)}__{_slug(profile)}.csv"


@dataclass
class Sweep:
    """What :func:`run_cases` did.

    Attributes
    ----------
    rows : list of ResultRow
        The rows of the cases asked for, in their order (finished now or earlier).
    results : list of CaseResult
        The cases run now, in the order of the cases.
    ran, skipped : int
        Cases run now; cases found finished in ``results.csv`` and not run again.
    executor : str
        Where the cases ran.
    wall_time_s : float
        Wall time of the runs.
    """

    rows: list
    results: list
    ran: int
    skipped: int
    executor: str
    wall_time_s: float


def run_cases(cases: Sequence[Case], results_path=None, *, force: bool = False, retry_failed: bool = False,
              jobs: int = 1, dask_scheduler: str | None = None, keep_logs: bool = False, step_logs=None,
              require_step_logs: bool = False, echo: Callable[[str], None] = print,
              on_result: Callable[[ResultRow], None] | None = None) -> Sweep:
    """Run cases through an executor, resuming and recording every outcome.

    Parameters
    ----------
    cases : sequence of Case
        The cases (their keys must be distinct).
    results_path : path, optional
        ``results.csv``: rows already there are not run again (unless ``force``,
        or ``retry_failed`` for failed rows), and the file is rewritten
        atomically after every finished case, with every row it held.
    force : bool
        Forget the rows of ``results_path``: run every case.
    retry_failed : bool
        Run again the cases recorded as failed.
    jobs : int
        Local processes (1: this process).
    dask_scheduler : str, optional
        Address of a Dask scheduler; the cases go to its workers instead.
    keep_logs : bool
        Keep every case's closed-loop log in :attr:`Sweep.results` (for figures).
    step_logs : path, optional
        Write each finished case's step log under this folder (:func:`step_log_path`).
    require_step_logs : bool
        The report is made from the step logs: a finished row whose step log is missing (a
        results table kept without its ``logs/``) is run again instead of resumed.
    echo : callable
        Where progress lines go.
    on_result : callable, optional
        Called with every new row after it is written.

    Raises
    ------
    InvalidArgumentError
        For an invalid ``jobs`` or repeated cases.
    ResultsSchemaError
        If ``results_path`` holds a table that is not a results table.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs < 1:
        raise InvalidArgumentError(f"jobs must be a positive integer, got {jobs!r}")
    cases = list(cases)
    keys = [c.key for c in cases]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise InvalidArgumentError(f"cases repeated: {dup}")
    path = Path(results_path) if results_path is not None else None
    rows: dict = {}
    if path is not None and path.exists() and not force:
        rows = {r.key: r for r in read_results(path)}
    unlogged = {c.key for c in cases if require_step_logs and step_logs is not None and c.key in rows
                and rows[c.key].ok and not step_log_path(step_logs, c).is_file()}
    todo = [c for c in cases if c.key not in rows or (retry_failed and not rows[c.key].ok) or c.key in unlogged]
    skipped = len(cases) - len(todo)
    if skipped or unlogged:
        echo(f"resuming {path}: {skipped} of {len(cases)} runs already finished"
             + (f"; {len(unlogged)} finished runs without their step logs are run again" if unlogged else ""))
    order = {k: i for i, k in enumerate(keys)}
    done: dict = {}
    tic = time.perf_counter()
    runner, where = _executor(int(jobs), dask_scheduler, keep_logs)
    try:
        for case, res in runner.map(todo):
            header, log_rows = res.step_log
            if step_logs is not None and log_rows:
                atomic_write_csv(step_log_path(step_logs, case), header, log_rows)
            rows[case.key] = res.row
            done[case.key] = res
            if path is not None:
                ordered = _ordered(rows, order)
                update_relative_columns(ordered)
                write_results(path, ordered)
            r = res.row
            detail = (f"median step {1e3 * r.step_time_median_s:.1f} ms, cost {r.closed_loop_cost:.4g}"
                      if r.ok else f"FAILED: {r.failure_reason}")
            echo(f"[{skipped + len(done)}/{len(cases)}] {r.case_id} {r.config}: {detail}")
            if on_result is not None:
                on_result(r)
    finally:
        runner.close()
    wall = time.perf_counter() - tic
    mine = [rows[k] for k in keys]
    update_relative_columns(mine)
    results = [done[k] for k in keys if k in done]
    return Sweep(mine, results, len(done), skipped, where, wall)


def _ordered(rows: dict, order: dict) -> list:
    """The cases' rows in case order, then the other rows of the file in theirs."""
    return sorted(rows.values(), key=lambda r: order.get(r.key, len(order)))

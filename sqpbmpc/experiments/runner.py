"""One closed-loop case of a reference problem: run it, measure it, write its files."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..closedloop import ClosedLoopLog, simulate_closed_loop
from ..exceptions import InvalidArgumentError
from ..mpc import MPCController
from ..qp import DEFAULT_QP_SOLVER, resolve_backend
from ..options import SQPOptions
from .io import atomic_savefig, atomic_write_csv, atomic_write_json

__all__ = ["CaseSpec", "CaseResult", "run_case", "write_case", "build_scenario", "PROBLEMS", "ENV_NAMES",
           "DEFAULT_MPC_OPTIONS"]

PROBLEMS = ("orbit", "navigation")
ENV_NAMES = ("forest", "gap", "zigzag")

#: SQP settings of every MPC step in the experiments (a per-step iteration budget for real-time use).
DEFAULT_MPC_OPTIONS = SQPOptions.for_mpc()


@dataclass(frozen=True)
class CaseSpec:
    """One closed-loop run of a reference problem.

    Attributes
    ----------
    problem : str
        ``"orbit"`` or ``"navigation"``.
    env : str or None
        Navigation environment (``None`` for the orbit).
    switches : int
        ``N``.
    qp_solver : str
        QP backend.
    overrides : dict
        Settings passed to the problem builder (e.g. ``{"rho_r": 0.0}``).
    options : SQPOptions
        SQP settings of every MPC step.
    duration : float or None
        Length of the closed loop in seconds; ``None`` keeps the scenario's own
        (shorter runs for quick comparisons).
    """

    problem: str
    env: str | None = None
    switches: int = 2
    qp_solver: str = DEFAULT_QP_SOLVER
    overrides: dict = field(default_factory=dict)
    options: SQPOptions = DEFAULT_MPC_OPTIONS
    duration: float | None = None

    def __post_init__(self):
        if self.problem not in PROBLEMS:
            raise InvalidArgumentError(f"unknown problem {self.problem!r}; choose from {', '.join(PROBLEMS)}")
        if self.problem == "navigation":
            env = self.env or "forest"
            if env not in ENV_NAMES:
                raise InvalidArgumentError(f"unknown environment {env!r}; choose from {', '.join(ENV_NAMES)}")
            object.__setattr__(self, "env", env)
        elif self.env is not None:
            raise InvalidArgumentError("--env applies to the navigation problem only")
        if isinstance(self.switches, bool) or not isinstance(self.switches, (int, np.integer)) or self.switches < 0:
            raise InvalidArgumentError(f"switches must be a non-negative integer, got {self.switches!r}")
        resolve_backend(self.qp_solver)
        if self.duration is not None:
            d = self.duration
            if isinstance(d, bool) or not isinstance(d, (int, float, np.integer, np.floating)) or not d > 0:
                raise InvalidArgumentError(f"duration must be a positive number of seconds, got {d!r}")
            object.__setattr__(self, "duration", float(d))

    @property
    def key(self) -> str:
        """A file-system friendly name of the case."""
        parts = [self.problem] + ([self.env] if self.env else []) + [f"N{self.switches}", self.qp_solver]
        parts += [f"{k}{v:g}" if isinstance(v, (int, float)) else f"{k}{v}" for k, v in sorted(self.overrides.items())]
        if self.duration is not None:
            parts.append(f"d{self.duration:g}")
        return "_".join(parts)


@dataclass
class CaseResult:
    """A finished case: its summary (the ``summary.json`` content), log and scenario."""

    spec: CaseSpec
    summary: dict
    log: ClosedLoopLog
    scenario: Any


def build_scenario(spec: CaseSpec):
    """The reference scenario of a case."""
    from sqpbmpc.problems import navigation_problem, orbit_problem

    if spec.problem == "orbit":
        return orbit_problem(spec.switches, **spec.overrides)
    return navigation_problem(spec.env, spec.switches, **spec.overrides)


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


def run_case(spec: CaseSpec, progress: bool | Callable[[int, int], None] = True,
             controller: Callable[[Any], MPCController] | None = None) -> CaseResult:
    """Run a closed loop and measure it.

    Parameters
    ----------
    spec : CaseSpec
        The case.
    progress : bool or callable
        ``True`` shows progress on a terminal; a callable receives ``(step, total)``.
    controller : callable, optional
        ``controller(scenario) -> MPCController``: the controller to run (any
        subclass with the same ``step``, e.g. another outer method). Default: an
        :class:`~sqpbmpc.MPCController` with ``spec.qp_solver`` and ``spec.options``.

    Returns
    -------
    CaseResult
        With ``summary`` holding the fields of ``summary.json`` (see the docs):
        ``problem``, ``env``, ``switches``, ``qp_solver``, ``closed_loop_cost``,
        ``success``, ``collision``, ``steps``, ``solve_time_median_s``,
        ``solve_time_p90_s``, ``sqp_iters_median``, ``max_constraint_violation``,
        and for the orbit ``final_radius_error`` and ``final_speed_error``.
    """
    sc = build_scenario(spec)
    if controller is None:
        ctl = MPCController(sc.problem, sc.dt, qp_solver=spec.qp_solver, options=spec.options, theta0=sc.theta0,
                            env_filter=sc.env_filter)
    else:
        ctl = controller(sc)
    prog = _terminal_progress(spec.key) if progress is True else (progress or None)
    stop = None
    if sc.name == "navigation":
        goal = np.asarray(sc.params["goal"])
        tol = float(sc.params["goal_tolerance"])

        def stop(t, x):
            return bool(np.hypot(*(x[:2] - goal)) < tol)

    tic = time.perf_counter()
    duration = sc.duration if spec.duration is None else spec.duration
    log = simulate_closed_loop(ctl, sc.x0, 0.0, duration, sc.sense, sc.clearance, sc.robot_radius,
                               stop=stop, progress=prog)
    wall = time.perf_counter() - tic
    solve = log.column("solve_time")
    nit = log.column("nit")
    summary = dict(
        problem=spec.problem, env=spec.env, switches=spec.switches, qp_solver=spec.qp_solver,
        overrides=dict(spec.overrides), closed_loop_cost=float(log.closed_loop_cost),
        steps=len(log.rows), solve_time_median_s=float(np.median(solve)),
        solve_time_p90_s=float(np.percentile(solve, 90)), solve_time_max_s=float(solve.max()),
        sqp_iters_median=float(np.median(nit)), sqp_iters_max=int(nit.max()),
        sqp_converged_fraction=float(np.mean(np.isin(log.column("status"), (0, 1, 7)))),
        failed_steps=int(np.sum(~log.column("ok"))),
        max_constraint_violation=float(log.max_constraint_violation),
        max_qp_violation=float(log.column("qp_violation").max()),
        qp_failures=int(log.column("qp_failures").sum()),
        collision=bool(log.collision), wall_time_s=wall,
        step_status_counts={k: int(v) for k, v in zip(*np.unique(log.column("step_status"), return_counts=True))},
        held_steps=int(np.sum(log.column("step_status") == "held")),
    )
    if sc.name == "orbit":
        summary.update(_orbit_metrics(sc, log))
    else:
        goal = np.asarray(sc.params["goal"])
        dist = float(np.hypot(*(log.x[-1, :2] - goal)))
        reached = bool(log.stopped_early)
        summary.update(success=reached and not log.collision, reached_goal=reached,
                       time_to_goal_s=float(log.t[-1]) if reached else None, final_goal_distance=dist,
                       min_clearance=float(log.min_clearance))
    return CaseResult(spec, summary, log, sc)


def _orbit_metrics(sc, log: ClosedLoopLog) -> dict:
    """Radius and speed errors over the last 5 s of the run (on the fine trajectory)."""
    c = np.asarray(sc.params["center"], dtype=float)
    r_d, v_star = float(sc.params["r_d"]), float(sc.params["v_star"])
    window = log.t >= log.t[-1] - 5.0 - 1e-9
    radius = np.hypot(log.x[window, 0] - c[0], log.x[window, 1] - c[1])
    idx = np.nonzero(window)[0]
    speed = np.array([sc.controls(log.x[j], log.rows[log.sample_step[j]]["theta"])[0] for j in idx])
    r_err = float(np.max(np.abs(radius - r_d)))
    v_err = float(np.max(np.abs(speed - v_star)))
    mean_r = float(np.mean(radius))
    return dict(success=bool(r_err <= 0.1 and v_err <= 0.1), final_radius_error=r_err,
                final_speed_error=v_err, final_mean_radius=mean_r, v_star=v_star)


def write_case(outdir, result: CaseResult, plot: bool = True) -> None:
    """Write ``log.csv``, ``summary.json`` and (with matplotlib) ``trajectory.png``."""
    out = Path(outdir)
    log = result.log
    P = result.scenario.problem
    n_th = [len(th) for th in P.layout.unpack_theta(np.zeros(P.layout.n_theta))]
    header = ["step", "t", "x1", "x2", "x3", "behavior"]
    header += [f"theta_{k}" for k in range(max(n_th, default=0))]
    header += [f"tau_{i + 1}" for i in range(P.n_switches)]
    header += ["predicted_cost", "sqp_iters", "nfev", "njev", "solve_time_s", "status", "ok", "kkt_residual",
               "qp_violation", "plan_violation", "clearance", "step_status", "faults"]
    rows = []
    for r in log.rows:
        th = list(r["theta"]) + [""] * (max(n_th, default=0) - len(r["theta"]))
        rows.append([r["step"], f"{r['t']:.6f}", *(f"{v:.10g}" for v in r["x"]), r["behavior"], *th,
                     *(f"{v:.10g}" for v in r["tau"]), f"{r['predicted_cost']:.10g}", r["nit"], r["nfev"],
                     r["njev"], f"{r['solve_time']:.6g}", r["status"], int(r["ok"]), f"{r['kkt_residual']:.3e}",
                     f"{r['qp_violation']:.3e}", f"{r['plan_violation']:.3e}", f"{r['clearance']:.6g}",
                     r["step_status"], r["faults"]])
    atomic_write_csv(out / "log.csv", header, rows)
    atomic_write_json(out / "summary.json", result.summary)
    if plot:
        from .plots import plot_case

        atomic_savefig(plot_case(result), out / "trajectory.png")


"""``sqpbmpc experiment constrained``: the unconstrained baseline against hard-constraint variants.

On both reference problems, each variant adds constraints to the same
problem (:meth:`~sqpbmpc.SwitchedProblem.with_constraints`) and runs the same
closed loop; the report compares closed-loop cost, success, collisions,
clearance, constraint violation, SQP iterations and time per step.
"""

from __future__ import annotations

import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..constraints import TerminalConstraint, dwell_time, rate_limit
from ..mpc import MPCController
from ..qp import DEFAULT_QP_SOLVER
from .io import atomic_savefig, atomic_write_csv, atomic_write_json, atomic_write_text, prepare_output_dir
from .runner import ENV_NAMES, CaseSpec, run_case

__all__ = ["Variant", "variants", "run_constrained", "CLEARANCE_MARGIN"]

#: Hard clearance between the robot's centre and the sensed surface (m): the
#: robot radius (0.2) plus 0.25 m.
CLEARANCE_MARGIN = 0.45


@dataclass(frozen=True)
class Variant:
    """A named set of constraints (built per scenario) and problem-setting overrides."""

    name: str
    description: str
    build: Callable = field(default=lambda sc: ())
    overrides: dict = field(default_factory=dict)


def _orbit_terminal(sc):
    c = np.asarray(sc.params["center"], dtype=float)
    r_d = float(sc.params["r_d"])
    tol = 0.05

    def g(x, env):
        return np.array([(np.hypot(*(x[:2] - c)) - r_d) ** 2 - tol**2])

    def grad(x, env):
        d = x[:2] - c
        rho = max(np.hypot(*d), 1e-12)
        out = np.zeros((1, x.shape[0]))
        out[0, :2] = 2.0 * (rho - r_d) * d / rho
        return out

    return (TerminalConstraint(g, grad, name="end within 0.05 m of the orbit"),)


def _clearance(sc):
    from sqpbmpc.problems.navigation import clearance_constraint

    return (clearance_constraint(CLEARANCE_MARGIN),)


def _tight_orbit_bounds(sc):
    from ..constraints import LinearConstraint

    P = sc.problem
    lay = P.layout
    rows, lo, hi = [], [], []
    for i in range(lay.n_intervals):  # g_s <= 1.5 on every interval
        r = np.zeros(lay.size)
        r[lay.offsets[i]] = 1.0
        rows.append(r)
        lo.append(-np.inf)
        hi.append(1.5)
    return (LinearConstraint(np.array(rows), lo, hi, name="g_s <= 1.5"),)


def _tight_nav_bounds(sc):
    from ..constraints import LinearConstraint

    lay = sc.problem.layout
    A = np.zeros((lay.n_intervals, lay.size))
    for i in range(lay.n_intervals):
        A[i, lay.offsets[i]] = 1.0
    return (LinearConstraint(A, np.full(lay.n_intervals, -np.inf), np.full(lay.n_intervals, 1.0), name="v <= 1"),)


def variants(problem: str) -> list[Variant]:
    """The variants compared on a problem (the first is the baseline)."""
    base = Variant("baseline", "the paper's formulation: everything through costs")
    dwell = Variant("dwell time", "every interval lasts at least 0.5 s", lambda sc: (dwell_time(0.5),))
    if problem == "orbit":
        return [base, dwell,
                Variant("rate limits", "|change| of w_orb and r between behaviors <= 0.5",
                        lambda sc: (rate_limit(2, 0.5), rate_limit(3, 0.5))),
                Variant("tighter bounds", "g_s <= 1.5 (instead of 3)", _tight_orbit_bounds),
                Variant("goal region", "terminal constraint: plan ends within 0.05 m of the orbit", _orbit_terminal)]
    return [base, dwell,
            Variant("rate limits", "|change of w| between arcs <= 1 rad/s", lambda sc: (rate_limit(1, 1.0),)),
            Variant("tighter bounds", "v <= 1 m/s (instead of 1.5)", _tight_nav_bounds),
            Variant("clearance + cost", f"hard clearance {CLEARANCE_MARGIN} m beside the obstacle cost", _clearance),
            Variant("clearance only", f"hard clearance {CLEARANCE_MARGIN} m in place of the obstacle cost "
                    "(rho3 = 0)", _clearance, {"rho3": 0.0})]


def _cases(quick: bool):
    Ns = (2,) if quick else (1, 2, 3)
    out = [("orbit", None, n) for n in Ns]
    out += [("navigation", env, n) for env in ENV_NAMES for n in Ns]
    return out


def _min_sensed_distance(sc, log) -> float:
    """Smallest distance from the robot to the surface its scan sees, over the steps."""
    from sqpbmpc.problems.navigation import scan_segments

    best = np.inf
    for r in log.rows:
        pts = sc.sense(r["x"])
        if len(pts):
            a, b = scan_segments(pts)
            ab = b - a
            L2 = np.einsum("ij,ij->i", ab, ab)
            t = np.clip(np.where(L2 > 0, np.einsum("ij,ij->i", r["x"][:2] - a, ab) / np.where(L2 > 0, L2, 1), 0), 0, 1)
            q = a + t[:, None] * ab
            best = min(best, float(np.min(np.hypot(*(r["x"][:2] - q).T))))
    return best


COLUMNS = ("problem", "env", "switches", "variant", "closed_loop_cost", "cost_vs_baseline", "success", "collision",
           "min_clearance_m", "min_sensed_distance_m", "max_nonlinear_violation", "max_plan_violation",
           "sqp_iters_median", "step_median_ms", "step_p90_ms", "steps")


def run_constrained(out="constrained", quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER,
                    force: bool = False, echo=print) -> list[dict]:
    """Run every variant on every case and write ``report.md``, ``results.csv`` and figures.

    Returns
    -------
    list of dict
        One row per (case, variant), with the columns of ``results.csv``.
    """
    outdir = prepare_output_dir(out, force=force, marker="report.md")
    rows, logs = [], {}
    tic = time.perf_counter()
    cases = _cases(quick)
    for k, (prob, env, n) in enumerate(cases):
        base_cost = None
        for var in variants(prob):
            echo(f"[{k + 1}/{len(cases)}] {prob} {env or ''} N={n}: {var.name}")
            duration = 10.0 if (quick and prob == "orbit") else None
            spec = CaseSpec(prob, env, n, qp_solver, dict(var.overrides), duration=duration)

            def controller(sc, var=var):
                P = sc.problem.with_constraints(*var.build(sc))
                return MPCController(P, sc.dt, qp_solver=qp_solver, theta0=sc.theta0)

            res = run_case(spec, progress=True, controller=controller)
            s, log = res.summary, res.log
            if base_cost is None:
                base_cost = s["closed_loop_cost"]
            step = log.column("solve_time")
            row = dict(problem=prob, env=env or "", switches=n, variant=var.name,
                       closed_loop_cost=s["closed_loop_cost"], cost_vs_baseline=s["closed_loop_cost"] / base_cost,
                       success=bool(s["success"]), collision=bool(s["collision"]),
                       min_clearance_m=float(log.min_clearance) if prob == "navigation" else float("nan"),
                       min_sensed_distance_m=_min_sensed_distance(res.scenario, log) if prob == "navigation"
                       else float("nan"),
                       max_nonlinear_violation=float(log.column("constraint_violation").max()),
                       max_plan_violation=float(log.max_constraint_violation),
                       sqp_iters_median=float(np.median(log.column("nit"))),
                       step_median_ms=1e3 * float(np.median(step)), step_p90_ms=1e3 * float(np.percentile(step, 90)),
                       steps=len(log.rows))
            rows.append(row)
            logs[(prob, env, n, var.name)] = log
    wall = time.perf_counter() - tic
    atomic_write_csv(outdir / "results.csv", COLUMNS, [[r[c] for c in COLUMNS] for r in rows])
    atomic_write_json(outdir / "results.json", dict(version=__version__, quick=quick, qp_solver=qp_solver,
                                                    wall_time_s=wall, rows=rows))
    figs = _figures(outdir, logs)
    atomic_write_text(outdir / "report.md", _report(rows, figs, quick, qp_solver, wall))
    return rows


def _figures(outdir: Path, logs) -> list[str]:
    from .plots import draw_environment, figure

    names = []
    keys = sorted({(p, e, n) for (p, e, n, _) in logs}, key=str)
    for p, e, n in keys:
        if n != 2:
            continue
        fig, axes = figure(size=(6, 5))
        ax = axes[0, 0]
        if p == "navigation":
            draw_environment(ax, e)
        else:
            ang = np.linspace(0, 2 * np.pi, 200)
            ax.plot(2 * np.cos(ang), 2 * np.sin(ang), "k--", lw=1)
            ax.set_aspect("equal")
        for (pp, ee, nn, var), log in logs.items():
            if (pp, ee, nn) == (p, e, n):
                ax.plot(log.x[:, 0], log.x[:, 1], lw=1.5, label=var)
        ax.legend(fontsize=7)
        ax.set_title(f"{p} {e or ''} N = {n}: trajectories per variant", fontsize=10)
        name = f"trajectories_{p}{'_' + e if e else ''}_N{n}.png"
        atomic_savefig(fig, outdir / name)
        names.append(name)
    return names


def _f(v, spec=".3f"):
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "-" if np.isnan(v) else format(v, spec)
    return str(v)


def _report(rows, figs, quick, qp_solver, wall) -> str:
    L = ["# Constrained variants", "",
         f"sqpbmpc {__version__}, Python {sys.version.split()[0]}, {platform.platform()}; QP backend `{qp_solver}`; "
         f"{'quick' if quick else 'full'} run in {wall:.0f} s. Produced by `sqpbmpc experiment constrained"
         f"{' --quick' if quick else ''}`; every number comes from this run (`results.csv`).", "",
         "Variants:", ""]
    seen = set()
    for prob in ("orbit", "navigation"):
        for v in variants(prob):
            if (prob, v.name) not in seen:
                seen.add((prob, v.name))
                L.append(f"- {prob}, **{v.name}**: {v.description}")
    L += ["", "Linear constraints (dwell time, rate limits, bounds) hold exactly at every step "
          "(`max plan violation` is the largest violation of order and bounds by any plan; 0 when exact). "
          "Nonlinear ones are linearized in an elastic QP; `max nonlinear violation` is the largest violation "
          "left in any step's plan. `min sensed distance` is the robot's smallest distance, over the steps, to "
          "the surface its own scan saw (what the clearance constraint constrains); `min clearance` is to the "
          "true obstacles.", ""]
    head = ["case", "variant", "closed-loop cost", "vs baseline", "success", "collision", "min clearance (m)",
            "min sensed distance (m)", "max nonlinear violation", "max plan violation", "median iters",
            "median step (ms)", "p90 step (ms)"]
    L += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        case = f"{r['problem']} {r['env']} N={r['switches']}".replace("  ", " ")
        L.append("| " + " | ".join([case, r["variant"], _f(r["closed_loop_cost"]), _f(r["cost_vs_baseline"]),
                                    _f(r["success"]), _f(r["collision"]), _f(r["min_clearance_m"]),
                                    _f(r["min_sensed_distance_m"]), _f(r["max_nonlinear_violation"], ".2e"),
                                    _f(r["max_plan_violation"], ".1e"), _f(r["sqp_iters_median"], ".0f"),
                                    _f(r["step_median_ms"], ".1f"), _f(r["step_p90_ms"], ".1f")]) + " |")
    for vname in ("clearance + cost", "clearance only"):
        clr = [r for r in rows if r["variant"] == vname]
        if not clr:
            continue
        worst = min(r["min_sensed_distance_m"] for r in clr)
        kept = worst >= CLEARANCE_MARGIN - 1e-3
        L += ["", f"Hard clearance {CLEARANCE_MARGIN} m, **{vname}**: smallest sensed distance over its "
              f"{len(clr)} runs {worst:.3f} m, so the margin is {'kept in every run' if kept else '**not kept**'}"
              f"; collisions in {sum(r['collision'] for r in clr)} of {len(clr)} runs; largest violation left "
              f"in a plan {max(r['max_nonlinear_violation'] for r in clr):.2e}."
              + ("" if kept else " Without the obstacle cost the plans run into states from which the "
                 "linearized clearance cannot be met within one control period (the elastic QP then reports "
                 "the violation and the controller keeps going).")]
    for f in figs:
        L += ["", f"![{f}]({f})"]
    return "\n".join(L) + "\n"

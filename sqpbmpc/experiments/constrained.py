"""``sqpbmpc experiment constrained``: the unconstrained baseline against hard-constraint variants.

On both reference problems, each variant (:mod:`sqpbmpc.experiments.variants`)
adds constraints to the same problem
(:meth:`~sqpbmpc.SwitchedProblem.with_constraints`) and runs the same closed
loop, one :class:`~sqpbmpc.experiments.cases.Case` each, through the one
runner into the one results table (``results.csv``; ``results.json`` holds
the same rows); the report compares closed-loop cost (against the
baseline: ``cost_vs_baseline``), the median step time (against the
baseline's: :func:`step_vs_baseline`), success, collisions, clearance, constraint
violation (left by the SQP, and of the applied plans), the steps that applied
a fallback in place of a plan violating the nonlinear constraints (the
scenario's safe plan, the previous plan, or a flagged violating plan when
neither meets them: :attr:`MPCStep.safe <sqpbmpc.MPCStep.safe>`), SQP
iterations and time per step. CasADi + IPOPT
(:mod:`sqpbmpc.experiments.casadi_baseline`, with the same constraints)
runs beside the SQP, with the same controller, fallbacks and measures, on
the variants with nonlinear constraints (quick) or on every variant (full),
and the report puts the two side by side. One run's convergence and
clearance depend on its route, so the navigation variants with nonlinear
constraints also run from :data:`STARTS` starts per environment (the
nominal one and the perturbed starts of
:func:`~sqpbmpc.experiments.robustness.robustness_starts`), and the report
pools their steps (:func:`margin_steps`: the steps begun inside the
clearance margin, where the stop plan violates it, are counted apart). The
machine's speed drifts within a run, so the step time of each variant with
nonlinear constraints against its baseline's is measured once more side by
side (:func:`paired_step_ratios`). The figures need every run's trajectory,
so the experiment does not resume: it runs every case.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..qp import DEFAULT_QP_SOLVER
from .cases import DEFAULT_MPC_OPTIONS, ENV_NAMES, Case
from .io import atomic_savefig, atomic_write_json, prepare_output_dir
from .report import Report, fmt
from .runner import run_case, run_cases
from .variants import (
    BASELINE,
    CLEARANCE_MARGIN,
    Variant,  # noqa: F401 (re-exported: the variants were defined here)
    variants,
)

__all__ = ["constrained_cases", "run_constrained", "step_vs_baseline", "margin_steps", "paired_step_ratios",
           "COLUMNS", "STARTS", "PAIRED_REPEATS"]

#: The columns of ``results.csv`` that the report shows.
COLUMNS = ("problem", "env", "switches", "variant", "method", "closed_loop_cost", "cost_vs_baseline", "task_success",
           "collision", "min_clearance_m", "min_sensed_distance_m", "max_optimizer_violation",
           "max_nonlinear_violation", "safe_plan_steps", "previous_plan_steps", "violating_steps",
           "max_plan_violation", "iterations_median", "iterations_total", "converged_fraction",
           "step_time_median_s", "step_time_p90_s", "steps")

#: Starts per navigation environment of the variants with nonlinear constraints (the nominal one first).
STARTS = 8
#: Alternating runs of each variant with nonlinear constraints and of its baseline (:func:`paired_step_ratios`).
PAIRED_REPEATS = 3


def constrained_cases(quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER,
                      casadi: bool = False, starts: int = STARTS) -> list[Case]:
    """Every variant on every closed loop: N = 2 (quick, with a 10 s orbit loop) or N = 1, 2, 3.

    The controllers plan on the raw sensor scan (``sensor_filter=False``): the
    hard clearance is built from the scan's points as the sensor gives them.
    With ``casadi``, CasADi + IPOPT (``method="casadi-ipopt"``) runs the same
    closed loops too: the variants with nonlinear constraints when ``quick``
    (:attr:`Variant.nonlinear`), every variant otherwise. Then the SQP runs
    the navigation variants with nonlinear constraints (N = 2) from the
    ``starts - 1`` perturbed starts of
    :func:`~sqpbmpc.experiments.robustness.robustness_starts` (the ``x0``
    override).
    """
    from .robustness import robustness_starts

    Ns = (2,) if quick else (1, 2, 3)
    loops = [("orbit", None, n) for n in Ns] + [("navigation", env, n) for env in ENV_NAMES for n in Ns]
    methods = ("sqp", "casadi-ipopt") if casadi else ("sqp",)
    nominal = [Case(prob, env, n, qp_solver, duration=10.0 if (quick and prob == "orbit") else None,
                    variant=v.name, sensor_filter=False, method=m)
               for m in methods for prob, env, n in loops for v in variants(prob) if m == "sqp" or v.nonlinear
               or not quick]
    hard = [v.name for v in variants("navigation") if v.nonlinear]
    perturbed = [Case("navigation", env, 2, qp_solver, {"x0": x0}, variant=v, sensor_filter=False)
                 for env in ENV_NAMES for v in hard for x0 in robustness_starts(starts)[1:]]
    return nominal + perturbed


def paired_step_ratios(pairs, repeats: int = PAIRED_REPEATS, run: Callable[[Case], float] | None = None) -> dict:
    """The median step time of each case over its baseline's, measured side by side.

    On a shared machine the speed drifts within a run, by as much as the
    difference being measured: in one run of the quick experiment the orbit's
    "tighter bounds", with the baseline's very iterations, took 1.3 times its
    median step. So each pair's closed loops run alternately, the baseline
    first, ``repeats`` times, and the pair's ratio is the median over the
    repeats of the case's median step over the baseline's of the same repeat.

    Parameters
    ----------
    pairs : sequence of (Case, Case)
        ``(case, baseline)`` pairs.
    repeats : int
        Alternating runs of each.
    run : callable, optional
        ``run(case) -> seconds``, the median step time of one closed loop;
        default :func:`~sqpbmpc.experiments.runner.run_case`'s ``step_time_median_s``.

    Returns
    -------
    dict
        ``{case.case_id: {"ratio": median, "ratios": [one per repeat]}}``.
    """
    if run is None:
        def run(case: Case) -> float:
            return run_case(case, progress=False, keep_plans=False).row.step_time_median_s
    out = {}
    for case, base in pairs:
        ratios = []
        for _ in range(repeats):
            b = run(base)
            ratios.append(run(case) / b)
        out[case.case_id] = dict(ratio=float(np.median(ratios)), ratios=ratios)
    return out


def margin_steps(result) -> dict:
    r"""The steps of a navigation run with the hard clearance, split by where they began.

    A step begun closer than the margin :math:`m`
    (:data:`~sqpbmpc.experiments.variants.CLEARANCE_MARGIN`) to the surface of
    its own scan, :math:`d_k = \operatorname{dist}(p_k, S_k) < m`
    (:func:`~sqpbmpc.problems.navigation.surface_distance`), is one where the
    stop plan violates the clearance and a plan that meets it may not exist. It
    is *newly seen* if the scan of the step before put that surface outside the
    margin, :math:`\operatorname{dist}(p_k, S_{k-1}) \ge m`: the 16 rays had
    not shown it (a hit between two rays, or two hits newly joined into a
    segment), and the last plan, made with :math:`S_{k-1}`, could not avoid it.
    Of the others, a step whose predecessor began inside the margin too comes
    *after a step inside*; one whose last applied plan met the clearance at its
    grid nodes (``constraint_violation`` within the controller's tolerance)
    entered the margin *between the nodes*, where the plan is not checked (the
    path cuts a corner of the sensed surface between two nodes).

    Parameters
    ----------
    result : CaseResult
        A finished run, with its closed-loop log.

    Returns
    -------
    dict
        ``inside`` (steps begun inside the margin), of those ``newly_seen``,
        ``after_inside`` and ``between_nodes`` (the rest of ``inside`` is none
        of these), ``outside`` (the others), ``converged_outside`` (of those,
        the steps whose SQP met a convergence test), and the step closest
        to its sensed surface: ``closest_t``, ``closest_m`` (:math:`d_k`) and
        ``closest_previous_m`` (:math:`\operatorname{dist}(p_k, S_{k-1})`, ``inf``
        for the first step).
    """
    from sqpbmpc.problems.navigation import surface_distance

    from .runner import converged_steps

    sc = result.scenario
    rows = result.log.rows
    scans = [sc.sense(r["x"]) for r in rows]
    d = np.array([surface_distance(r["x"], s) for r, s in zip(rows, scans)])
    before = np.array([np.inf] + [surface_distance(r["x"], s) for r, s in zip(rows[1:], scans[:-1])])
    inside = d < CLEARANCE_MARGIN
    new = inside & (before >= CLEARANCE_MARGIN)
    after = inside & ~new & np.concatenate(([False], inside[:-1]))
    met = np.array([False] + [r["constraint_violation"] <= DEFAULT_MPC_OPTIONS.constraint_tol for r in rows[:-1]])
    between = inside & ~new & ~after & met
    conv = converged_steps(result.log)
    k = int(np.argmin(d))
    return dict(inside=int(inside.sum()), newly_seen=int(new.sum()), after_inside=int(after.sum()),
                between_nodes=int(between.sum()), outside=int((~inside).sum()),
                converged_outside=int(conv[~inside].sum()), closest_t=float(rows[k]["t"]), closest_m=float(d[k]),
                closest_previous_m=float(before[k]))


def run_constrained(out="constrained", quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER,
                    force: bool = False, echo=print, jobs: int = 1, casadi: bool | None = None) -> list[dict]:
    """Run every variant on every case and write ``report.md``, ``results.csv``, ``results.json`` and figures.

    Parameters
    ----------
    out : path
        Output folder (refused if it already holds a report, unless ``force``).
    quick : bool
        The short version (:func:`constrained_cases`).
    qp_solver : str
        QP backend of every MPC step.
    force : bool
        Overwrite an earlier report in ``out``.
    echo : callable
        Where progress lines go.
    jobs : int
        Closed loops run in parallel processes.
    casadi : bool or None
        Run CasADi + IPOPT beside the SQP; ``None``: when casadi is installed
        (the report says when it is not).

    Returns
    -------
    list of dict
        One row per (case, variant, method), with every column of ``results.csv``.
    """
    from .casadi_baseline import casadi_available

    casadi = casadi_available() if casadi is None else bool(casadi)
    outdir = prepare_output_dir(out, force=force, marker="report.md")
    cases = constrained_cases(quick, qp_solver, casadi)
    sweep = run_cases(cases, outdir / "results.csv", force=True, jobs=jobs, keep_logs=True, echo=echo)
    rows = [r.as_dict() for r in sweep.rows]
    nonlinear = {v.name for v in variants("navigation") if v.nonlinear}
    nonlinear_all = nonlinear | {v.name for v in variants("orbit") if v.nonlinear}
    margins = {r.case.case_id: margin_steps(r) for r in sweep.results
               if r.ok and r.case.problem == "navigation" and r.case.variant in nonlinear and r.case.method == "sqp"}
    sqp = {(c.problem, c.env, c.switches, c.variant): c for c in cases if c.method == "sqp" and not c.overrides}
    pairs = [(c, sqp[k[:3] + (BASELINE,)]) for k, c in sqp.items()
             if k[3] in nonlinear_all and k[:3] + (BASELINE,) in sqp]
    echo(f"timing {len(pairs)} variants against their baselines side by side ({PAIRED_REPEATS} runs each)")
    paired = paired_step_ratios(pairs)
    atomic_write_json(outdir / "results.json", dict(version=__version__, quick=quick, qp_solver=qp_solver,
                                                    casadi=casadi, wall_time_s=sweep.wall_time_s, rows=rows,
                                                    margin_steps=margins, paired_step_ratios=paired))
    figs = _figures(outdir, [r for r in sweep.results if r.ok and not r.case.overrides])
    _report(sweep.rows, figs, quick, qp_solver, sweep.wall_time_s, casadi, margins, paired).write(
        outdir / "report.md")
    return rows


def _figures(outdir: Path, results) -> list[str]:
    from .plots import draw_environment, figure, matplotlib_available

    if not matplotlib_available():  # matplotlib is the optional 'plot' extra
        return []
    names = []
    loops = dict.fromkeys((r.case.problem, r.case.env, r.case.switches) for r in results if r.case.switches == 2)
    for p, e, n in sorted(loops, key=str):
        fig, axes = figure(size=(6, 5))
        ax = axes[0, 0]
        if p == "navigation":
            draw_environment(ax, e)
        else:
            ang = np.linspace(0, 2 * np.pi, 200)
            ax.plot(2 * np.cos(ang), 2 * np.sin(ang), "k--", lw=1)
            ax.set_aspect("equal")
        colors: dict = {}
        for r in results:
            if (r.case.problem, r.case.env, r.case.switches) == (p, e, n):
                sqp = r.case.method == "sqp"
                line, = ax.plot(r.log.x[:, 0], r.log.x[:, 1], lw=1.5 if sqp else 1.0, ls="-" if sqp else "--",
                                color=colors.get(r.case.variant),
                                label=r.case.variant + ("" if sqp else " (IPOPT)"))
                colors.setdefault(r.case.variant, line.get_color())
        ax.legend(fontsize=7)
        ax.set_title(f"{p} {e or ''} N = {n}: trajectories per variant (dashed: IPOPT)", fontsize=10)
        name = f"trajectories_{p}{'_' + e if e else ''}_N{n}.png"
        atomic_savefig(fig, outdir / name)
        names.append(name)
    return names


def step_vs_baseline(rows) -> dict:
    """Each finished row's median step time over that of the baseline variant of its closed loop, by ``row.key``.

    ``nan`` where the closed loop has no finished baseline run.
    """
    base = {r.loop_key: r.step_time_median_s for r in rows if r.ok and r.variant == BASELINE}
    return {r.key: (r.step_time_median_s / base[r.loop_key] if r.ok and base.get(r.loop_key, 0.0) > 0.0
                    else float("nan")) for r in rows}


def _report(rows, figs, quick, qp_solver, wall, casadi: bool | None = None, margins: dict | None = None,
            paired: dict | None = None) -> Report:
    R = Report("Constrained variants")
    failed = [r for r in rows if not r.ok]
    ipopt = [r for r in rows if r.method == "casadi-ipopt"]
    starts = [r for r in rows if r.method == "sqp"]
    rows = [r for r in starts if not r.overrides]  # the nominal starts; every start in the section on starts
    R.paragraph(f"sqpbmpc {__version__}, Python {sys.version.split()[0]}, {platform.platform()}; QP backend "
                f"`{qp_solver}`; {'quick' if quick else 'full'} run in {fmt(wall, '.0f')} s"
                + (f" ({len(failed)} of {len(rows) + len(ipopt)} runs failed)" if failed else "")
                + f". Produced by `sqpbmpc experiment constrained{' --quick' if quick else ''}`; every number "
                "comes from this run (`results.csv`).")
    R.paragraph("Variants:")
    R.bullets([f"{prob}, **{v.name}**: {v.description}" for prob in ("orbit", "navigation") for v in variants(prob)])
    R.paragraph("Linear constraints (dwell time, rate limits, bounds) hold exactly at every step "
                "(`max plan violation` is the largest violation of order and bounds by any plan; 0 when exact). "
                "Nonlinear ones are linearized in an elastic QP; `SQP violation` is the largest violation left in "
                "a plan the SQP returned, of the constraints as the SQP sees them (the hard clearance as its KS "
                "aggregate over the plan's nodes, which overstates the largest node value by up to log K / rho). "
                "The controller applies no such plan silently: it checks the constraints themselves at every "
                "node, and where a plan violates them by more than `constraint_tol` ("
                f"{DEFAULT_MPC_OPTIONS.constraint_tol:g}) it applies the scenario's safe plan if that meets "
                "them (navigation: stop; `safe plan` counts those steps), else the previous plan, shifted, if it "
                "does (`previous`), else the least-violating of these, flagged (`violating`); `applied "
                "violation` is the largest violation of an applied plan, at its nodes. `min sensed distance` "
                "is the robot's smallest distance, over the steps, to the surface its own scan saw (what the clearance "
                "constraint constrains); `min clearance` is to the true obstacles. `converged` is the fraction "
                "of steps whose SQP met a convergence test within the step's iteration budget "
                f"({DEFAULT_MPC_OPTIONS.iteration_budget(False)} iterations, "
                f"{DEFAULT_MPC_OPTIONS.iteration_budget(True)} with nonlinear constraints: "
                "`SQPOptions.for_mpc`); `step vs baseline` is the median step time over "
                "that of the baseline variant of the same closed loop, measured in this run.")
    steps = step_vs_baseline(rows)
    R.table(["case", "variant", "closed-loop cost", "vs baseline", "success", "collision", "min clearance (m)",
             "min sensed distance (m)", "SQP violation", "applied violation", "safe plan", "previous",
             "violating", "max plan violation", "median iters", "total iters", "converged", "median step (ms)",
             "p90 step (ms)", "step vs baseline"],
            ([f"{r.problem} {r.env} N={r.switches}".replace("  ", " "), r.variant,
              fmt(r.closed_loop_cost, ".3f") if r.ok else "**failed**", fmt(r.cost_vs_baseline, ".3f"),
              r.task_success, r.collision, fmt(r.min_clearance_m, ".3f"), fmt(r.min_sensed_distance_m, ".3f"),
              fmt(r.max_optimizer_violation, ".2e"), fmt(r.max_nonlinear_violation, ".2e"), r.safe_plan_steps,
              r.previous_plan_steps, r.violating_steps, fmt(r.max_plan_violation, ".1e"),
              fmt(r.iterations_median, ".0f"), r.iterations_total, fmt(r.converged_fraction, ".0%"),
              fmt(1e3 * r.step_time_median_s, ".1f"), fmt(1e3 * r.step_time_p90_s, ".1f"),
              fmt(steps[r.key], ".2f") + "x"] for r in rows))
    nonlinear = {v.name for p in ("orbit", "navigation") for v in variants(p) if v.nonlinear}
    hard = [r for r in rows if r.ok and r.variant in nonlinear]
    paired = paired or {}
    sided = [(r, paired[r.case_id]) for r in hard if r.case_id in paired]
    if sided:
        R.paragraph(f"Median step with nonlinear constraints against the unconstrained baseline's, measured side "
                    f"by side (`paired_step_ratios`: each variant and its baseline run alternately "
                    f"{len(sided[0][1]['ratios'])} times; the median of the ratios, their range in "
                    "brackets; `step vs baseline` in the table is the one run's): "
                    + ", ".join(f"{r.env or r.problem} {r.variant} {fmt(p['ratio'], '.2f')}x "
                                f"({fmt(min(p['ratios']), '.2f')}-{fmt(max(p['ratios']), '.2f')})" for r, p in sided)
                    + f" (at most {fmt(max(p['ratio'] for _, p in sided), '.2f')}x).")
    for vname in ("clearance + cost", "clearance only"):
        clr = [r for r in rows if r.variant == vname and r.ok]
        if not clr:
            continue
        worst = min(r.min_sensed_distance_m for r in clr)
        kept = worst >= CLEARANCE_MARGIN - 1e-3
        R.paragraph(f"Hard clearance {CLEARANCE_MARGIN} m, **{vname}**: smallest sensed distance over its "
                    f"{len(clr)} runs {fmt(worst, '.3f')} m, so the margin is "
                    f"{'kept in every run' if kept else '**not kept**'}; collisions in "
                    f"{sum(r.collision for r in clr)} of {len(clr)} runs; largest violation left in a plan the "
                    f"SQP returned {fmt(max(r.max_optimizer_violation for r in clr), '.2e')}, in an applied plan "
                    f"{fmt(max(r.max_nonlinear_violation for r in clr), '.2e')}; steps that applied the safe plan "
                    f"(stop) {sum(r.safe_plan_steps for r in clr)}, the previous plan "
                    f"{sum(r.previous_plan_steps for r in clr)}, a flagged violating plan "
                    f"{sum(r.violating_steps for r in clr)}."
                    + ("" if kept else " The clearance holds against the scan a plan is made with: a surface the "
                       "scan shows only once the robot is within the margin (the end of a wall seen edge-on) is met "
                       "by a plan that moves away, or, where none is known to meet it, by a flagged step."))
    _starts_section(R, starts, margins or {})
    _ipopt_section(R, rows, ipopt, quick, casadi)
    if failed:
        R.heading("Failures")
        R.table(["case", "variant", "method", "reason"],
                ([r.case_id, r.variant, r.method, r.failure_reason] for r in failed))
    for f in figs:
        R.figure(f)
    return R


def _starts_section(R: Report, rows, margins: dict) -> None:
    """The navigation variants with nonlinear constraints over every start: the steps pooled per environment."""
    nonlinear = [v.name for v in variants("navigation") if v.nonlinear]
    groups = {(e, v): [r for r in rows if r.ok and r.problem == "navigation" and r.env == e and r.variant == v
                       and r.switches == 2] for e in ENV_NAMES for v in nonlinear}
    groups = {k: g for k, g in groups.items() if len(g) > 1}
    if not groups:
        return
    R.heading("Over several starts")
    R.paragraph("The navigation variants with nonlinear constraints (N = 2) from the nominal start and the "
                "perturbed ones of the route-robustness experiment (`robustness_starts`: up to 0.2 m and 0.15 rad), "
                "every step of every run pooled. `inside margin` counts the steps begun closer than the "
                f"{CLEARANCE_MARGIN} m margin to the surface of their own scan: the stop plan violates the "
                "clearance there, and a plan that meets it may not exist. In brackets (`margin_steps`): those "
                "whose surface the scan of the step before had put outside the margin (newly seen: a hit between "
                "two of the 16 rays, or two hits newly joined into a segment, which the last plan could not "
                "avoid); those right after a step begun inside; and those the last plan led into the margin "
                "between its grid nodes, where it is not checked (it met the clearance at every node). "
                "`converged` is over all steps, `converged outside` over the others. `below 0.40 m`: the starts "
                "whose robot came closer than 0.40 m to its sensed surface.")
    table, pooled = [], {}
    for (e, v), g in groups.items():
        steps = sum(r.steps for r in g)
        conv = sum(round(r.converged_fraction * r.steps) for r in g)
        m = [margins.get(r.case_id) for r in g]
        known = all(x is not None for x in m)
        inside = sum(x["inside"] for x in m if x is not None)
        new, after, between = (sum(x[c] for x in m if x is not None) for c in ("newly_seen", "after_inside",
                                                                              "between_nodes"))
        outside = sum(x["outside"] for x in m if x is not None)
        conv_out = sum(x["converged_outside"] for x in m if x is not None)
        pooled[(e, v)] = conv / steps
        cost = np.array([r.closed_loop_cost for r in g])
        table.append([e, v, len(g), steps, f"{100 * conv / steps:.1f}%",
                      f"{inside} ({new} / {after} / {between})" if known else "-",
                      f"{100 * conv_out / outside:.1f}%" if known and outside else "-",
                      fmt(min(r.min_sensed_distance_m for r in g), ".3f"),
                      sum(r.min_sensed_distance_m < 0.40 for r in g), sum(r.collision for r in g),
                      sum(r.safe_plan_steps for r in g), sum(r.violating_steps for r in g),
                      fmt(float(np.median(cost)), ".3f"), fmt(float(np.percentile(cost, 90)), ".3f"),
                      fmt(1e3 * float(np.median([r.step_time_median_s for r in g])), ".1f")])
    R.table(["environment", "variant", "starts", "steps", "converged",
             "inside margin (newly seen / after a step inside / between nodes)",
             "converged outside",
             "min sensed distance (m)", "below 0.40 m", "collisions", "safe plan", "violating", "median cost",
             "p90 cost", "median step (ms)"], table)
    low = [f"{e} {v} {100 * f:.1f}%" for (e, v), f in pooled.items() if f < 0.99]
    R.paragraph("Converged steps over every start: at least 99 % in every environment and variant."
                if not low else "Converged steps over every start below 99 %: " + ", ".join(low) + ".")
    near = [(r, margins.get(r.case_id)) for g in groups.values() for r in g if r.min_sensed_distance_m < 0.40]
    if near:
        R.paragraph("The runs whose robot came closer than 0.40 m to its sensed surface, and where: "
                    + "; ".join(_closest(r, x) for r, x in near) + ".")


def _closest(r, x: dict | None) -> str:
    """Where a run came closest to its sensed surface, and what the scan before showed there."""
    where = f"{r.env} {r.variant} from {r.overrides or 'the nominal start'}"
    if x is None:
        return f"{where}: {fmt(r.min_sensed_distance_m, '.4f')} m"
    seen = ("a surface the scan before put outside the margin, " + f"{fmt(x['closest_previous_m'], '.4f')} m away"
            if x["closest_previous_m"] >= CLEARANCE_MARGIN else
            f"a surface the scan before showed {fmt(x['closest_previous_m'], '.4f')} m away")
    return f"{where}: {fmt(x['closest_m'], '.4f')} m at t = {fmt(x['closest_t'], '.1f')} s, {seen}"


def _ipopt_section(R: Report, sqp, ipopt, quick, casadi: bool | None) -> None:
    """CasADi + IPOPT beside the SQP, on the same closed loops with the same constraints.

    ``casadi``: whether IPOPT was to run (``False``: not installed, said so);
    ``None`` with no IPOPT rows leaves the section out.
    """
    if casadi is None and not ipopt:  # a report of rows without IPOPT runs
        return
    R.heading("CasADi + IPOPT beside the SQP")
    if casadi is False:
        R.paragraph("CasADi is not installed (the `casadi` extra), so IPOPT did not run.")
        return
    R.paragraph("IPOPT solves every MPC step's NLP with the same constraints "
                "(`sqpbmpc.experiments.casadi_baseline`: the linear ones as linear constraints on z, the "
                "goal region and the hard clearance translated from the SymPy expressions the SQP's functions are "
                "generated from, the same KS aggregate over the same grid nodes and scan segments), from the same "
                "warm start, with the same tolerance and iteration budget (IPOPT's `constr_viol_tol` is "
                f"`constraint_tol` = {DEFAULT_MPC_OPTIONS.constraint_tol:g}), in the same controller with the same "
                "fallbacks; the measures are those of the table above. "
                + ("Quick run: the variants with nonlinear constraints." if quick else "Every variant.")
                + " `fallbacks` counts the steps that applied the safe plan, the previous plan or a flagged "
                "violating plan; `converged`: IPOPT's own convergence test, or the projected-gradient test.")
    base = {(r.case_id, r.variant): r for r in sqp}
    pairs = [(base.get((r.case_id, r.variant)), r) for r in ipopt]

    def fallbacks(r):
        return r.safe_plan_steps + r.previous_plan_steps + r.violating_steps

    def both(a, b, f):
        return [f(a) if a is not None and a.ok else "-", f(b) if b.ok else "**failed**"]

    R.table(["case", "variant", "cost SQP", "cost IPOPT", "applied violation SQP", "applied violation IPOPT",
             "fallbacks SQP", "fallbacks IPOPT", "success SQP", "success IPOPT", "converged SQP",
             "converged IPOPT", "median step SQP (ms)", "median step IPOPT (ms)", "IPOPT / SQP step"],
            ([f"{b.problem} {b.env} N={b.switches}".replace("  ", " "), b.variant,
              *both(a, b, lambda r: fmt(r.closed_loop_cost, ".3f")),
              *both(a, b, lambda r: fmt(r.max_nonlinear_violation, ".2e")), *both(a, b, fallbacks),
              *both(a, b, lambda r: r.task_success), *both(a, b, lambda r: fmt(r.converged_fraction, ".0%")),
              *both(a, b, lambda r: fmt(1e3 * r.step_time_median_s, ".1f")),
              fmt(b.step_time_median_s / a.step_time_median_s, ".1f") + "x" if a is not None and a.ok and b.ok
              else "-"] for a, b in pairs))
    done = [(a, b) for a, b in pairs if a is not None and a.ok and b.ok]
    if done:
        ratio = np.array([b.step_time_median_s / a.step_time_median_s for a, b in done])
        cheaper = sum(b.closed_loop_cost < a.closed_loop_cost for a, b in done)
        lo, mid, hi = (fmt(float(f(ratio)), ".1f") for f in (np.min, np.median, np.max))
        R.paragraph(f"Over the {len(done)} compared runs: IPOPT's median step is {lo}x to {hi}x the SQP's "
                    f"(median {mid}x); "
                    f"its closed-loop cost is lower in {cheaper} of them; the largest violation of an applied plan is "
                    f"{fmt(max(a.max_nonlinear_violation for a, _ in done), '.2e')} (SQP) and "
                    f"{fmt(max(b.max_nonlinear_violation for _, b in done), '.2e')} (IPOPT); fallback steps "
                    f"{sum(fallbacks(a) for a, _ in done)} (SQP) and {sum(fallbacks(b) for _, b in done)} (IPOPT); "
                    f"collisions {sum(a.collision for a, _ in done)} (SQP) and {sum(b.collision for _, b in done)} "
                    "(IPOPT).")

"""The paper's experiments (Sections III and IV, Figures 3 to 7), measured and reported.

The closed loops (:func:`reproduction_cases`) are cases of the one runner
(:func:`~sqpbmpc.experiments.runner.run_cases`); ``results.csv`` is the one
results table, ``results.json`` holds the :func:`~sqpbmpc.experiments.results.summary`
of every case and the paper's claims checked against them, and ``report.md``
(the one report writer, :class:`~sqpbmpc.experiments.report.Report`) shows
them with the figures. The figures need every run's trajectory, so a
reproduction does not resume: it runs every case.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import numpy as np

from .. import __version__
from ..qp import DEFAULT_QP_SOLVER
from .cases import ENV_NAMES, Case
from .io import atomic_savefig, atomic_write_json, prepare_output_dir
from .report import Report, fmt
from .runner import run_cases, write_case

__all__ = ["reproduction_cases", "reproduce"]


def reproduction_cases(quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER) -> list[Case]:
    """The closed loops behind the paper's figures.

    Full: orbit N = 0..3 with the default cost and with the paper's exact cost
    (``rho_r = 0``), navigation N = 0..4 in each environment. Quick: N = 0 and 2
    of each (and the paper's orbit cost at N = 2).
    """
    orbit_N = (0, 2) if quick else (0, 1, 2, 3)
    paper_N = (2,) if quick else (0, 1, 2, 3)
    nav_N = (0, 2) if quick else (0, 1, 2, 3, 4)
    cases = [Case("orbit", None, n, qp_solver) for n in orbit_N]
    cases += [Case("orbit", None, n, qp_solver, {"rho_r": 0.0}) for n in paper_N]
    cases += [Case("navigation", env, n, qp_solver) for env in ENV_NAMES for n in nav_N]
    return cases


def reproduce(out="results", quick: bool = False, qp_solver: str = DEFAULT_QP_SOLVER, jobs: int = 1,
              force: bool = False, echo=print) -> dict:
    """Run the paper's experiments and write ``report.md``, ``results.json``, ``results.csv`` and the figures.

    Parameters
    ----------
    out : path
        Output folder (refused if it already holds a report, unless ``force``).
    quick : bool
        Run the short version (see :func:`reproduction_cases`).
    qp_solver : str
        QP backend of every MPC step.
    jobs : int
        Closed loops run in parallel processes.
    force : bool
        Overwrite an earlier report in ``out``.
    echo : callable
        Where progress lines go.

    Returns
    -------
    dict
        The content of ``results.json``.
    """
    outdir = prepare_output_dir(out, force=force, marker="report.md")
    cases = reproduction_cases(quick, qp_solver)
    sweep = run_cases(cases, outdir / "results.csv", force=True, jobs=jobs, keep_logs=True, echo=echo)
    results = sweep.results
    for r in results:
        write_case(outdir / "cases" / r.case.id, r)
    ok = [r for r in results if r.ok]
    figs = _figures(outdir, ok)
    claims = _claims(results)
    data = dict(version=__version__, quick=quick, qp_solver=qp_solver, wall_time_s=sweep.wall_time_s,
                python=sys.version.split()[0], machine=platform.platform(),
                cases=[r.summary for r in results], claims=claims)
    atomic_write_json(outdir / "results.json", data)
    _report(results, claims, figs, data).write(outdir / "report.md")
    return data


# --------------------------------------------------------------------------- figures
def _get(results, problem, n, env=None, **over):
    for r in results:
        if (r.case.problem == problem and r.case.switches == n and r.case.env == env
                and dict(r.case.overrides) == over):
            return r
    return None


def _normalized(costs: dict) -> dict:
    top = max(costs.values())
    return {k: v / top for k, v in costs.items()}


def _figures(outdir: Path, results) -> dict:
    from .plots import bar_chart, draw_environment, draw_orbit_field, figure, matplotlib_available

    figs: dict = {}
    if not results or not matplotlib_available():  # matplotlib is the optional 'plot' extra
        return figs
    orbit = [r for r in results if r.case.problem == "orbit" and not r.case.overrides]
    paper = [r for r in results if r.case.problem == "orbit" and r.case.overrides]
    nav = [r for r in results if r.case.problem == "navigation"]
    # Fig. 3: the orbit with planned trajectories and the adapted field at four instants.
    r3 = _get(results, "orbit", 2) or (orbit[-1] if orbit else None)
    if r3 is not None:
        sc, log = r3.scenario, r3.log
        fig, axes = figure(2, 2, size=(4.2, 4.0))
        c = np.asarray(sc.params["center"])
        for ax, frac in zip(axes.ravel(), (0.0, 0.1, 0.25, 0.9)):
            k = int(frac * (len(log.rows) - 1))
            row = log.rows[k]
            draw_orbit_field(ax, row["theta"], c)
            ang = np.linspace(0, 2 * np.pi, 200)
            ax.plot(c[0] + sc.params["r_d"] * np.cos(ang), c[1] + sc.params["r_d"] * np.sin(ang), "k--", lw=1)
            upto = log.sample_step <= k
            ax.plot(log.x[upto, 0], log.x[upto, 1], color="tab:blue", lw=2)
            _, _, xp = log.plans[k]
            ax.plot(xp[:, 0], xp[:, 1], color="tab:orange", lw=2)
            ax.plot(row["x"][0], row["x"][1], "ko", ms=5)
            ax.set_title(f"t = {fmt(row['t'], '.1f')} s, theta_0 = ({', '.join(fmt(v, '.2f') for v in row['theta'])})",
                         fontsize=8)
            ax.set_aspect("equal")
            ax.set_xlim(-5, 5)
            ax.set_ylim(-5, 5)
        fig.suptitle(f"Orbit, N = {r3.case.switches}: trajectory (blue), plan (orange), adapted field", fontsize=10)
        figs["fig3"] = "fig3_orbit.png"
        atomic_savefig(fig, outdir / figs["fig3"])
    # Fig. 4: orbit cost against N.
    if orbit:
        fig, axes = figure(size=(6, 4))
        groups = {"default cost (rho_r = 1)": _normalized({r.case.switches: r.row.closed_loop_cost for r in orbit})}
        if paper:
            groups["paper's cost (rho_r = 0)"] = _normalized(
                {r.case.switches: r.row.closed_loop_cost for r in paper})
        bar_chart(axes[0, 0], groups)
        axes[0, 0].set_title("Orbit: closed-loop cost, normalized so the largest is 1", fontsize=10)
        figs["fig4"] = "fig4_orbit_cost.png"
        atomic_savefig(fig, outdir / figs["fig4"])
    if nav:
        # Fig. 5: the environments with their trajectories.
        fig, axes = figure(3, 1, size=(4.5, 4.5))
        for ax, env in zip(axes.ravel(), ENV_NAMES):
            draw_environment(ax, env)
            for r in nav:
                if r.case.env == env:
                    style = "--" if r.row.collision else "-"
                    ax.plot(r.log.x[:, 0], r.log.x[:, 1], style, lw=1.5,
                            label=f"N = {r.case.switches}{' (collision)' if r.row.collision else ''}")
            ax.set_title(env, fontsize=10)
            ax.legend(fontsize=7, loc="lower right")
            ax.set_xlim(-1, 11)
            ax.set_ylim(-4.5, 6)
        figs["fig5"] = "fig5_environments.png"
        atomic_savefig(fig, outdir / figs["fig5"])
        # Fig. 6: navigation cost against N per environment.
        fig, axes = figure(size=(6, 4))
        groups = {env: _normalized({r.case.switches: r.row.closed_loop_cost for r in nav if r.case.env == env})
                  for env in ENV_NAMES if any(r.case.env == env for r in nav)}
        bar_chart(axes[0, 0], groups)
        axes[0, 0].set_title("Navigation: closed-loop cost per environment, normalized", fontsize=10)
        figs["fig6"] = "fig6_navigation_cost.png"
        atomic_savefig(fig, outdir / figs["fig6"])
        # Fig. 7: plans over the sensor points at several steps.
        r7 = _get(results, "navigation", 2, "zigzag") or nav[-1]
        fig, axes = figure(2, 2, size=(4.5, 4.0))
        for ax, frac in zip(axes.ravel(), (0.05, 0.3, 0.55, 0.8)):
            k = int(frac * (len(r7.log.rows) - 1))
            row = r7.log.rows[k]
            draw_environment(ax, r7.case.env)
            pts = r7.scenario.sense(row["x"])
            if len(pts):
                ax.plot(pts[:, 0], pts[:, 1], "o", mfc="none", color="k", ms=4)
            upto = r7.log.sample_step <= k
            ax.plot(r7.log.x[upto, 0], r7.log.x[upto, 1], color="tab:blue", lw=1.5)
            _, _, xp = r7.log.plans[k]
            ax.plot(xp[:, 0], xp[:, 1], color="tab:orange", lw=2)
            ax.set_title(f"{r7.case.env}, N = {r7.case.switches}, t = {fmt(row['t'], '.1f')} s", fontsize=9)
            ax.set_xlim(-1, 11)
            ax.set_ylim(-4.5, 6)
        figs["fig7"] = "fig7_plans.png"
        atomic_savefig(fig, outdir / figs["fig7"])
    return figs


# ---------------------------------------------------------------------------- claims
def _claims(results) -> list[dict]:
    """The paper's claims next to what the run measured."""
    out = []
    orbit = {r.case.switches: r.summary for r in results if r.case.problem == "orbit" and not r.case.overrides}
    paper = {r.case.switches: r.summary for r in results if r.case.problem == "orbit" and r.case.overrides}
    if orbit:
        reached = {n: s["success"] for n, s in orbit.items()}
        out.append(dict(
            claim="Orbit (Sec. III): the adapted field brings the robot onto the orbit",
            measured=", ".join(f"N={n}: radius error {fmt(s['final_radius_error'], '.3f')}, speed error "
                               f"{fmt(s['final_speed_error'], '.3f')}" for n, s in sorted(orbit.items())),
            holds=all(reached.values())))
    for name, group in (("default cost", orbit), ("paper's cost (rho_r = 0)", paper)):
        if 0 in group and len(group) > 1:
            c0 = group[0]["closed_loop_cost"]
            better = {n: s["closed_loop_cost"] <= c0 for n, s in group.items() if n > 0}
            out.append(dict(
                claim=f"Orbit, {name} (Fig. 4): multiple switches improve the closed-loop cost",
                measured=", ".join(f"N={n}: {fmt(s['closed_loop_cost'], '.3f')}" for n, s in sorted(group.items())),
                holds=all(better.values())))
    if paper:
        out.append(dict(
            claim="Spec note: with the paper's exact cost the closed loop settles inside the orbit",
            measured=", ".join(f"N={n}: mean radius {fmt(s['final_mean_radius'], '.3f')} (r_d = 2)"
                               for n, s in sorted(paper.items())),
            holds=None))
    nav = [r.summary for r in results if r.case.problem == "navigation"]
    if nav:
        multi = [s for s in nav if s["switches"] >= 1]
        out.append(dict(
            claim="Navigation (Sec. IV): every environment navigated with the same weights (N >= 1)",
            measured=", ".join(f"{s['env']} N={s['switches']}: {'goal' if s['success'] else 'FAILED'}"
                               for s in multi),
            holds=all(s["success"] for s in multi) if multi else None))
        zero = [s for s in nav if s["switches"] == 0]
        out.append(dict(
            claim="Navigation: a single arc (N = 0) cannot navigate clutter (collides in forest and zigzag)",
            measured=", ".join(f"{s['env']}: {'collision' if s['collision'] else 'no collision'}"
                               f"{', goal' if s['success'] else ''}" for s in zero),
            holds=all(s["collision"] for s in zero if s["env"] in ("forest", "zigzag")) if zero else None))
        per_env: dict[str, dict[int, float]] = {}
        for s in nav:
            per_env.setdefault(s["env"], {})[s["switches"]] = s["closed_loop_cost"]
        ok_envs = [e for e, c in per_env.items() if 0 in c and len(c) > 1 and all(v <= c[0] for n, v in c.items() if n)]
        out.append(dict(
            claim="Navigation (Fig. 6): multiple switches lower the closed-loop cost",
            measured="; ".join(f"{e}: " + ", ".join(f"N={n}: {fmt(v, '.2f')}" for n, v in sorted(c.items()))
                               for e, c in per_env.items()) + f" (N >= 1 no worse than N = 0 in: "
                               f"{', '.join(ok_envs) or 'none'})",
            holds=len(ok_envs) >= 2))
    return out


# ---------------------------------------------------------------------------- report
def _report(results, claims, figs, data) -> Report:
    R = Report("sqpbmpc: the paper's experiments reproduced")
    failed = [r for r in results if not r.ok]
    R.paragraph(f"sqpbmpc {data['version']}, Python {data['python']}, {data['machine']}; QP backend "
                f"`{data['qp_solver']}`; {'quick' if data['quick'] else 'full'} run, {len(results)} closed loops in "
                f"{fmt(data['wall_time_s'], '.0f')} s"
                + (f" ({len(failed)} failed)" if failed else "")
                + f". Produced by `sqpbmpc reproduce{' --quick' if data['quick'] else ''}`; "
                "every number below comes from this run (`results.json`, `results.csv`).")
    R.heading("The paper's claims and what we measure")
    R.table(["claim", "measured", "holds"],
            ([c["claim"], c["measured"], "-" if c["holds"] is None else ("yes" if c["holds"] else "**no**")]
             for c in claims))
    R.heading("Orbit (Section III)")
    orbit = [r for r in results if r.case.problem == "orbit" and r.ok]
    if orbit:
        rows = []
        for variant, rs in (("default (rho_r = 1)", [r for r in orbit if not r.case.overrides]),
                            ("paper (rho_r = 0)", [r for r in orbit if r.case.overrides])):
            if not rs:
                continue
            top = max(r.row.closed_loop_cost for r in rs)
            for r in rs:
                w = r.row
                rows.append([variant, w.switches, fmt(w.closed_loop_cost, ".3f"), fmt(w.closed_loop_cost / top, ".3f"),
                             w.task_success, fmt(w.final_radius_error, ".3f"), fmt(w.final_speed_error, ".3f"),
                             fmt(w.final_mean_radius, ".3f"), fmt(w.step_time_median_s, ".1f", scale=1e3),
                             fmt(w.step_time_p90_s, ".1f", scale=1e3), fmt(w.iterations_median, ".0f"),
                             w.iterations_total])
        R.table(["cost", "N", "closed-loop cost", "normalized", "reached orbit", "radius error (last 5 s)",
                 "speed error vs v*", "mean radius", "median solve (ms)", "p90 solve (ms)", "median SQP iters",
                 "SQP iters (total)"], rows)
        R.paragraph("The cost's own best speed on the orbit is v* = rho1 / (rho1 + rho2 / r_d^2) = "
                    f"{fmt(orbit[0].row.v_star, '.3f')}, not v_d = 1 (the turning penalty trades speed for less "
                    "rotation); speed errors are measured against v*.")
    for key, title in (("fig3", "Fig. 3: the orbit with planned trajectories and the adapted vector field"),
                       ("fig4", "Fig. 4: closed-loop cost against the number of switches")):
        if key in figs:
            R.figure(figs[key], title)
    nav = [r for r in results if r.case.problem == "navigation" and r.ok]
    if nav:
        R.heading("Navigation with constant-velocity arcs (Section IV)")
        rows = []
        for env in ENV_NAMES:
            rs = [r for r in nav if r.case.env == env]
            if not rs:
                continue
            top = max(r.row.closed_loop_cost for r in rs)
            for r in rs:
                w = r.row
                rows.append([env, w.switches, fmt(w.closed_loop_cost, ".2f"), fmt(w.closed_loop_cost / top, ".3f"),
                             w.reached_goal, fmt(w.time_to_goal_s, ".1f"), w.collision, fmt(w.min_clearance_m, ".3f"),
                             fmt(w.step_time_median_s, ".1f", scale=1e3), fmt(w.step_time_p90_s, ".1f", scale=1e3),
                             fmt(w.iterations_median, ".0f"), w.iterations_total])
        R.table(["env", "N", "closed-loop cost", "normalized", "goal reached", "time to goal (s)", "collision",
                 "min clearance (m)", "median solve (ms)", "p90 solve (ms)", "median SQP iters", "SQP iters (total)"],
                rows)
        R.paragraph("A run that reaches the goal stops there, so closed-loop costs of runs that collide or never "
                    "arrive cover different lengths of time; compare them with the success and collision columns.")
    for key, title in (("fig5", "Fig. 5: the environments with the closed-loop trajectories (dashed: collided)"),
                       ("fig6", "Fig. 6: closed-loop cost against the number of switches, per environment"),
                       ("fig7", "Fig. 7: planned trajectories over the sensor points at several steps")):
        if key in figs:
            R.figure(figs[key], title)
    if failed:
        R.heading("Failures")
        R.table(["case", "reason"], ([r.case.id, r.row.failure_reason] for r in failed))
    R.heading("Where we differ from the paper, and why")
    differ = [c for c in claims if c["holds"] is False]
    if differ:
        items = [f"**{c['claim']}** does not hold here: {c['measured']}." for c in differ]
    else:
        items = ["Every claim checked above holds in this run."]
    items += ["The paper's cost (rho_r = 0) fixes only the end position of each plan; the default adds a running "
              "radius term (rho_r = 1) so that the robot reaches the orbit. Both are reported.",
              "The paper gives no numbers for its weights, horizons or environments; ours are the project's "
              "choice, fixed in `spec/problems.md`.",
              "The applied behavior must last one control period (tau_1 >= t0 + dt); without it a plan could "
              "apply parameters that nothing optimized."]
    R.bullets(items)
    R.paragraph("Per-case files (`log.csv`, `summary.json`, `trajectory.png`) are in `cases/`.")
    return R

"""The ``sqpbmpc`` command line."""

from __future__ import annotations

import argparse
import sys
import textwrap
from typing import Any, Sequence

from . import __version__
from .exceptions import SQPBMPCError
from .qp import DEFAULT_QP_SOLVER, resolve_backend

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, non-zero exit
        self.exit(2, f"sqpbmpc: error: {message}\n")


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def _positive_int(text: str) -> int:
    v = _nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


def _problem_defaults(problem: str) -> dict:
    """The settings of a reference problem and their defaults (``ORBIT_DEFAULTS`` or ``NAVIGATION_DEFAULTS``)."""
    from sqpbmpc.problems.navigation import NAVIGATION_DEFAULTS
    from sqpbmpc.problems.orbit import ORBIT_DEFAULTS

    return {"orbit": ORBIT_DEFAULTS, "navigation": NAVIGATION_DEFAULTS}[problem]


def _parse_value(default: Any, text: str) -> Any:
    """``text`` read as the type of ``default``: a tuple of floats, an int or a float.

    Raises
    ------
    ValueError
        If ``text`` is not one; the message says what the setting takes.
    """
    if isinstance(default, tuple):
        try:
            return tuple(float(part) for part in text.split(","))
        except ValueError:
            raise ValueError(f"takes {len(default)} comma-separated numbers") from None
    if isinstance(default, int) and not isinstance(default, bool):
        try:
            return int(text)
        except ValueError:
            raise ValueError("takes an integer") from None
    if isinstance(default, float):
        try:
            return float(text)
        except ValueError:
            raise ValueError("takes a number") from None
    raise ValueError(f"is a {type(default).__name__}, which --set cannot give")


def _parse_settings(problem: str, items: Sequence[str]) -> dict:
    """The problem settings of ``--set KEY=VALUE`` options, parsed and checked.

    Each ``VALUE`` is read by the type of the setting's default (a tuple as
    comma-separated numbers, an int as an integer, a float as a number), never
    evaluated, and then checked by :func:`sqpbmpc.problems.common.settings`
    exactly like the keyword overrides of the problem builders.

    Parameters
    ----------
    problem : str
        ``"orbit"`` or ``"navigation"``: whose settings the keys name.
    items : sequence of str
        The ``KEY=VALUE`` texts, in command-line order.

    Returns
    -------
    dict
        The settings, by key (only those given).

    Raises
    ------
    SQPBMPCError
        For a text without ``=``, an unknown key (the message lists the valid
        ones), a key given twice, or a value that is not what the setting
        takes (the message says what it takes and gives the default).
    """
    from sqpbmpc.problems.common import setting_text, settings

    defaults = _problem_defaults(problem)
    out: dict = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq:
            raise SQPBMPCError(f"--set {item}: expected KEY=VALUE")
        if key not in defaults:
            raise SQPBMPCError(f"--set {item}: unknown {problem} setting {key!r}; valid keys: {', '.join(defaults)}")
        if key in out:
            raise SQPBMPCError(f"--set {item}: {key} is set twice")
        default = defaults[key]
        try:
            value = _parse_value(default, text)
        except ValueError as exc:
            raise SQPBMPCError(f"--set {item}: {key} {exc}, got {text!r}; "
                               f"the default is {setting_text(default)}") from None
        try:
            settings(problem, defaults, {key: value})
        except SQPBMPCError as exc:
            raise SQPBMPCError(f"--set {item}: {exc}") from None
        out[key] = value
    return out


def _settings_epilog() -> str:
    """The ``run --help`` text of ``--set``: every problem's settings with their defaults."""
    from sqpbmpc.problems.common import setting_text

    parts = ["--set KEY=VALUE sets any setting of the problem (repeatable; a tuple takes comma-separated "
             "numbers, an int an integer, a float a number). --paper-cost is --set rho_r=0 (the two together "
             "are an error). The settings and their defaults:"]
    for problem in ("orbit", "navigation"):
        pairs = " ".join(f"{k}={setting_text(v)}" for k, v in _problem_defaults(problem).items())
        parts.append(f"{problem}: {pairs}")
    return "\n\n".join(textwrap.fill(p, width=100, subsequent_indent="  " if i else "") for i, p in enumerate(parts))


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sqpbmpc", description="Behavior-based switch-time MPC solved by SQP.")
    p.add_argument("--version", action="version", version=f"sqpbmpc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sub.add_parser("solvers", help="list the QP backends qpsolvers finds installed")

    run = sub.add_parser("run", help="run one closed loop of a reference problem", epilog=_settings_epilog(),
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("problem", choices=["orbit", "navigation"])
    run.add_argument("--env", choices=["forest", "gap", "zigzag"], default=None,
                     help="navigation environment (default forest)")
    run.add_argument("--switches", type=_nonneg_int, default=2, help="number of switch times N (default 2)")
    run.add_argument("--qp-solver", default=DEFAULT_QP_SOLVER,
                     help=f"QP backend (see 'sqpbmpc solvers'; default {DEFAULT_QP_SOLVER})")
    run.add_argument("--paper-cost", action="store_true", help="orbit: the paper's exact cost (--set rho_r=0)")
    run.add_argument("--set", action="append", dest="settings", default=None, metavar="KEY=VALUE",
                     help="a problem setting, e.g. --set x0=0,0.2,0.1 (repeatable; the keys are listed below)")
    run.add_argument("--out", default="run", help="output folder (default ./run)")
    run.add_argument("--force", action="store_true", help="overwrite earlier results in --out")

    rep = sub.add_parser("reproduce", help="run the paper's experiments and write the report")
    rep.add_argument("--out", default="results", help="output folder (default ./results)")
    rep.add_argument("--quick", action="store_true", help="the short version (a few minutes)")
    rep.add_argument("--qp-solver", default=DEFAULT_QP_SOLVER, help="QP backend of every MPC step")
    rep.add_argument("--jobs", type=_positive_int, default=1, help="closed loops run in parallel")
    rep.add_argument("--force", action="store_true", help="overwrite an earlier report in --out")
    cmp_ = sub.add_parser("compare", help="compare QP backends and outer methods on the same closed loops")
    cmp_.add_argument("--qp-solvers", nargs="+", default=None, metavar="NAME",
                      help="QP backends of the SQP (default: every one 'sqpbmpc solvers' lists)")
    cmp_.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                      help="outer methods: sqp, projected-gradient, slsqp, trust-constr, casadi-ipopt "
                           "(default: all that are installed)")
    cmp_.add_argument("--out", default="compare", help="output folder (default ./compare); a run there resumes")
    cmp_.add_argument("--quick", action="store_true", help="N = 1, 2 and 5 s closed loops (a few minutes)")
    cmp_.add_argument("--problems", nargs="+", default=None, choices=["orbit", "navigation", "forest", "gap", "zigzag"],
                      help="cases to run (default orbit and navigation in every environment)")
    cmp_.add_argument("--switches", nargs="+", type=_nonneg_int, default=None, metavar="N",
                      help="values of N (default 0..4, quick 1 2)")
    cmp_.add_argument("--starts", type=_positive_int, default=None, metavar="K",
                      help="navigation starts per closed loop: the nominal, then perturbed ones (default 1 quick, 3)")
    cmp_.add_argument("--duration", type=_positive_float, default=None,
                      help="closed-loop length in seconds (default: the scenario's; quick 5)")
    cmp_.add_argument("--qp-profiles", nargs="+", default=None, choices=["default", "1e-10"],
                      help="QP tolerance profiles (default both)")
    cmp_.add_argument("--jobs", type=_positive_int, default=1, help="closed loops run in parallel processes")
    cmp_.add_argument("--dask-scheduler", default=None, metavar="ADDRESS",
                      help="run on a Dask cluster (e.g. tcp://host:8786) instead of local processes")
    cmp_.add_argument("--retry-failed", action="store_true", help="run again the runs recorded as failed")
    cmp_.add_argument("--force", action="store_true", help="start over: forget the results in --out")
    exp = sub.add_parser("experiment", help="run an experiment and write its report")
    exp.add_argument("name", choices=["constrained", "robustness"],
                     help="which experiment: constrained variants, or the route robustness over perturbed starts")
    exp.add_argument("--out", default=None, help="output folder (default ./NAME); a robustness run there resumes")
    exp.add_argument("--quick", action="store_true", help="the short version (robustness: the forest, 3 starts)")
    exp.add_argument("--qp-solver", default=DEFAULT_QP_SOLVER, help="QP backend of every MPC step")
    exp.add_argument("--jobs", type=_positive_int, default=1, help="closed loops run in parallel processes")
    exp.add_argument("--force", action="store_true",
                     help="overwrite an earlier report in --out (robustness: forget its results and start over)")
    exp.add_argument("--env", nargs="+", choices=["forest", "gap", "zigzag"], default=None,
                     help="robustness: these environments only (default all; --quick: forest)")
    exp.add_argument("--starts", type=_positive_int, default=None,
                     help="robustness: starts per environment (default 8; --quick 3)")
    exp.add_argument("--set", action="append", dest="settings", default=None, metavar="KEY=VALUE",
                     help="robustness: a navigation setting for every run, e.g. --set n_rays=32 (repeatable; "
                          "the keys are those of 'sqpbmpc run --help'; x0 is the starts')")
    exp.add_argument("--no-casadi", action="store_true", help="robustness: leave CasADi + IPOPT out")

    bench = sub.add_parser("bench", help="print the performance table and the targets")
    bench.add_argument("--quick", action="store_true", help="fewer repeats and shorter runs")
    bench.add_argument("--qp-solver", default=DEFAULT_QP_SOLVER, help="backend of the MPC-step comparisons")
    bench.add_argument("--no-casadi", action="store_true", help="skip the CasADi + IPOPT comparison")
    bench.add_argument("--out", default=None, help="also write the table (markdown) and figures (JSON) here")
    bench.add_argument("--force", action="store_true", help="overwrite an earlier bench.json in --out")
    return p


def _echo(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "solvers":
            from .qp import available_qp_solvers

            for name in available_qp_solvers():
                print(name)
            return 0
        if args.command == "run":
            from .experiments.cases import Case
            from .experiments.io import prepare_output_dir
            from .experiments.report import fmt
            from .experiments.runner import run_case, write_case

            if args.env is not None and args.problem != "navigation":
                raise SQPBMPCError("--env applies to the navigation problem only")
            if args.paper_cost and args.problem != "orbit":
                raise SQPBMPCError("--paper-cost applies to the orbit problem only")
            overrides = _parse_settings(args.problem, args.settings or ())
            if args.paper_cost:
                if "rho_r" in overrides:
                    raise SQPBMPCError("--paper-cost is --set rho_r=0: give one of them, not both")
                overrides["rho_r"] = 0.0
            case = Case(args.problem, args.env, args.switches, args.qp_solver, overrides)
            resolve_backend(case.qp_solver)  # a typo fails at once
            out = prepare_output_dir(args.out, force=args.force)
            result = run_case(case)
            write_case(out, result)
            s = result.summary
            print(f"{case.id}: closed-loop cost {fmt(s['closed_loop_cost'], '.4f')}, success {s['success']}, "
                  f"collision {s['collision']}, {s['steps']} steps, median solve "
                  f"{fmt(s['solve_time_median_s'], '.1f', scale=1e3)} ms; wrote {out}/log.csv, summary.json, "
                  "trajectory.png")
            return 0
        if args.command == "reproduce":
            from .experiments.reproduce import reproduce

            resolve_backend(args.qp_solver)  # fail at once, not as 23 failed closed loops
            data = reproduce(args.out, quick=args.quick, qp_solver=args.qp_solver, jobs=args.jobs,
                             force=args.force, echo=_echo)
            held = sum(1 for c in data["claims"] if c["holds"])
            checked = sum(1 for c in data["claims"] if c["holds"] is not None)
            failed = sum(1 for c in data["cases"] if c["status"] != "ok")
            print(f"wrote {args.out}/report.md and results.json ({len(data['cases'])} closed loops, "
                  + (f"{failed} failed, " if failed else "") + f"{held} of {checked} claims hold)")
            return 0
        if args.command == "compare":
            from .experiments.compare import compare

            for name in args.qp_solvers or ():
                resolve_backend(name)  # a typo fails at once, not as a column of failed runs
            res = compare(args.out, quick=args.quick, qp_solvers=args.qp_solvers, methods=args.methods,
                          problems=args.problems, switches=args.switches, duration=args.duration, starts=args.starts,
                          qp_profiles=args.qp_profiles, jobs=args.jobs, dask_scheduler=args.dask_scheduler,
                          force=args.force, retry_failed=args.retry_failed, echo=_echo)
            failed = sum(1 for r in res.rows if not r.ok)
            print(f"wrote {args.out}/report.md and results.csv ({len(res.rows)} runs: {res.ran} now, "
                  f"{res.skipped} resumed; {failed} failed)")
            return 0
        if args.command == "experiment" and args.name == "robustness":
            from .experiments.robustness import run_robustness

            resolve_backend(args.qp_solver)
            changed = _parse_settings("navigation", args.settings or ())
            if "x0" in changed:
                raise SQPBMPCError("--set x0: the experiment's starts set x0; choose their number with --starts")
            args.out = args.out or "robustness"
            rob = run_robustness(args.out, quick=args.quick, qp_solver=args.qp_solver, jobs=args.jobs,
                                 force=args.force, echo=_echo, environments=args.env, starts=args.starts,
                                 casadi=False if args.no_casadi else None, settings=changed)
            failed = sum(1 for r in rob.rows if not r.ok)
            met = sum(1 for t in rob.targets if t.met)
            print(f"wrote {args.out}/report.md, results.csv, robustness.json ({len(rob.rows)} closed loops: "
                  f"{rob.ran} now, {rob.skipped} resumed" + (f", {failed} failed" if failed else "")
                  + f"; {met} of {len(rob.targets)} targets met)")
            return 0
        if args.command == "experiment":
            from .experiments.constrained import run_constrained

            given = [name for name, value in (("--env", args.env), ("--starts", args.starts),
                                              ("--set", args.settings), ("--no-casadi", args.no_casadi)) if value]
            if given:
                raise SQPBMPCError(f"{', '.join(given)}: for the robustness experiment only")
            resolve_backend(args.qp_solver)
            args.out = args.out or "constrained"
            rows = run_constrained(args.out, quick=args.quick, qp_solver=args.qp_solver, force=args.force,
                                   echo=_echo, jobs=args.jobs)
            failed = sum(1 for r in rows if r["status"] != "ok")
            print(f"wrote {args.out}/report.md and results.csv ({len(rows)} closed loops"
                  + (f", {failed} failed)" if failed else ")"))
            return 0
        if args.command == "bench":
            from .experiments.performance import run_benchmarks

            resolve_backend(args.qp_solver)  # fail at once, not after minutes of benchmarks
            if args.out:  # and refuse to overwrite earlier figures before running, not after
                from .experiments.io import prepare_output_dir

                prepare_output_dir(args.out, force=args.force, marker="bench.json")
            rep = run_benchmarks(quick=args.quick, qp_solver=args.qp_solver, echo=_echo,
                                 casadi=not args.no_casadi)
            print(rep.text, end="")
            if args.out:
                from pathlib import Path

                from .experiments.io import atomic_write_json, atomic_write_text

                atomic_write_text(Path(args.out) / "bench.md", rep.text)
                atomic_write_json(Path(args.out) / "bench.json", rep.figures)
            return 0
    except SQPBMPCError as exc:
        print(f"sqpbmpc: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output path that cannot be written (permissions, full disk, ...)
        print(f"sqpbmpc: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sqpbmpc: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())

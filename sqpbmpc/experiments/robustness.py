r"""``sqpbmpc experiment robustness``: the navigation closed loop from perturbed starts.

A navigation closed loop is decided by its route: which side of an obstacle
the first plans pass on changes the cost several-fold, so one run per
environment says little about a controller. This experiment runs, in every
navigation environment (``N = 2``), the same deterministic set of starts
(:func:`robustness_starts`: the nominal start first, then starts moved
uniformly by up to :data:`PERTURBATION` from a generator seeded with
:data:`SEED`) in three configurations (:data:`CONFIGURATIONS`): the SQP with
the scenario's multi-start plans (:class:`~sqpbmpc.MultiStart`, the default
case), the SQP warm-started alone, and CasADi + IPOPT (skipped, and the
report says so, without the ``casadi`` extra). Every closed loop runs to the
goal (the scenario's 60 s, stopping at the goal).

The runs go through the one runner
(:func:`~sqpbmpc.experiments.runner.run_cases`) into ``results.csv``: a run
found there is not run again (``force`` starts over), a run that raised is a
``failed`` row. The step logs (``logs/``) hold every step's state and time;
the statistics (:func:`robustness_statistics`) and the figure are made from
them and the rows, so that a resumed run reports what a fresh one would (a
finished run whose step log is missing is run again).
``report.md`` gives, per environment and configuration, the median, p90,
worst and best closed-loop cost over the starts, successes, collisions and
the median and p90 MPC step time (pooled over the steps of every run), the
ratio of IPOPT's median step time to that of the SQP with multi-start
measured in the same run, and the targets (:func:`robustness_targets`) with
their measured figures; ``robustness.json`` holds the same figures and
``trajectories.png`` every closed loop. Each run's route (on which side it
passed each obstacle, :meth:`Environment.route
<sqpbmpc.problems.navigation.Environment.route>`) splits the costs by route
(:func:`route_statistics`): a bimodal cost is two routes.
"""

from __future__ import annotations

import ast
import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .. import __version__
from ..exceptions import InvalidArgumentError
from ..qp import DEFAULT_QP_SOLVER
from .cases import ENV_NAMES, Case
from .io import atomic_savefig, atomic_write_json
from .report import Report, fmt, geometric_mean, machine_line
from .results import ResultRow
from .runner import run_cases, step_log_path

__all__ = ["PERTURBATION", "SEED", "SWITCHES", "CONFIGURATIONS", "CONFIG_LABELS", "TARGET_STARTS",
           "robustness_starts", "robustness_cases", "config_of", "start_of", "RobustnessStats",
           "robustness_statistics", "step_time_ratios", "paired_step_time_ratios", "Target", "robustness_targets",
           "read_step_logs", "RouteStats", "route_statistics", "write_robustness_report", "run_robustness",
           "RobustnessResult"]

#: Largest move of the start: x and y (m), heading (rad); each is drawn uniformly from [-p, p].
PERTURBATION = (0.2, 0.2, 0.15)
#: Seed of the generator of the perturbed starts.
SEED = 16
#: Number of switch times of every closed loop.
SWITCHES = 2
#: The configurations, by key: the SQP with the scenario's multi-start plans (the default case),
#: the SQP warm-started alone, CasADi + IPOPT.
CONFIGURATIONS = ("multistart", "warmonly", "ipopt")
#: How the report names the configurations.
CONFIG_LABELS = {"multistart": "SQP + multi-start", "warmonly": "SQP, warm start only", "ipopt": "CasADi + IPOPT"}
#: Starts per environment the targets ask for.
TARGET_STARTS = 8
#: Colours of the configurations in the figure.
_COLORS = {"multistart": "tab:blue", "warmonly": "tab:orange", "ipopt": "tab:purple"}
#: Decimals of the perturbed starts.
_DECIMALS = 4


# ----------------------------------------------------------------------------- the cases
def robustness_starts(n: int = 8, seed: int = SEED) -> list[tuple[float, float, float]]:
    """The starts ``(x, y, heading)``: the nominal start, then ``n - 1`` perturbed ones.

    The perturbed starts are the nominal one
    (:data:`~sqpbmpc.problems.navigation.NAVIGATION_DEFAULTS` ``["x0"]``) moved
    by ``rng.uniform(-p, p)`` for each of :data:`PERTURBATION`, with ``rng =
    numpy.random.default_rng(seed)`` drawn in order, rounded to 4 decimals.
    The first ``k`` of ``n`` starts are the ``k`` starts of ``robustness_starts(k, seed)``.

    Parameters
    ----------
    n : int, default 8
        Number of starts (at least 1).
    seed : int
        Seed of the generator.

    Returns
    -------
    list of tuple
        ``n`` starts.

    Raises
    ------
    InvalidArgumentError
        For ``n < 1``.

    Examples
    --------
    >>> s = robustness_starts(3)
    >>> s[0], len(s), s == robustness_starts(8)[:3]
    ((0.0, 0.0, 0.0), 3, True)
    """
    from sqpbmpc.problems.navigation import NAVIGATION_DEFAULTS

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidArgumentError(f"the number of starts must be a positive integer, got {n!r}")
    nominal = np.asarray(NAVIGATION_DEFAULTS["x0"], dtype=float)
    rng = np.random.default_rng(seed)
    bound = np.asarray(PERTURBATION, dtype=float)
    out = [(float(nominal[0]), float(nominal[1]), float(nominal[2]))]
    for _ in range(int(n) - 1):
        x = [round(float(v), _DECIMALS) + 0.0 for v in nominal + rng.uniform(-bound, bound)]  # + 0.0: no -0.0
        out.append((x[0], x[1], x[2]))
    return out


def robustness_cases(quick: bool = False, starts: int | None = None, qp_solver=DEFAULT_QP_SOLVER, *,
                     environments: Sequence[str] | None = None, casadi: bool | None = None,
                     duration: float | None = None, settings: Mapping[str, Any] | None = None) -> list[Case]:
    """Every (environment, start, configuration) of the experiment, configurations side by side per start.

    Parameters
    ----------
    quick : bool
        The forest alone, with 3 starts (unless ``starts`` or ``environments`` say otherwise).
    starts : int, optional
        Starts per environment (default 8; 3 with ``quick``).
    qp_solver : str or callable
        QP backend of the SQP.
    environments : sequence of str, optional
        Navigation environments (default all of :data:`~sqpbmpc.experiments.cases.ENV_NAMES`;
        ``("forest",)`` with ``quick``).
    casadi : bool, optional
        Include CasADi + IPOPT (default: when casadi is installed).
    duration : float, optional
        Closed-loop length (default the scenario's 60 s; every run stops at the goal).
    settings : mapping, optional
        Navigation settings changed in every run (keys of
        :data:`~sqpbmpc.problems.navigation.NAVIGATION_DEFAULTS`, e.g.
        ``{"n_rays": 32}``), checked when a case's scenario is built; ``x0`` is
        the experiment's own (its starts).

    Returns
    -------
    list of Case
        Ordered by environment, start, then configuration, so that the
        configurations of one start run close together in time.

    Raises
    ------
    InvalidArgumentError
        For an unknown environment, an invalid number of starts, or ``x0`` among the settings.
    """
    from .casadi_baseline import casadi_available

    n = (3 if quick else 8) if starts is None else starts
    envs = tuple(environments) if environments is not None else (("forest",) if quick else ENV_NAMES)
    for e in envs:
        if e not in ENV_NAMES:
            raise InvalidArgumentError(f"unknown environment {e!r}; choose from {', '.join(ENV_NAMES)}")
    with_ipopt = casadi_available() if casadi is None else bool(casadi)
    fixed = dict(settings or {})
    if "x0" in fixed:
        raise InvalidArgumentError("x0 is set by the experiment's starts; choose their number with starts")
    cases = []
    for env in envs:
        for x0 in robustness_starts(n):
            over = {**fixed, "x0": x0}
            cases.append(Case("navigation", env, SWITCHES, qp_solver, over, duration=duration))
            cases.append(Case("navigation", env, SWITCHES, qp_solver, over, duration=duration, multistart=False))
            if with_ipopt:
                cases.append(Case("navigation", env, SWITCHES, overrides=over, duration=duration,
                                  method="casadi-ipopt"))
    return cases


def config_of(row: ResultRow | Case) -> str:
    """The configuration of a row or case: ``"multistart"``, ``"warmonly"`` or ``"ipopt"``.

    Raises
    ------
    InvalidArgumentError
        For a row of another method.
    """
    if row.method == "casadi-ipopt":
        return "ipopt"
    if row.method != "sqp":
        raise InvalidArgumentError(f"method {row.method!r} is not a configuration of this experiment")
    return "warmonly" if row.case_id.endswith("_warmonly") else "multistart"


def start_of(row: ResultRow) -> tuple[float, float, float]:
    """The start of a row: its ``x0`` override, or the nominal start without one."""
    from sqpbmpc.problems.navigation import NAVIGATION_DEFAULTS

    for part in filter(None, row.overrides.split(";")):
        name, _, value = part.partition("=")
        if name == "x0":
            return tuple(float(v) for v in ast.literal_eval(value))  # type: ignore[return-value]
    return tuple(float(v) for v in NAVIGATION_DEFAULTS["x0"])  # type: ignore[return-value]


# ----------------------------------------------------------------------------- statistics
def _pct(values, q: float) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.percentile(v, q)) if v.size else math.nan


@dataclass
class RobustnessStats:
    """The runs of one configuration in one environment, over the starts.

    Costs are over the runs that finished (status ``ok``); step times are
    pooled over every step of those runs (the warm-up step is not part of a run).

    Attributes
    ----------
    env : str
        Navigation environment.
    config : str
        One of :data:`CONFIGURATIONS`.
    runs : int
        Runs (starts) recorded.
    finished : int
        Runs whose closed loop ran.
    cost_median, cost_p90, cost_worst, cost_best : float
        Median, 90th percentile (linear interpolation, :func:`numpy.percentile`),
        largest and smallest closed-loop cost.
    successes : int
        Runs that reached the goal without collision.
    collisions : int
        Runs that collided.
    step_median_s, step_p90_s : float
        Median and 90th percentile of the MPC step time (s).
    steps : int
        Steps pooled into the step times.
    """

    env: str
    config: str
    runs: int
    finished: int
    cost_median: float
    cost_p90: float
    cost_worst: float
    cost_best: float
    successes: int
    collisions: int
    step_median_s: float
    step_p90_s: float
    steps: int

    @property
    def label(self) -> str:
        """The configuration's name in the report."""
        return CONFIG_LABELS[self.config]


def robustness_statistics(rows: Iterable[ResultRow],
                          step_times: Mapping[tuple, Sequence[float]] | None = None) -> list[RobustnessStats]:
    """Per environment and configuration: cost statistics, successes, collisions and step times.

    Parameters
    ----------
    rows : iterable of ResultRow
        The experiment's rows (of the configurations of :func:`config_of`).
    step_times : mapping, optional
        ``row.key -> step times (s)`` of a run (:func:`read_step_logs`); the
        step times of a group pool those of its finished runs (``nan`` without any).

    Returns
    -------
    list of RobustnessStats
        In the order of :data:`~sqpbmpc.experiments.cases.ENV_NAMES` and :data:`CONFIGURATIONS`.
    """
    step_times = step_times or {}
    groups: dict[tuple[str, str], list[ResultRow]] = {}
    for r in rows:
        groups.setdefault((r.env, config_of(r)), []).append(r)
    order = {e: i for i, e in enumerate(ENV_NAMES)}
    out = []
    for (env, cfg), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], len(order)), kv[0][0],
                                                                 CONFIGURATIONS.index(kv[0][1]))):
        ok = [r for r in rs if r.ok]
        costs = [r.closed_loop_cost for r in ok]
        times = [np.asarray(step_times[r.key], dtype=float) for r in ok if r.key in step_times]
        pooled = np.concatenate(times) if times else np.zeros(0)
        out.append(RobustnessStats(
            env=env, config=cfg, runs=len(rs), finished=len(ok), cost_median=_pct(costs, 50),
            cost_p90=_pct(costs, 90), cost_worst=float(max(costs)) if costs else math.nan,
            cost_best=float(min(costs)) if costs else math.nan,
            successes=sum(1 for r in rs if r.ok and r.task_success), collisions=sum(1 for r in rs if r.collision),
            step_median_s=_pct(pooled, 50), step_p90_s=_pct(pooled, 90), steps=int(pooled.size)))
    return out


def step_time_ratios(stats: Sequence[RobustnessStats], slower: str = "ipopt",
                     faster: str = "multistart") -> dict[str, float]:
    """Per environment: the median step time of ``slower`` over that of ``faster`` (``nan`` if one is missing)."""
    by = {(s.env, s.config): s for s in stats}
    out = {}
    for env in dict.fromkeys(s.env for s in stats):
        a, b = by.get((env, slower)), by.get((env, faster))
        out[env] = (a.step_median_s / b.step_median_s if a is not None and b is not None and b.step_median_s > 0
                    else math.nan)
    return out


def paired_step_time_ratios(rows: Iterable[ResultRow], slower: str = "ipopt",
                            faster: str = "multistart") -> dict[str, float]:
    """Per environment: the median over the starts of one start's ratio of median step times.

    For each start where both configurations finished, the ``slower`` run's
    median step time over the ``faster`` run's (the rows'
    ``step_time_median_s``); the median of those ratios (``nan`` without a
    pair). The runs of one start ran close together in time, so this ratio
    is less moved by a machine whose load changes during the experiment than
    :func:`step_time_ratios`.
    """
    t: dict[tuple, float] = {}
    for r in rows:
        if r.ok:
            t[(r.env, config_of(r), start_of(r))] = r.step_time_median_s
    pairs: dict[str, list[float]] = {}
    for (env, cfg, start), v in t.items():
        if cfg == faster:
            pairs.setdefault(env, [])
            w = t.get((env, slower, start))
            if w is not None and v > 0:
                pairs[env].append(w / v)
    return {env: _pct(p, 50) for env, p in pairs.items()}


@dataclass
class Target:
    """One target in one environment: what it asks, what was measured, and whether it is met.

    Attributes
    ----------
    env : str
        Navigation environment.
    name : str
        What the target asks.
    measured : str
        The measured figures.
    met : bool or None
        ``None`` when it could not be measured (e.g. without CasADi).
    """

    env: str
    name: str
    measured: str
    met: bool | None

    @property
    def status(self) -> str:
        """``met``, ``**not met**`` or ``not measured`` (markdown)."""
        return "not measured" if self.met is None else ("met" if self.met else "**not met**")


def robustness_targets(rows: Iterable[ResultRow], stats: Sequence[RobustnessStats],
                       min_starts: int = TARGET_STARTS, speedup: float = 10.0) -> list[Target]:
    """The targets of the experiment, per environment, for the SQP with multi-start.

    1. at least ``min_starts`` starts;
    2. median closed-loop cost <= CasADi + IPOPT's, both over the starts where both finished;
    3. p90 of the cost <= 2 x the lowest cost reached from any start by any configuration;
    4. every run reaches the goal without collision (a failed run does not);
    5. IPOPT's median step time >= ``speedup`` x ours, in the same run.

    Targets 2 and 5 are ``not measured`` (``met = None``) without IPOPT's runs.
    """
    rows = list(rows)
    by = {(s.env, s.config): s for s in stats}
    cost = {(r.env, config_of(r), start_of(r)): r.closed_loop_cost for r in rows if r.ok}
    ratios = step_time_ratios(stats)
    out = []
    for env in dict.fromkeys(s.env for s in stats):
        ours = by.get((env, "multistart"))
        ipopt = by.get((env, "ipopt"))
        n = ours.runs if ours is not None else 0
        out.append(Target(env, f"at least {min_starts} starts", f"{n} starts", n >= min_starts))
        # 2. the medians over the same starts
        if ipopt is None or ours is None:
            out.append(Target(env, "median cost <= CasADi + IPOPT's (same starts)", "no IPOPT runs", None))
        else:
            starts = [s for (e, c, s) in cost if e == env and c == "multistart" and (env, "ipopt", s) in cost]
            if starts:
                m_ours = float(np.median([cost[(env, "multistart", s)] for s in starts]))
                m_ipopt = float(np.median([cost[(env, "ipopt", s)] for s in starts]))
                out.append(Target(env, "median cost <= CasADi + IPOPT's (same starts)",
                                  f"{fmt(m_ours, '.2f')} vs {fmt(m_ipopt, '.2f')} ({len(starts)} starts)",
                                  m_ours <= m_ipopt))
            else:
                out.append(Target(env, "median cost <= CasADi + IPOPT's (same starts)",
                                  "no start where both finished", False))
        # 3. the spread against the best route
        best = min((v for (e, _, _), v in cost.items() if e == env and math.isfinite(v)), default=math.nan)
        p90 = ours.cost_p90 if ours is not None else math.nan
        met3 = bool(math.isfinite(p90) and math.isfinite(best) and p90 <= 2.0 * best)
        out.append(Target(env, "p90 cost <= 2 x the lowest cost from any start",
                          f"p90 {fmt(p90, '.2f')} vs 2 x {fmt(best, '.2f')} = {fmt(2.0 * best, '.2f')}", met3))
        # 4. every run to the goal, none colliding
        succ = ours.successes if ours is not None else 0
        coll = ours.collisions if ours is not None else 0
        out.append(Target(env, "every run reaches the goal without collision",
                          f"{succ} of {n} reach it, {coll} collide", n > 0 and succ == n and coll == 0))
        # 5. the step time against IPOPT's
        r = ratios.get(env, math.nan)
        if ipopt is None or ours is None or not math.isfinite(r):
            out.append(Target(env, f"median MPC step >= {speedup:g}x faster than CasADi + IPOPT", "no IPOPT steps",
                              None))
        else:
            out.append(Target(env, f"median MPC step >= {speedup:g}x faster than CasADi + IPOPT",
                              f"{fmt(r, '.1f')}x ({fmt(ipopt.step_median_s, 'ms')} vs "
                              f"{fmt(ours.step_median_s, 'ms')} ms)", r >= speedup))
    return out


# ----------------------------------------------------------------------------- step logs
def read_step_logs(outdir, rows: Iterable[ResultRow]) -> tuple[dict, dict]:
    """The step logs of finished rows: ``(step times, trajectories)``, each by ``row.key``.

    Step times are the ``step_time_s`` column (s), trajectories the ``(x1,
    x2)`` columns (the state at every MPC step) as an ``(n, 2)`` array. Rows
    whose step log is missing are left out.
    """
    times, paths = {}, {}
    for r in rows:
        p = step_log_path(outdir, r)
        if not r.ok or not p.is_file():
            continue
        with p.open(newline="", encoding="utf-8") as f:
            data = list(csv.DictReader(f))
        times[r.key] = np.array([float(d["step_time_s"]) for d in data])
        paths[r.key] = np.array([[float(d["x1"]), float(d["x2"])] for d in data]).reshape(-1, 2)
    return times, paths


@dataclass
class RouteStats:
    """The runs of one configuration in one environment that took one route.

    Attributes
    ----------
    env : str
        Navigation environment.
    route : str
        :meth:`Environment.route <sqpbmpc.problems.navigation.Environment.route>` of the runs.
    config : str
        One of :data:`CONFIGURATIONS`.
    runs : int
        Finished runs on this route.
    cost_median, cost_best, cost_worst : float
        Median, smallest and largest closed-loop cost of those runs.
    """

    env: str
    route: str
    config: str
    runs: int
    cost_median: float
    cost_best: float
    cost_worst: float


def route_statistics(rows: Iterable[ResultRow], paths: Mapping[tuple, np.ndarray]) -> tuple[dict, list[RouteStats]]:
    """Each finished run's route, and the closed-loop costs grouped by environment, route and configuration.

    Parameters
    ----------
    rows : iterable of ResultRow
        The experiment's rows.
    paths : mapping
        ``row.key -> (n, 2)`` positions of a run (:func:`read_step_logs`); rows without one are left out.

    Returns
    -------
    routes : dict
        ``row.key -> route``.
    stats : list of RouteStats
        By environment (in the order of :data:`~sqpbmpc.experiments.cases.ENV_NAMES`), route, configuration.
    """
    from sqpbmpc.problems.navigation import ENVIRONMENTS

    routes: dict[tuple, str] = {}
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in rows:
        if r.ok and r.key in paths and r.env in ENVIRONMENTS and len(paths[r.key]) >= 2:
            routes[r.key] = ENVIRONMENTS[r.env].route(paths[r.key])
            groups.setdefault((r.env, routes[r.key], config_of(r)), []).append(r.closed_loop_cost)
    order = {e: i for i, e in enumerate(ENV_NAMES)}
    stats = [RouteStats(env, route, cfg, len(c), _pct(c, 50), float(min(c)), float(max(c)))
             for (env, route, cfg), c in sorted(groups.items(), key=lambda kv: (
                 order.get(kv[0][0], len(order)), kv[0][1], CONFIGURATIONS.index(kv[0][2])))]
    return routes, stats


def _obstacles(env: str) -> str:
    """The obstacles of an environment in the order of its route letters."""
    from sqpbmpc.problems.navigation import ENVIRONMENTS

    e = ENVIRONMENTS[env]
    return ", ".join([f"circle ({cx:g}, {cy:g})" for cx, cy, _ in e.circles]
                     + [f"wall ({a[0]:g}, {a[1]:g})-({b[0]:g}, {b[1]:g})" for a, b in e.walls])


# ----------------------------------------------------------------------------- report
def _figure(outdir: Path, rows: Sequence[ResultRow], paths: Mapping[tuple, np.ndarray]) -> str | None:
    from .plots import matplotlib_available, plot_route_bundles

    if not matplotlib_available() or not paths:  # matplotlib is the optional 'plot' extra
        return None
    panels: dict[str, list] = {}
    for r in rows:
        if r.key in paths:
            panels.setdefault(r.env, []).append((CONFIG_LABELS[config_of(r)], paths[r.key]))
    colors = {CONFIG_LABELS[k]: c for k, c in _COLORS.items()}
    fig = plot_route_bundles(panels, colors, title="Closed loops from every start (N = 2); dots: the starts")
    name = "trajectories.png"
    atomic_savefig(fig, outdir / name)
    return name


def write_robustness_report(outdir, rows: Sequence[ResultRow], settings: Mapping) -> dict:
    """Write ``report.md``, ``robustness.json`` and ``trajectories.png`` from the rows and their step logs.

    Parameters
    ----------
    outdir : path
        The experiment's folder (with ``results.csv`` and ``logs/``).
    rows : sequence of ResultRow
        The experiment's rows.
    settings : mapping
        ``quick``, ``starts`` (the list of starts), ``qp_solver``, ``casadi``
        (whether IPOPT ran), ``wall_time_s``, ``ran``, ``skipped``, ``executor``, ``command``;
        optionally ``problem_settings`` (the navigation settings changed in every run).

    Returns
    -------
    dict
        The content of ``robustness.json``: the settings, ``stats``,
        ``step_time_ratio`` (IPOPT / multi-start, per environment), ``routes``
        (each finished run's environment, start, configuration, route and
        cost), ``route_stats`` (:func:`route_statistics`), ``targets``.
    """
    outdir = Path(outdir)
    rows = list(rows)
    stats, targets, ratios, paths = _analyse(outdir, rows)
    routes, route_stats = route_statistics(rows, paths)
    fig = _figure(outdir, rows, paths)
    data = dict(version=__version__, machine=machine_line(), seed=SEED, perturbation=list(PERTURBATION),
                switches=SWITCHES, **dict(settings), stats=[asdict(s) for s in stats],
                step_time_ratio=ratios, step_time_ratio_geomean=geometric_mean(ratios.values()),
                paired_step_time_ratio=paired_step_time_ratios(rows),
                routes=[dict(env=r.env, start=list(start_of(r)), config=config_of(r), route=routes[r.key],
                             closed_loop_cost=r.closed_loop_cost) for r in rows if r.key in routes],
                route_stats=[asdict(s) for s in route_stats],
                targets=[dict(asdict(t), status=t.status.strip("*")) for t in targets])
    atomic_write_json(outdir / "robustness.json", data)
    _report(rows, stats, targets, ratios, fig, settings, routes, route_stats).write(outdir / "report.md")
    return data


def _analyse(outdir: Path, rows: list) -> tuple[list, list, dict, dict]:
    times, paths = read_step_logs(outdir, rows)
    stats = robustness_statistics(rows, times)
    return stats, robustness_targets(rows, stats), step_time_ratios(stats), paths


def _report(rows, stats, targets, ratios, fig, settings, routes, route_stats) -> Report:
    from sqpbmpc.problems.common import setting_text

    R = Report("Route robustness")
    starts = [tuple(s) for s in settings["starts"]]
    envs = list(dict.fromkeys(s.env for s in stats))
    failed = [r for r in rows if not r.ok]
    busy = sum(r.wall_time_s + (r.setup_time_s if r.ok else 0.0) for r in rows)
    R.paragraph(f"{machine_line()}; QP backend `{settings['qp_solver']}`; "
                f"{'quick' if settings.get('quick') else 'full'} run of {len(rows)} closed loops"
                + (f" ({len(failed)} failed)" if failed else "")
                + f": {settings.get('ran', len(rows))} run now in {fmt(settings.get('wall_time_s'), '.0f')} s on "
                f"{settings.get('executor', 'this process')}, {settings.get('skipped', 0)} resumed from "
                f"`results.csv`; the runs' own setup and closed-loop wall times add up to {fmt(busy, '.0f')} s. "
                f"Produced by `{settings.get('command')}`; every number comes from this run (`results.csv`, the "
                "step logs, `robustness.json`).")
    R.paragraph(f"Navigation with N = {SWITCHES} switches in {', '.join(envs)}, from {len(starts)} starts each: "
                f"the nominal start, then starts moved uniformly by up to {PERTURBATION[0]:g} m in x and y and "
                f"{PERTURBATION[2]:g} rad in heading (seed {SEED}, rounded to {_DECIMALS} decimals), the same "
                "in every environment. Each closed loop runs until the robot is within the goal tolerance "
                f"(at most {fmt(settings.get('duration_s') or 60.0, 'g')} s)"
                + ("" if not settings.get("problem_settings") else
                   "; every run with the navigation settings "
                   + ", ".join(f"`{k} = {setting_text(v)}`" for k, v in settings["problem_settings"].items())
                   + " in place of the defaults")
                + ". Configurations: **SQP + multi-start** "
                "(the default: the navigation scenario's "
                "`MultiStart`), **SQP, warm start only** (`multistart=False`), and **CasADi + IPOPT** on the "
                "same transcription and warm start"
                + ("." if settings.get("casadi") else
                   " — **not run: casadi is not installed**." if not settings.get("casadi_installed", True)
                   else " — not run (left out of this run)."))
    R.table(["start", "x (m)", "y (m)", "heading (rad)"],
            ([i, fmt(s[0], ".4f"), fmt(s[1], ".4f"), fmt(s[2], ".4f")] for i, s in enumerate(starts)))
    R.heading("Closed-loop cost over the starts")
    R.paragraph("Costs over the runs that finished; `success`: reached the goal without collision. Step times "
                "pool every MPC step of every run of the row (the warm-up step, which compiles and builds, is "
                "not part of a run). The runs are queued start by start, the three configurations of a start "
                "one after the other, so that all three meet the same load of the machine and their ratios "
                "are measured within this one run.")
    R.table(["environment", "configuration", "runs", "median", "p90", "worst", "best", "success", "collisions",
             "median step (ms)", "p90 step (ms)"],
            ([s.env, s.label, f"{s.finished}/{s.runs}", fmt(s.cost_median, ".2f"), fmt(s.cost_p90, ".2f"),
              fmt(s.cost_worst, ".2f"), fmt(s.cost_best, ".2f"), f"{s.successes}/{s.runs}", s.collisions,
              fmt(s.step_median_s, "ms"), fmt(s.step_p90_s, "ms")] for s in stats))
    _routes_section(R, envs, route_stats)
    by = {(s.env, s.config): s for s in stats}
    if any((e, "ipopt") in by for e in envs):
        R.heading("Step time against CasADi + IPOPT")
        paired = paired_step_time_ratios(rows)
        R.paragraph("Median step times pooled over every step of the environment's runs (as in the table "
                    "above), their ratio (what the target judges), and, as a check against the changing load of "
                    "the machine, the median over the starts of each start's own ratio (IPOPT's run against the "
                    "multi-start run of the same start, which ran close to it in time). Multi-start pays, per "
                    "step, the warm-started solve, one batched screening of its seeds and, where the best seed "
                    "screens promising, its refinement (a cold solve): the warm-start-only column is the SQP's "
                    "step without it.")
        R.table(["environment", "IPOPT median (ms)", "multi-start median (ms)", "warm start only median (ms)",
                 "IPOPT / multi-start", "median per-start ratio", "multi-start / warm start only"],
                ([e, fmt(getattr(by.get((e, "ipopt")), "step_median_s", None), "ms"),
                  fmt(getattr(by.get((e, "multistart")), "step_median_s", None), "ms"),
                  fmt(getattr(by.get((e, "warmonly")), "step_median_s", None), "ms"),
                  fmt(ratios.get(e), ".1f") + "x", fmt(paired.get(e), ".1f") + "x",
                  fmt(step_time_ratios(stats, "multistart", "warmonly").get(e), ".1f") + "x"] for e in envs))
        R.paragraph(f"Geometric mean of the IPOPT / multi-start ratios over the environments: "
                    f"{fmt(geometric_mean(ratios.values()), '.1f')}x.")
    R.heading("Targets")
    R.paragraph("For the SQP with multi-start, per environment. The lowest cost is over every start and every "
                "configuration of the environment; the median against IPOPT is over the starts where both "
                "finished.")
    R.table(["environment", "target", "measured", "status"], ([t.env, t.name, t.measured, t.status] for t in targets))
    unmet = [t for t in targets if t.met is False]
    R.paragraph(f"{sum(1 for t in targets if t.met)} of {len(targets)} targets met"
                + (f"; not met: {'; '.join(f'{t.env}, {t.name}: {t.measured}' for t in unmet)}." if unmet else "."))
    if fig is not None:
        R.figure(fig, "Every closed loop, coloured by configuration; obstacles red, goal green")
    R.heading("Every run")
    index = {s: i for i, s in enumerate(starts)}
    R.table(["environment", "start", "configuration", "closed-loop cost", "route", "success", "collision",
             "time to goal (s)", "min clearance (m)", "median step (ms)", "steps"],
            ([r.env, index.get(start_of(r), "?"), CONFIG_LABELS[config_of(r)],
              fmt(r.closed_loop_cost, ".2f") if r.ok else "**failed**", routes.get(r.key, "-"), r.task_success,
              r.collision,
              fmt(r.time_to_goal_s, ".1f"), fmt(r.min_clearance_m, ".3f"), fmt(r.step_time_median_s, "ms"), r.steps]
             for r in rows))
    if failed:
        R.heading("Failures")
        R.table(["case", "configuration", "reason"], ([r.case_id, r.config, r.failure_reason] for r in failed))
    return R


def _routes_section(R: Report, envs: Sequence[str], route_stats: Sequence[RouteStats]) -> None:
    if not route_stats:
        return
    R.heading("Routes")
    R.paragraph("The route of a run says on which side it passed each obstacle: one letter per obstacle, `l` "
                "where the obstacle lay on the robot's left, `r` on its right (`Environment.route`: the winding "
                "number of the path closed by its chord about each circle's centre and each wall's midpoint). "
                "Obstacles in letter order: "
                + "; ".join(f"{e}: {_obstacles(e)}" for e in envs if any(s.env == e for s in route_stats))
                + ". Each cell: runs on the route, median closed-loop cost (best-worst).")
    by = {(s.env, s.route, s.config): s for s in route_stats}
    cfgs = [c for c in CONFIGURATIONS if any(s.config == c for s in route_stats)]

    def cell(s: RouteStats | None) -> str:
        if s is None:
            return "-"
        return f"{s.runs}: {fmt(s.cost_median, '.2f')} ({fmt(s.cost_best, '.2f')}-{fmt(s.cost_worst, '.2f')})"

    R.table(["environment", "route", *(CONFIG_LABELS[c] for c in cfgs)],
            ([env, f"`{route}`", *(cell(by.get((env, route, c))) for c in cfgs)]
             for env, route in dict.fromkeys((s.env, s.route) for s in route_stats)))


# ----------------------------------------------------------------------------- the experiment
@dataclass
class RobustnessResult:
    """What :func:`run_robustness` did.

    Attributes
    ----------
    rows : list of ResultRow
        Every run's row, in case order.
    stats : list of RobustnessStats
        Per environment and configuration.
    targets : list of Target
        The targets (:func:`robustness_targets`).
    step_time_ratio : dict
        IPOPT's median step time over that of the SQP with multi-start, per environment.
    ran, skipped : int
        Runs made now; runs found in ``results.csv``.
    casadi : bool
        Whether CasADi + IPOPT ran.
    report : Path
        ``report.md``.
    """

    rows: list
    stats: list
    targets: list
    step_time_ratio: dict
    ran: int
    skipped: int
    casadi: bool
    report: Path = field(default_factory=Path)


def run_robustness(out="robustness", quick: bool = False, starts: int | None = None,
                   qp_solver=DEFAULT_QP_SOLVER, jobs: int = 1, force: bool = False,
                   echo: Callable[[str], None] = print, *, environments: Sequence[str] | None = None,
                   duration: float | None = None, casadi: bool | None = None,
                   settings: Mapping[str, Any] | None = None) -> RobustnessResult:
    """Run the experiment and write ``results.csv``, the step logs, ``report.md``, ``robustness.json`` and the figure.

    Parameters
    ----------
    out : path
        Output folder; a ``results.csv`` already there is resumed.
    quick : bool
        The forest alone from 3 starts (:func:`robustness_cases`).
    starts : int, optional
        Starts per environment (default 8; 3 with ``quick``).
    qp_solver : str or callable
        QP backend of the SQP.
    jobs : int
        Closed loops run in parallel processes.
    force : bool
        Start over: forget the rows of an earlier run in ``out``.
    echo : callable
        Where progress lines go.
    environments, duration, casadi
        Narrow the experiment (:func:`robustness_cases`).
    settings : mapping, optional
        Navigation settings changed in every run (:func:`robustness_cases`), e.g. ``{"n_rays": 32}``;
        the report names them.

    Returns
    -------
    RobustnessResult
    """
    from sqpbmpc.problems.common import setting_text

    from .casadi_baseline import casadi_available

    with_ipopt = casadi_available() if casadi is None else bool(casadi)
    if casadi is None and not with_ipopt:
        echo("casadi is not installed: CasADi + IPOPT is skipped (pip install 'sqpbmpc[casadi]')")
    changed = dict(settings or {})
    cases = robustness_cases(quick, starts, qp_solver, environments=environments, casadi=with_ipopt,
                             duration=duration, settings=changed)
    outdir = Path(out)
    if outdir.exists() and not outdir.is_dir():
        raise InvalidArgumentError(f"output path {outdir} exists and is not a folder")
    outdir.mkdir(parents=True, exist_ok=True)
    sweep = run_cases(cases, outdir / "results.csv", force=force, jobs=jobs, step_logs=outdir,
                      require_step_logs=True, echo=echo)
    n = (3 if quick else 8) if starts is None else starts
    envs = list(dict.fromkeys(str(c.env) for c in cases))
    command = " ".join(["sqpbmpc experiment robustness", *(["--quick"] if quick else []),
                        *(["--env", *envs] if environments is not None else []),
                        *([f"--starts {starts}"] if starts is not None else []),
                        *(f"--set {k}={setting_text(v)}" for k, v in changed.items()),
                        *(["--no-casadi"] if casadi is False else []), *([f"--jobs {jobs}"] if jobs > 1 else [])])
    meta = dict(quick=quick, starts=[list(s) for s in robustness_starts(n)], qp_solver=cases[0].backend,
                casadi=with_ipopt, casadi_installed=casadi_available(), environments=envs,
                problem_settings=changed, duration_s=duration, wall_time_s=sweep.wall_time_s, ran=sweep.ran,
                skipped=sweep.skipped, executor=sweep.executor, command=command)
    data = write_robustness_report(outdir, sweep.rows, meta)
    stats = [RobustnessStats(**s) for s in data["stats"]]
    targets = [Target(t["env"], t["name"], t["measured"], t["met"]) for t in data["targets"]]
    return RobustnessResult(sweep.rows, stats, targets, data["step_time_ratio"], sweep.ran, sweep.skipped,
                            with_ipopt, outdir / "report.md")

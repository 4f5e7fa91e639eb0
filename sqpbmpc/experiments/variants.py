"""Constraint variants of the reference problems: named sets of hard constraints and settings.

A variant adds constraints to a scenario's problem
(:meth:`~sqpbmpc.SwitchedProblem.with_constraints`) and may change its
settings; a :class:`~sqpbmpc.experiments.cases.Case` names its variant, so
that cases stay plain data that travel to worker processes.
``sqpbmpc experiment constrained`` (:mod:`sqpbmpc.experiments.constrained`)
runs every variant against its baseline.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np

from .. import symbolic
from ..constraints import LinearConstraint, dwell_time, rate_limit
from ..exceptions import InvalidArgumentError

__all__ = ["Variant", "variants", "variant", "CLEARANCE_MARGIN", "GOAL_TOLERANCE", "BASELINE"]

#: Hard clearance between the robot's centre and the sensed surface (m): the
#: robot radius (0.2) plus 0.25 m.
CLEARANCE_MARGIN = 0.45
#: The name of the variant without added constraints, which every other variant is compared with.
BASELINE = "baseline"


def _none(sc) -> tuple:
    return ()


@dataclass(frozen=True)
class Variant:
    """A named set of constraints (built per scenario) and problem-setting overrides.

    Attributes
    ----------
    name : str
        The variant's name (unique per problem).
    description : str
        One line for the report.
    build : callable
        ``build(scenario) -> tuple of constraints`` added to the scenario's problem.
    overrides : dict
        Settings of the problem builder that the variant changes.
    nonlinear : bool
        Whether it adds nonlinear constraints (the quick constrained
        experiment runs CasADi + IPOPT on these).
    """

    name: str
    description: str
    build: Callable = field(default=_none)
    overrides: dict = field(default_factory=dict)
    nonlinear: bool = False


#: Half-width of the orbit's goal region (m).
GOAL_TOLERANCE = 0.05


def _orbit_terminal(sc):
    r"""The goal region :math:`(\varrho - r_d)^2 - 0.05^2 \le 0` at the end of the plan, in the orbit's symbols."""
    from sqpbmpc.problems.orbit import STATE, orbit_expressions

    e = orbit_expressions(tuple(sc.params["center"]), float(sc.params["r_d"]))["offset"]
    return (symbolic.terminal_constraint(STATE, [e**2 - GOAL_TOLERANCE**2],
                                         name=f"end within {GOAL_TOLERANCE:g} m of the orbit"),)


def _clearance(sc):
    from sqpbmpc.problems.navigation import clearance_constraint

    return (clearance_constraint(CLEARANCE_MARGIN),)


def _tight_orbit_bounds(sc):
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
    lay = sc.problem.layout
    A = np.zeros((lay.n_intervals, lay.size))
    for i in range(lay.n_intervals):
        A[i, lay.offsets[i]] = 1.0
    return (LinearConstraint(A, np.full(lay.n_intervals, -np.inf), np.full(lay.n_intervals, 1.0), name="v <= 1"),)


def _dwell(seconds, sc):
    return (dwell_time(seconds),)


def _rates(limits, sc):
    return tuple(rate_limit(k, v) for k, v in limits)


def variants(problem: str) -> list[Variant]:
    """The variants compared on a problem (the first is the baseline).

    Raises
    ------
    InvalidArgumentError
        For a problem that is neither ``orbit`` nor ``navigation``.
    """
    base = Variant(BASELINE, "the paper's formulation: everything through costs")
    dwell = Variant("dwell time", "every interval lasts at least 0.5 s", partial(_dwell, 0.5))
    if problem == "orbit":
        return [base, dwell,
                Variant("rate limits", "|change| of w_orb and r between behaviors <= 0.5",
                        partial(_rates, ((2, 0.5), (3, 0.5)))),
                Variant("tighter bounds", "g_s <= 1.5 (instead of 3)", _tight_orbit_bounds),
                Variant("goal region", f"terminal constraint: plan ends within {GOAL_TOLERANCE:g} m of the orbit",
                        _orbit_terminal, nonlinear=True)]
    if problem == "navigation":
        return [base, dwell,
                Variant("rate limits", "|change of w| between arcs <= 1 rad/s", partial(_rates, ((1, 1.0),))),
                Variant("tighter bounds", "v <= 1 m/s (instead of 1.5)", _tight_nav_bounds),
                Variant("clearance + cost", f"hard clearance {CLEARANCE_MARGIN} m beside the obstacle cost",
                        _clearance, nonlinear=True),
                Variant("clearance only", f"hard clearance {CLEARANCE_MARGIN} m in place of the obstacle cost "
                        "(rho3 = 0)", _clearance, {"rho3": 0.0}, nonlinear=True)]
    raise InvalidArgumentError(f"unknown problem {problem!r}; choose from orbit, navigation")


def variant(problem: str, name: str) -> Variant:
    """The variant of a problem with this name.

    Raises
    ------
    InvalidArgumentError
        For a name that is not one of :func:`variants` of the problem.
    """
    for v in variants(problem):
        if v.name == name:
            return v
    raise InvalidArgumentError(f"unknown variant {name!r} of {problem}; choose from "
                               f"{', '.join(v.name for v in variants(problem))}")

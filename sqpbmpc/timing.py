"""Timing of cost and gradient evaluations: the figures behind ``sqpbmpc bench`` (its first tables).

One MPC step evaluates the cost and its gradient some 10 to 30 times, so these
two timings, and their ratio, decide whether a problem runs in real time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .exceptions import InvalidArgumentError
from .problem import SwitchedProblem

__all__ = ["time_evaluations"]


def _best_per_call(fun, number: int, repeat: int) -> tuple[float, float]:
    """Minimum and median over ``repeat`` runs of the mean time of ``number`` calls."""
    times = np.empty(repeat)
    for r in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fun()
        times[r] = (time.perf_counter() - start) / number
    return float(times.min()), float(np.median(times))


def time_evaluations(problem: SwitchedProblem, x0, t0: float, theta, tau, env: Any = None, *,
                     repeat: int = 7, min_time: float = 0.02) -> dict:
    """Time one cost evaluation and one cost-and-gradient evaluation of a plan.

    The plan is validated once, then :meth:`SwitchedProblem.evaluate` is
    timed, as the optimizers call it. Each timing calls it ``number`` times in
    a row, with ``number`` chosen so that a run lasts at least ``min_time``
    seconds, and keeps the best (and the median) of ``repeat`` runs: the best
    is the figure least disturbed by other load on the machine.

    Parameters
    ----------
    problem : SwitchedProblem
        The problem (with or without a compiled model).
    x0, t0, theta, tau, env
        The plan, as for :meth:`SwitchedProblem.cost`.
    repeat : int, default 7
        Timed runs per figure.
    min_time : float, default 0.02
        Minimum duration of one run (s).

    Returns
    -------
    dict
        ``problem`` (name), ``compiled`` (whether the compiled kernels ran),
        ``n_intervals``, ``steps_per_interval``, ``first_call_s`` (the first
        cost-and-gradient call, validation included: it holds the JIT
        compilation when the compiled kernels are first used in the process),
        ``cost_s`` and ``gradient_s`` (best seconds per call),
        ``cost_median_s`` and ``gradient_median_s``, ``gradient_over_cost``
        (ratio of the best times), ``forward_s`` and ``backward_s`` (best
        seconds in the simulation and in the adjoint sweep of a gradient
        call), ``number`` and ``repeat``.

    Raises
    ------
    InvalidArgumentError
        For an invalid plan or invalid ``repeat``/``min_time``.
    SimulationError
        If the plan's simulation is not finite.
    """
    if isinstance(repeat, bool) or not isinstance(repeat, (int, np.integer)) or repeat < 1:
        raise InvalidArgumentError(f"repeat must be an integer >= 1, got {repeat!r}")
    if not (isinstance(min_time, (int, float, np.floating)) and np.isfinite(min_time) and min_time >= 0):
        raise InvalidArgumentError(f"min_time must be a finite number >= 0, got {min_time!r}")
    start = time.perf_counter()
    problem.gradient(x0, t0, theta, tau, env)
    first = time.perf_counter() - start

    t0 = float(t0)
    x = problem.validate_state(x0)
    z = np.concatenate((problem.validate_theta(theta), problem.validate_tau(tau, t0)))

    def cost():
        return problem.evaluate(x, t0, z, env)

    def grad():
        return problem.evaluate(x, t0, z, env, gradient=True)

    start = time.perf_counter()
    ev = grad()
    once = max(time.perf_counter() - start, 1e-9)
    number = max(1, int(np.ceil(min_time / once)))
    cost_best, cost_median = _best_per_call(cost, number, repeat)
    grad_best, grad_median = _best_per_call(grad, number, repeat)
    parts = [grad() for _ in range(max(3, repeat))]
    compiled = problem.compiled is not None and problem.compiled.env_array(env) is not None
    return {
        "problem": problem.name,
        "compiled": bool(compiled),
        "n_intervals": problem.n_intervals,
        "steps_per_interval": problem.steps_per_interval,
        "first_call_s": first,
        "cost_s": cost_best,
        "gradient_s": grad_best,
        "cost_median_s": cost_median,
        "gradient_median_s": grad_median,
        "gradient_over_cost": grad_best / cost_best,
        "forward_s": min(p.time_forward for p in parts + [ev]),
        "backward_s": min(p.time_backward for p in parts + [ev]),
        "number": number,
        "repeat": int(repeat),
    }

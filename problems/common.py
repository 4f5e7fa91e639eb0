"""What a reference problem hands to the closed loop."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sqpbmpc import SwitchedProblem


@dataclass(frozen=True)
class Scenario:
    """A problem with everything its closed-loop run needs.

    Attributes
    ----------
    name : str
        ``"orbit"`` or ``"navigation"``.
    problem : SwitchedProblem
        The switched problem solved at every MPC step.
    x0 : ndarray
        Initial state of the robot.
    theta0 : list of ndarray
        Initial parameters of every interval.
    dt : float
        Control period.
    duration : float
        Length of the closed-loop run (s).
    sense : callable
        ``sense(x) -> env``: the sensor data :math:`O(t_0)` at state ``x``.
    clearance : callable or None
        ``clearance(p) -> float``: distance from position ``p`` to the nearest
        obstacle surface (``None`` when there are no obstacles).
    robot_radius : float
        Radius used for collision checks.
    controls : callable or None
        ``controls(x, theta) -> (v, omega)``: the unicycle input a behavior
        applies (for logs and plots).
    params : dict
        The numbers the problem was built with (weights, radii, goal, ...).
    env_filter : callable or None
        ``env_filter(env) -> (env, note)``: the cleaning of raw sensor data
        that :class:`~sqpbmpc.MPCController` applies before planning (its
        ``env_filter`` argument); ``None`` when the data need none.
    """

    name: str
    problem: SwitchedProblem
    x0: np.ndarray
    theta0: list
    dt: float
    duration: float
    sense: Callable[[np.ndarray], Any]
    clearance: Callable[[np.ndarray], float] | None = None
    robot_radius: float = 0.0
    controls: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    params: dict = field(default_factory=dict)
    env_filter: Callable[[Any], tuple] | None = None

    def initial_tau(self, t0: float = 0.0) -> np.ndarray:
        """Switch times evenly spaced over the horizon starting at ``t0``."""
        N = self.problem.n_switches
        return t0 + self.problem.horizon * np.arange(1, N + 1) / (N + 1)

"""What a reference problem hands to the closed loop."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sqpbmpc import InvalidArgumentError, MultiStart, SwitchedProblem
from sqpbmpc._validation import finite_float, float_vector, integer


def setting_text(value: Any) -> str:
    """A setting's value as the command line's ``--set KEY=VALUE`` takes it: a tuple as comma-separated numbers."""
    return ",".join(repr(v) for v in value) if isinstance(value, tuple) else repr(value)


def settings(kind: str, defaults: dict, overrides: dict) -> dict:
    """The defaults updated by the overrides, after checking every override against its default.

    A setting whose default is a number must be a finite real number (an
    integer where the default is one), one whose default is a tuple an array of
    finite numbers of the same length; anything else must have the default's
    type. Ranges are checked where the values are used (the problem, the
    controller).

    Raises
    ------
    InvalidArgumentError
        For an unknown setting or a value of the wrong kind.
    """
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise InvalidArgumentError(f"unknown {kind} setting(s): {sorted(unknown)}")
    for key, value in overrides.items():
        d = defaults[key]
        name = f"{kind} setting {key}"
        if isinstance(d, bool) or not isinstance(d, (int, float, tuple)):
            if not isinstance(value, type(d)):
                raise InvalidArgumentError(f"{name} must be a {type(d).__name__}, got {value!r}; the default is {d!r}")
            continue
        try:
            if isinstance(d, tuple):
                arr = float_vector(value, name, InvalidArgumentError)
                if arr.shape != (len(d),):
                    raise InvalidArgumentError(f"{name} must have {len(d)} components, got {arr.shape[0]}")
            elif isinstance(d, int):
                integer(value, name, InvalidArgumentError)
            else:
                finite_float(value, name, InvalidArgumentError)
        except InvalidArgumentError as exc:
            raise InvalidArgumentError(f"{exc}; the default is {d!r}") from None
    return {**defaults, **overrides}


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
    multistart : MultiStart or None
        The multi-start plans that pay for this problem
        (:class:`~sqpbmpc.MultiStart`, the controller's ``multistart``
        argument; the experiments use it by default): ``None`` when the warm
        start alone does as well.
    safe_plan : callable or None
        ``safe_plan(x, t, env) -> (theta, tau)``: a plan known to satisfy hard
        nonlinear constraints where one exists, the controller's fallback for
        a plan that violates them (:class:`~sqpbmpc.MPCController`'s
        ``safe_plan`` argument; the experiments pass it). ``None`` when the
        problem has none (the orbit); for navigation, stop
        (:func:`~sqpbmpc.problems.navigation.stop_plan`).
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
    multistart: MultiStart | None = None
    safe_plan: Callable[[np.ndarray, float, Any], tuple] | None = None

    def initial_tau(self, t0: float = 0.0) -> np.ndarray:
        """Switch times evenly spaced over the horizon starting at ``t0``."""
        N = self.problem.n_switches
        return t0 + self.problem.horizon * np.arange(1, N + 1) / (N + 1)

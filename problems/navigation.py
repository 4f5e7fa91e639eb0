r"""The navigation problem: constant-velocity arcs among sensed obstacles (paper Section IV).

Behavior: :math:`\theta_i = (v, \omega)` held constant on each interval. The
robot sees only the points :math:`o_k` where its 16 range rays (angles
:math:`x_3 + 2\pi k/16`, range 3 m) first meet an obstacle. Costs

.. math::

    L = \tfrac{\rho_1}{2}(v - v_d)^2 + \tfrac{\rho_2}{2}\omega^2
        + \rho_3 \sum_k e^{-\rho_4 |p - o_k|^2}, \qquad
    \Psi = \tfrac{\rho_5}{2}|p(t_0 + \Delta) - x_g|^2 .

The model is written once, as the SymPy expressions of
:func:`navigation_expressions`, the obstacle term as a
:func:`sqpbmpc.symbolic.env_sum` over the rows of the environment, which is
the scan, an ``(m, 2)`` float array (``m`` may be 0); :mod:`sqpbmpc.symbolic`
generates the exact derivatives, the plain functions, the compiled kernels
and (for the CasADi baseline) the CasADi expressions from them.

Raw scans from a real sensor may hold faulty points; :func:`clean_scan` is the
policy that makes them usable (non-finite and duplicated points are dropped),
and the scenario hands it to :class:`~sqpbmpc.MPCController` as its
``env_filter``. The costs themselves do not filter (they run thousands of times
per step): a scan with a NaN given to them directly makes the simulation
non-finite, which the problem reports as a :class:`~sqpbmpc.SimulationError`,
never as a NaN cost.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import sympy as sp

from sqpbmpc import InvalidArgumentError, MultiStart, SwitchedProblem, symbolic
from sqpbmpc._validation import non_negative_float, non_negative_int
from sqpbmpc.jit import use_compiled

from .common import Scenario, settings

__all__ = ["Environment", "ENVIRONMENTS", "navigation_problem", "navigation_expressions", "navigation_parts",
           "NAVIGATION_DEFAULTS", "STATE", "PARAMS", "range_scan", "clean_scan", "mirror_arc", "scan_segments",
           "segment_rows", "segment_bound", "SEGMENT", "clearance_expression", "clearance_constraint", "stop_plan",
           "surface_distance"]

#: Defaults of ``spec/problems.md``, section 2.
NAVIGATION_DEFAULTS = dict(
    v_d=1.0,
    rho1=1.0,
    rho2=0.5,
    rho3=50.0,
    rho4=4.0,
    rho5=2.0,
    steps_per_interval=20,
    horizon=3.0,
    dt=0.1,
    duration=60.0,
    x0=(0.0, 0.0, 0.0),
    theta_lower=(0.0, -2.0),
    theta_upper=(1.5, 2.0),
    theta_init=(1.0, 0.0),
    n_rays=16,
    sensor_range=3.0,
    robot_radius=0.2,
    goal_tolerance=0.3,
)


@dataclass(frozen=True)
class Environment:
    """Obstacles (circles and wall segments) and a goal.

    Attributes
    ----------
    name : str
        Label.
    goal : tuple of float
        Goal position :math:`x_g`.
    circles : tuple of (cx, cy, radius)
        Circular obstacles.
    walls : tuple of ((ax, ay), (bx, by))
        Wall segments.
    """

    name: str
    goal: tuple
    circles: tuple = ()
    walls: tuple = ()

    def clearance(self, p) -> float:
        """Distance from ``p`` to the nearest obstacle surface (negative inside a circle)."""
        p = np.asarray(p, dtype=float)[:2]
        d = np.inf
        for cx, cy, r in self.circles:
            d = min(d, float(np.hypot(p[0] - cx, p[1] - cy) - r))
        for a, b in self.walls:
            a = np.asarray(a, dtype=float)
            b = np.asarray(b, dtype=float)
            ab = b - a
            t = np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0)
            d = min(d, float(np.linalg.norm(p - (a + t * ab))))
        return d

    def landmarks(self) -> np.ndarray:
        """One reference point per obstacle, circles first, then walls: a circle's centre, a wall's midpoint.

        Returns
        -------
        ndarray, shape (n_obstacles, 2)
        """
        pts = [(cx, cy) for cx, cy, _ in self.circles]
        pts += [((a[0] + b[0]) / 2, (a[1] + b[1]) / 2) for a, b in self.walls]
        return np.array(pts, dtype=float).reshape(-1, 2)

    def route(self, path) -> str:
        r"""The route of a path: on which side it passes each obstacle, one letter per :meth:`landmarks` point.

        ``"l"`` where the obstacle lies on the robot's left as it passes,
        ``"r"`` on its right. Two collision-free paths between the same ends
        with the same letters are homotopic in the plane punctured at the
        landmarks, so the letters name the route (for ``gap``, ``"rl"`` is
        through the gap and ``"rr"`` over the upper wall). The side follows
        from the chord :math:`c` from the first point :math:`p_0` to the last
        :math:`p_e`: a landmark :math:`o` lies left of the chord when
        :math:`(p_e - p_0) \times (o - p_0) > 0`, and the path passes it on
        the chord's side exactly when the winding number of the closed
        polygon (the path, then the chord back to :math:`p_0`) about
        :math:`o` is zero (Sunday's crossing rule).

        Parameters
        ----------
        path : array_like, shape (n, 2) or (n, >= 2)
            Positions along the path (further state columns are ignored), n >= 2.

        Returns
        -------
        str
            ``len(self.landmarks())`` letters, ``""`` without obstacles.

        Raises
        ------
        InvalidArgumentError
            For fewer than two finite positions.
        """
        P = np.asarray(path, dtype=float)
        if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] < 2 or not np.all(np.isfinite(P[:, :2])):
            raise InvalidArgumentError(f"a route needs at least two finite positions (n, 2), got shape {P.shape}")
        P = P[:, :2]
        a, b = P, np.roll(P, -1, axis=0)  # the edges of the closed polygon; the last one is the chord
        chord = P[-1] - P[0]
        letters = []
        for o in self.landmarks():
            left = (b[:, 0] - a[:, 0]) * (o[1] - a[:, 1]) - (o[0] - a[:, 0]) * (b[:, 1] - a[:, 1])
            up = (a[:, 1] <= o[1]) & (b[:, 1] > o[1]) & (left > 0)
            down = (a[:, 1] > o[1]) & (b[:, 1] <= o[1]) & (left < 0)
            winding = int(up.sum()) - int(down.sum())
            chord_left = chord[0] * (o[1] - P[0, 1]) - chord[1] * (o[0] - P[0, 0]) > 0
            letters.append("l" if chord_left == (winding == 0) else "r")
        return "".join(letters)


ENVIRONMENTS = {
    "forest": Environment(
        "forest",
        goal=(10.0, 0.0),
        circles=((3.0, 0.3, 0.6), (5.0, -1.2, 0.7), (6.5, 1.0, 0.6), (8.0, -0.2, 0.5), (4.5, 2.2, 0.5)),
    ),
    "gap": Environment(
        "gap",
        goal=(10.0, 2.5),
        walls=(((5.0, -4.0), (5.0, -0.6)), ((5.0, 0.6), (5.0, 4.0))),
    ),
    "zigzag": Environment(
        "zigzag",
        goal=(10.0, 3.0),
        circles=((8.5, 1.5, 0.5),),
        walls=(((3.0, -2.0), (3.0, 1.5)), ((6.5, 4.5), (6.5, 1.0))),
    ),
}


def range_scan(env: Environment, x, n_rays: int = 16, max_range: float = 3.0) -> np.ndarray:
    """The points where the robot's range rays first meet an obstacle.

    Parameters
    ----------
    env : Environment
        The obstacles.
    x : array_like
        Robot state ``(x1, x2, heading)``.
    n_rays : int
        Rays at angles ``heading + 2 pi k / n_rays``.
    max_range : float
        Sensor range; a ray that meets nothing within it returns no point.

    Returns
    -------
    ndarray, shape (m, 2)
        The hit points, ``m <= n_rays`` (possibly zero).
    """
    x = np.asarray(x, dtype=float)
    p = x[:2]
    ang = x[2] + 2.0 * np.pi * np.arange(n_rays) / n_rays
    dirs = np.stack((np.cos(ang), np.sin(ang)), axis=1)
    t_hit = np.full(n_rays, np.inf)
    for cx, cy, r in env.circles:
        m = p - np.array([cx, cy])
        bq = dirs @ m
        cq = m @ m - r * r
        disc = bq * bq - cq
        ok = disc >= 0.0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t1 = -bq - sq
        t2 = -bq + sq
        t = np.where(t1 >= 0.0, t1, np.where(t2 >= 0.0, 0.0, np.inf))
        t_hit = np.minimum(t_hit, np.where(ok, t, np.inf))
    for a, b in env.walls:
        a = np.asarray(a, dtype=float)
        e = np.asarray(b, dtype=float) - a
        denom = dirs[:, 0] * e[1] - dirs[:, 1] * e[0]
        w = a - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * e[1] - w[1] * e[0]) / denom
            u = (w[0] * dirs[:, 1] - w[1] * dirs[:, 0]) / denom
        ok = (np.abs(denom) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        t_hit = np.minimum(t_hit, np.where(ok, t, np.inf))
    hit = t_hit <= max_range
    return p + t_hit[hit, None] * dirs[hit]


def clean_scan(scan) -> tuple[np.ndarray, str]:
    r"""A raw scan made usable by the navigation costs, and a note of what was removed.

    The policy, point by point (a point is a row ``(x, y)``):

    - a point with a NaN coordinate is dropped: it carries no position;
    - a point with an infinite coordinate is dropped: it is infinitely far
      away, so it adds exactly :math:`e^{-\infty} = 0` to the cost, but its
      gradient term would be :math:`0 \cdot \infty = \mathrm{NaN}`;
    - a point equal to an earlier one is dropped (the first is kept): an
      obstacle point reported twice is one point, and would otherwise be
      repelled from twice as strongly.

    ``None`` and an empty array are the empty scan (no obstacle in range).
    The remaining points keep their order (the ray order that
    :func:`scan_segments` relies on), and a clean scan (finite, distinct
    points) comes back with the same values in the same order, so it gives
    exactly the same costs.

    Parameters
    ----------
    scan : array_like, shape (m, 2), or None
        Sensed obstacle points.

    Returns
    -------
    points : ndarray, shape (m', 2)
        The usable points, C-contiguous float64, ``m' <= m``.
    note : str
        ``""`` if nothing was dropped, else what was dropped.

    Raises
    ------
    InvalidArgumentError
        If ``scan`` is not an array of numbers of shape ``(m, 2)``: a malformed
        scan is rejected whole (the controller then holds its previous plan)
        rather than guessed at.

    Examples
    --------
    >>> pts, note = clean_scan([[1.0, 2.0], [np.nan, 0.0], [1.0, 2.0], [np.inf, 1.0]])
    >>> pts
    array([[1., 2.]])
    >>> note
    'dropped 2 non-finite and 1 duplicated of 4 scan points'
    """
    if scan is None:
        return np.zeros((0, 2)), ""
    try:
        pts = np.array(scan, dtype=np.float64, order="C")
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"the scan must be an (m, 2) array of numbers: {exc}") from exc
    if pts.size == 0:
        return np.zeros((0, 2)), ""
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InvalidArgumentError(f"the scan must be an (m, 2) array of points, got shape {pts.shape}")
    m = pts.shape[0]
    finite = np.all(np.isfinite(pts), axis=1)
    n_bad = m - int(finite.sum())
    if n_bad:
        pts = pts[finite]
    # The first of each run of equal points: a stable sort keeps a run in scan order (what np.unique's
    # return_index gives, at a fraction of its cost on scans of a few dozen points).
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    ranked = pts[order]
    first = order[np.concatenate(([True], np.any(ranked[1:] != ranked[:-1], axis=1)))] if order.size else order
    n_dup = pts.shape[0] - first.size
    if n_dup:
        pts = pts[np.sort(first)]
    if not (n_bad or n_dup):
        return pts, ""
    parts = ([f"{n_bad} non-finite"] if n_bad else []) + ([f"{n_dup} duplicated"] if n_dup else [])
    return np.ascontiguousarray(pts), f"dropped {' and '.join(parts)} of {m} scan points"


#: The state symbols: position :math:`(x_1, x_2)` and heading :math:`x_3`.
STATE = sp.symbols("x1 x2 x3", real=True)
#: The arc's parameter symbols :math:`(v, \omega)`.
PARAMS = sp.symbols("v omega", real=True)


def navigation_expressions(goal=(10.0, 0.0), v_d=1.0, rho1=1.0, rho2=0.5, rho3=50.0, rho4=4.0,
                           rho5=2.0) -> dict[str, sp.Expr | tuple]:
    r"""The navigation model's SymPy expressions in :data:`STATE` and :data:`PARAMS` (the module formulas).

    Returns
    -------
    dict
        ``"dynamics"``: :math:`f = (v\cos x_3, v\sin x_3, \omega)`;
        ``"running"``: :math:`L`, with the obstacle term
        :math:`\rho_3 \sum_k e^{-\rho_4 |p - o_k|^2}` summed over the scan's rows;
        ``"terminal"``: :math:`\Psi`.
    """
    x1, x2, x3 = STATE
    v, w = PARAMS
    ox, oy = sp.symbols("o_x o_y", real=True)
    bumps = symbolic.env_sum((ox, oy), sp.exp(-float(rho4) * ((x1 - ox) ** 2 + (x2 - oy) ** 2)))
    return {
        "dynamics": (v * sp.cos(x3), v * sp.sin(x3), w),
        "running": float(rho1) / 2 * (v - float(v_d)) ** 2 + float(rho2) / 2 * w**2 + float(rho3) * bumps,
        "terminal": float(rho5) / 2 * ((x1 - float(goal[0])) ** 2 + (x2 - float(goal[1])) ** 2),
    }


@functools.lru_cache(maxsize=None)
def navigation_parts(goal=(10.0, 0.0), v_d=1.0, rho1=1.0, rho2=0.5, rho3=50.0, rho4=4.0, rho5=2.0) -> tuple:
    """The symbolic arc behavior, running and terminal cost (memoized by the numbers).

    Returns
    -------
    behavior : SymbolicBehavior
    running : SymbolicRunningCost
    terminal : SymbolicTerminalCost
    """
    ex = navigation_expressions(goal, v_d, rho1, rho2, rho3, rho4, rho5)
    return (symbolic.behavior(STATE, PARAMS, ex["dynamics"], name="constant-velocity arc"),
            symbolic.running_cost(STATE, PARAMS, ex["running"]),
            symbolic.terminal_cost(STATE, ex["terminal"]))


def navigation_problem(env: str | Environment = "forest", n_switches: int = 2, compiled: bool | None = None,
                       **overrides) -> Scenario:
    """Build the navigation scenario in one of the environments.

    Parameters
    ----------
    env : str or Environment, default "forest"
        ``"forest"``, ``"gap"``, ``"zigzag"``, or an :class:`Environment`.
    n_switches : int, default 2
        ``N``.
    compiled : bool or None, default None
        Run the generated numba kernels (``True``), the generated NumPy
        functions only (``False``), or ``None``: the kernels when numba is
        installed. Both paths give the same numbers to rounding.
    **overrides
        Any key of :data:`NAVIGATION_DEFAULTS`.

    Returns
    -------
    Scenario
        The problem (its ``env`` argument is the scan, an ``(m, 2)`` array),
        initial state and plan, the sensor model, the clearance function,
        :func:`clean_scan` as the ``env_filter`` for raw sensor data, the
        multi-start plans that make the route robust to the start
        (``MultiStart(samples=8, mirror=mirror_arc)``, see :class:`~sqpbmpc.MultiStart`),
        and :func:`stop_plan` as the ``safe_plan`` for a hard clearance
        (:func:`clearance_constraint`).
    """
    if isinstance(env, str):
        if env not in ENVIRONMENTS:
            raise InvalidArgumentError(f"unknown environment {env!r}; choose from {sorted(ENVIRONMENTS)}")
        env = ENVIRONMENTS[env]
    if not isinstance(env, Environment):
        raise InvalidArgumentError(f"env must be a name or an Environment, not {type(env).__name__}")
    unknown = set(overrides) - set(NAVIGATION_DEFAULTS)
    if unknown:
        raise InvalidArgumentError(f"unknown navigation setting(s): {sorted(unknown)}")
    n_switches = non_negative_int(n_switches, "n_switches", InvalidArgumentError)
    p = settings("navigation", NAVIGATION_DEFAULTS, overrides)
    behavior, running, terminal = navigation_parts(
        tuple(float(g) for g in env.goal), float(p["v_d"]), *(float(p[f"rho{k}"]) for k in range(1, 6))
    )
    problem = SwitchedProblem(
        [behavior] * (n_switches + 1),
        running,
        terminal,
        horizon=p["horizon"],
        params_lower=np.asarray(p["theta_lower"], dtype=float),
        params_upper=np.asarray(p["theta_upper"], dtype=float),
        steps_per_interval=int(p["steps_per_interval"]),
        name=f"navigation {env.name} (N={n_switches})",
        compiled=None if use_compiled(compiled) else False,
    )
    n_rays, rng = int(p["n_rays"]), float(p["sensor_range"])
    theta0 = [np.asarray(p["theta_init"], dtype=float) for _ in range(n_switches + 1)]
    return Scenario(
        name="navigation",
        problem=problem,
        x0=np.asarray(p["x0"], dtype=float),
        theta0=theta0,
        dt=float(p["dt"]),
        duration=float(p["duration"]),
        sense=lambda x: range_scan(env, x, n_rays, rng),
        clearance=env.clearance,
        robot_radius=float(p["robot_radius"]),
        controls=lambda x, theta: np.asarray(theta, dtype=float),
        params={**p, "env": env.name, "goal": tuple(env.goal)},
        env_filter=clean_scan,
        multistart=MultiStart(samples=8, mirror=mirror_arc, promising=1.5),
        safe_plan=stop_plan(problem),
    )


def stop_plan(problem: SwitchedProblem):
    r"""The navigation problem's safe plan: stop, :math:`v = \omega = 0` on every interval.

    Returns ``safe_plan(x, t, env) -> (theta, tau)`` for
    :class:`~sqpbmpc.MPCController`: every interval gets :math:`(v, \omega) = (0, 0)`
    clipped into the problem's parameter bounds (the defaults allow
    :math:`v = 0`), and the switch times are evenly spaced over the horizon,
    :math:`\tau_i = t + i \Delta / (N + 1)` (with the robot at rest they do
    not move it; evenly spaced they meet the scenario's first-interval
    minimum and the dwell times of the constrained variants; the controller
    rejects the plan, and says so, where they do not).

    With :math:`v = 0` the robot stays at ``x``, so the plan meets a hard
    clearance (:func:`clearance_constraint`) exactly when the current position
    does, against the current scan: the controller checks the constraint at
    every node (:func:`sqpbmpc.mpc.nonlinear_violation`), not its KS aggregate,
    which for the ``K = 60`` equal node values of a robot at rest exceeds
    them by :math:`\log K/\rho` (with :math:`\rho = 200` the aggregate would
    refuse the stop plan up to a distance of 0.472 m for a margin of 0.45 m).
    A robot inside the margin has no plan known to meet it: the controller
    then applies the least-violating plan and flags the step
    (``safe = "none"``).

    Parameters
    ----------
    problem : SwitchedProblem
        The navigation problem (its bounds, horizon and number of switches).

    Examples
    --------
    >>> sc = navigation_problem("forest", 2)
    >>> theta, tau = sc.safe_plan(sc.x0, 1.0, sc.sense(sc.x0))
    >>> [th.tolist() for th in theta], tau.tolist()
    ([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], [2.0, 3.0])
    """
    lay = problem.layout
    theta = lay.unpack_theta(np.clip(np.zeros(lay.n_theta), problem.params_lower, problem.params_upper))
    N, H = problem.n_switches, problem.horizon

    def safe_plan(x, t, env):
        return [th.copy() for th in theta], t + H * np.arange(1, N + 1) / (N + 1)

    return safe_plan


def mirror_arc(theta: np.ndarray, i: int) -> np.ndarray:
    r"""The mirrored arc :math:`(v, \omega) \mapsto (v, -\omega)`: the other side of an obstacle.

    The ``mirror`` of the scenario's :class:`~sqpbmpc.MultiStart` (a plan turning
    left around an obstacle becomes one turning right).
    """
    return np.array([theta[0], -theta[1]])


def scan_segments(points: np.ndarray, join: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle surface seen by a scan: its points, and segments joining neighbours.

    Consecutive hit points (in ray order, wrapping around) closer than ``join``
    are taken to lie on the same surface and joined by a segment; every point is
    also kept as a segment of length zero. A gap wider than ``join`` between two
    hits stays open, so the 1.2 m gap of the ``gap`` environment is not closed.

    Returns
    -------
    a, b : ndarray, shape (k, 2)
        Segment end points.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return pts, pts
    nxt = np.roll(pts, -1, axis=0)
    near = np.hypot(*(nxt - pts).T) < join
    return np.vstack((pts, pts[near])), np.vstack((pts, nxt[near]))


def segment_rows(points, join: float = 0.8) -> np.ndarray:
    """The rows ``(a_x, a_y, b_x, b_y)`` of the segments :func:`scan_segments` makes of a scan.

    The one preparation of the scan for the hard clearance
    (:func:`clearance_constraint`): the SQP's constraint functions and the
    CasADi baseline's NLP parameters are both filled from it.

    Returns
    -------
    ndarray, shape (k, 4)
        One segment per row (``k = 0`` for an empty scan or ``None``).
    """
    if points is None:
        return np.zeros((0, 4))
    a, b = scan_segments(points, join)
    return np.hstack((a, b))


def surface_distance(p, points, join: float = 0.8) -> float:
    r"""The distance from the point ``p`` (x, y) to the sensed surface: the nearest of the scan's segments.

    :math:`\min_k \operatorname{dist}(p, [a_k, b_k]) = \sqrt{-\max_k c_k}` with :math:`c_k` the
    clearance of :func:`clearance_expression` for the margin 0 at the rows of :func:`segment_rows`:
    the same expression the hard clearance (:func:`clearance_constraint`) keeps below zero at the
    plan's nodes. ``inf`` for an empty scan.
    """
    con = _distance_constraint(float(join))
    if not len(con.rows(points)):
        return math.inf
    X = np.zeros((1, len(STATE)))
    X[0, :2] = np.asarray(p, dtype=float)[:2]
    c = con.node_values(X, [np.zeros(len(PARAMS))], np.zeros(1, dtype=np.int64), points)
    return math.sqrt(max(0.0, -float(c.max())))


@functools.lru_cache(maxsize=None)
def _distance_constraint(join: float) -> symbolic.SymbolicPathConstraint:
    """The clearance with margin 0 (its values are minus the squared distances), once per join spacing."""
    return clearance_constraint(0.0, join)


def segment_bound(n_points: int) -> int:
    """The most segments :func:`scan_segments` makes of ``n_points`` points: each point, and each neighbour pair."""
    return 2 * int(n_points)


def clearance_constraint(margin: float, join: float = 0.8, rho: float = 200.0,
                         compiled: bool | None = None) -> symbolic.SymbolicPathConstraint:
    r"""Hard clearance from the sensed obstacle surface along the whole plan.

    At every grid node, :math:`c_k = m^2 - \operatorname{dist}(p, \sigma_k)^2 \le 0` for every
    segment :math:`\sigma_k = [a_k, b_k]` of :func:`scan_segments` (``env`` is the scan; the
    rows are :func:`segment_rows`), KS-aggregated (see :mod:`sqpbmpc.constraints`), with

    .. math::

        e = b - a,\quad s = \min\Bigl(\max\Bigl(\frac{(p - a)\cdot e}{|e|^2}, 0\Bigr), 1\Bigr)
        \ (s = 0 \text{ if } e = 0),\quad
        \operatorname{dist}(p, \sigma)^2 = |p - a - s e|^2 ,

    and :math:`c = -m^2` at every node when the scan is empty. Written once as a
    SymPy expression (:func:`sqpbmpc.symbolic.path_constraint`): the SQP runs its
    generated functions and exact Jacobians (loops compiled by numba), the CasADi
    baseline its CasADi translation. The squared distance to a segment is continuously
    differentiable, with gradient :math:`2 (p - q)` for the nearest point
    :math:`q = a + s e` (the derivative through :math:`s` vanishes).

    Parameters
    ----------
    margin : float
        Required clearance :math:`m` between the robot's centre and the sensed surface.
    join : float
        Largest spacing of neighbouring hits that are joined into a segment.
    rho : float
        KS sharpness (1/m^2).
    compiled : bool or None
        numba-compiled evaluation (see :func:`~sqpbmpc.symbolic.path_constraint`); ``None``: if numba is installed.

    Raises
    ------
    InvalidArgumentError
        For a margin or a join spacing that is not a finite number ``>= 0``.
    """
    margin = non_negative_float(margin, "clearance_constraint: margin", InvalidArgumentError)
    join = non_negative_float(join, "clearance_constraint: join", InvalidArgumentError)
    return symbolic.path_constraint(STATE, PARAMS, clearance_expression(margin), row=SEGMENT,
                                    rows=functools.partial(segment_rows, join=join), max_rows=segment_bound,
                                    empty=-margin**2, rho=rho, name=f"clearance {margin:g} m", compiled=compiled)


#: The row symbols of a segment :math:`[a, b]`: :math:`(a_x, a_y, b_x, b_y)`.
SEGMENT = sp.symbols("a_x a_y b_x b_y", real=True)


def clearance_expression(margin: float) -> sp.Expr:
    r"""The clearance :math:`m^2 - \operatorname{dist}(p, [a, b])^2` in :data:`STATE` and :data:`SEGMENT`."""
    x1, x2, _ = STATE
    ax, ay, bx, by = SEGMENT
    ex, ey = bx - ax, by - ay
    L2 = ex**2 + ey**2
    u = sp.Piecewise((((x1 - ax) * ex + (x2 - ay) * ey) / L2, L2 > 0), (0, True))
    s = sp.Min(sp.Max(u, 0), 1)
    return float(margin) ** 2 - ((x1 - ax - s * ex) ** 2 + (x2 - ay - s * ey) ** 2)

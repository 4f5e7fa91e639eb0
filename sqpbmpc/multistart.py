r"""Multi-start plans: the warm start and a few structured seeds, the best kept with hysteresis.

An MPC step warm-started from the last plan is a local method: which side of
an obstacle the first plans take decides the route, and a plan stays on its
side however much better the other is. :class:`MultiStart` wraps the
controller's optimizer (``MPCController(..., optimizer=MultiStart(...))``, or
``multistart=`` of :class:`~sqpbmpc.MPCController`) and at every step

1. optimizes the warm start as before, to :math:`z_w`, cost :math:`J_w`;
2. makes seeds: the *mirror* of :math:`z_w` (a user map, e.g.
   :math:`\omega \mapsto -\omega` for arcs: the other side of an obstacle),
   the *cold* plan (the controller's :meth:`~sqpbmpc.MPCController.initial_plan`:
   its initial parameters, switch times evenly spaced) and ``samples`` plans drawn uniformly from the bounds of the
   parameters (and ordered switch times), all projected onto the feasible
   set (:meth:`~sqpbmpc.feasible.FeasibleSet.project`); a seed within the
   distance ``distinct`` of :math:`z_w` is left out (it lies in the basin
   of the local minimum the warm solve just found: the clustering rule of
   multi-level single linkage, Rinnooy Kan and Timmer 1987), e.g. the mirror
   of a straight plan, which is the plan itself;
3. screens the seeds by their cost, all at once
   (:meth:`~sqpbmpc.SwitchedProblem.costs`: one batched compiled call on the
   compiled path), and refines the ``refine`` best (those ``promising``
   enough) by the optimizer, cold (no Hessian), with at most ``refine_iter``
   iterations;
4. returns the refined plan :math:`z_s` of lowest cost only if it improves
   on the warm plan by more than the hysteresis :math:`h` (with nonlinear
   constraints feasibility comes first: a plan that meets them beats one
   that does not, whatever the costs),

   .. math::

       J_s < J_w - h \max(|J_w|, 1),

   and :math:`z_w` otherwise, so that the route changes only for a clear gain
   and does not chatter between two plans of nearly equal cost.

The seeds are drawn from a generator seeded once (``seed``): the closed loop
is reproducible. Cost per step: one screening call (``samples + 2`` cost
evaluations) and ``refine`` extra optimizations, about ``1 + refine`` times
a plain step.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ._validation import check_callable, finite_float, non_negative_int, real_number
from .exceptions import InvalidArgumentError, SQPBMPCError
from .jit import small_kernel
from .options import SQPOptions
from .result import SQPResult
from .sqp import SQPOptimizer

__all__ = ["MultiStart", "better_result"]


@small_kernel
def _sampling_box(lb, ub, th_w, N, H):
    r"""The box the parameters are drawn from, and the scales of the distance test (class docs).

    ``lo = lb`` where finite, else the warm value :math:`-1`; ``hi = ub`` where finite, else the
    warm value :math:`+1`; ``scale`` is ``hi - lo`` where positive (else 1) for the parameters and
    :math:`\Delta` (1 for a zero horizon) for the ``N`` switch times.
    """
    nt = lb.shape[0]
    lo = np.empty(nt)
    hi = np.empty(nt)
    scale = np.empty(nt + N)
    for j in range(nt):
        lo[j] = lb[j] if np.isfinite(lb[j]) else th_w[j] - 1.0
        hi[j] = ub[j] if np.isfinite(ub[j]) else th_w[j] + 1.0
        scale[j] = hi[j] - lo[j] if hi[j] > lo[j] else 1.0
    for i in range(N):
        scale[nt + i] = H if H > 0 else 1.0
    return lo, hi, scale


@small_kernel
def _far_from(Z, zw, scale, r):
    r"""Whether each row :math:`z` of ``Z`` lies farther than ``r`` from ``zw``.

    The test :math:`\max_j |z_j - z_{w,j}| / s_j > r` of the class docs, ``s`` the scales.
    """
    out = np.empty(Z.shape[0], dtype=np.bool_)
    for b in range(Z.shape[0]):
        m = 0.0
        for j in range(Z.shape[1]):
            d = abs(Z[b, j] - zw[j]) / scale[j]
            if d > m:
                m = d
        out[b] = m > r
    return out


class MultiStart:
    r"""An optimizer that tries structured seeds besides the warm start (see the module docs).

    Parameters
    ----------
    optimizer : callable, optional
        The optimizer to run on every start, with the controller's interface
        ``optimizer(problem, x0, t0, theta0, tau0, env, *, options, hessian,
        min_first_interval) -> SQPResult``; default :class:`~sqpbmpc.SQPOptimizer`.
    samples : int, default 8
        Plans drawn uniformly from the parameter bounds (bounds that are
        infinite are replaced by the warm plan's value plus or minus one),
        with uniformly drawn ordered switch times.
    refine : int, default 1
        How many of the best screened seeds are optimized.
    mirror : callable, optional
        ``mirror(theta_i, i) -> theta_i'``: the parameters of interval ``i`` of
        the mirrored plan (e.g. ``lambda th, i: th * [1, -1]`` for constant
        arcs); no mirrored seed without it.
    cold : bool, default True
        Seed with the cold plan: in a controller its
        :meth:`~sqpbmpc.MPCController.initial_plan`, alone the middle of the
        finite bounds (0 where a bound is infinite); switch times evenly
        spaced.
    hysteresis : float, default 0.05
        :math:`h \ge 0`: a seed replaces the warm plan only if it lowers the
        cost by more than :math:`h \max(|J_w|, 1)`.
    refine_iter : int, optional
        Iteration budget of a seed's optimization, with or without nonlinear
        constraints (default: the step's own budgets).
    seed : int, default 0
        Seed of the generator of the sampled plans.
    every : int, default 1
        Try the seeds at every ``every``-th call only (the warm start at every
        call): a route is a decision of seconds, not of one control period.
        On the navigation problem it does not pay: over the 8 forest starts
        of the route-robustness experiment ``every = 2`` and ``3`` cut the
        median step from 3.6 to 2.8 and 2.2 ms but raised the p90 closed-loop
        cost from 8.7 to 30.2 and 34.8 (starts whose seed came a step late
        kept a costlier route).
    distinct : float, default 0.05
        :math:`r \ge 0`: a seed is tried only if it differs from the warm plan
        :math:`z_w` by more than :math:`r` in the scaled infinity norm
        :math:`\max_j |z_j - z_{w,j}| / s_j`, with :math:`s_j` the width of
        the sampling box of parameter :math:`j` (its bounds; the warm value
        plus or minus one where a bound is infinite; 1 where the bounds are
        equal) and the horizon :math:`\Delta` for a switch time. ``0`` tries
        every seed but exact copies of the warm plan. On the navigation problem this skips about half the
        refinements (the mirrors of nearly straight plans: at most 0.04 from
        the warm plan, where every adopted seed measured lay at least 0.49
        from it); of the 24 closed loops of the route-robustness starts, 23
        kept their cost exactly (forest from the nominal start: 5.02 -> 7.41,
        the freed refinement found a plan predicted far cheaper, and the route
        turned out costlier).
    promising : float, default inf
        :math:`p \ge 1`: refine only seeds whose screened cost is at most
        :math:`J_w + (p - 1) \max(|J_w|, 1)` (a raw seed far above the
        optimized warm plan rarely ends below it); ``inf`` refines the best
        seeds whatever their cost. The navigation problem uses 1.5: about
        half the step time of refining always, with the same routes
        (measured over 12 starts: cost median 5.44 against 5.01, worst 7.72
        against 7.16; warm start alone: worst 115.6).

    Attributes
    ----------
    switched : int
        How many steps applied a seed instead of the warm plan.
    last : dict
        Of the last call: ``"seeds"`` (number screened), ``"refined"``,
        ``"warm_cost"``, ``"best_seed_cost"`` and ``"chosen"`` (``"warm"`` or
        the seed's kind: ``"mirror"``, ``"cold"``, ``"sample"``).

    Raises
    ------
    InvalidArgumentError
        For negative counts, a negative or non-finite hysteresis, or a
        ``mirror``/``optimizer`` that is not callable.

    Notes
    -----
    Where the cost goes, measured on the navigation problem over the 24
    closed loops of the route-robustness starts (8 per environment): a seed
    is refined in 25 to 39 % of the steps, and adopted in 30 of them, every
    one within the first 2.5 s of its run, while the route is decided; the
    other refinements mostly end on the warm plan's cost. The median step,
    1.8x to 2.2x the warm-started one, is set by the screening and by how
    many steps refine, not by how long a refinement takes: stopping the
    refinements that trail the warm plan after 10 iterations cut 27 % of
    their iterations and left the median step where it was.

    Examples
    --------
    >>> import sqpbmpc
    >>> from sqpbmpc.problems import navigation_problem
    >>> sc = navigation_problem("forest", 2)
    >>> ms = MultiStart(samples=8, mirror=lambda th, i: th * [1.0, -1.0])
    >>> ctl = sqpbmpc.MPCController(sc.problem, sc.dt, theta0=sc.theta0, env_filter=sc.env_filter,
    ...                             multistart=ms)
    >>> step = ctl.step(sc.x0, 0.0, sc.sense(sc.x0))
    >>> step.ok, ctl.multistart.last["chosen"] in ("warm", "mirror", "cold", "sample")
    (True, True)

    The first warm plan drives straight (:math:`\omega = 0` on every
    interval), so its mirror is the plan itself and is left out: the cold
    plan and the 8 samples are screened.

    >>> ctl.multistart.last["seeds"]
    9
    """

    def __init__(self, optimizer: Callable[..., SQPResult] | None = None, *, samples: int = 8, refine: int = 1,
                 mirror: Callable[[np.ndarray, int], np.ndarray] | None = None, cold: bool = True,
                 hysteresis: float = 0.05, refine_iter: int | None = None, seed: int = 0, every: int = 1,
                 promising: float = np.inf, distinct: float = 0.05):
        check_callable(optimizer, "optimizer", InvalidArgumentError, optional=True)
        self.optimizer = optimizer
        check_callable(mirror, "mirror", InvalidArgumentError, optional=True)
        self.samples = non_negative_int(samples, "samples", InvalidArgumentError)
        self.refine = non_negative_int(refine, "refine", InvalidArgumentError)
        self.mirror = mirror
        self.cold = bool(cold)
        self.hysteresis = finite_float(hysteresis, "hysteresis", InvalidArgumentError)
        if self.hysteresis < 0.0:
            raise InvalidArgumentError(f"hysteresis must be >= 0, got {hysteresis}")
        self.refine_iter = None if refine_iter is None else non_negative_int(refine_iter, "refine_iter",
                                                                             InvalidArgumentError)
        self.seed = int(seed)
        self.promising = real_number(promising, "promising", InvalidArgumentError)
        if not self.promising >= 1.0:
            raise InvalidArgumentError(f"promising must be >= 1, got {promising}")
        self.distinct = finite_float(distinct, "distinct", InvalidArgumentError)
        if self.distinct < 0.0:
            raise InvalidArgumentError(f"distinct must be >= 0, got {distinct}")
        self.every = non_negative_int(every, "every", InvalidArgumentError)
        if self.every < 1:
            raise InvalidArgumentError(f"every must be >= 1, got {every}")
        self._calls = 0
        self._cold_plan: Callable | None = None
        self._rng = np.random.default_rng(self.seed)
        self.switched = 0
        self.last: dict[str, Any] = {}

    def __repr__(self) -> str:
        return (f"MultiStart(samples={self.samples}, refine={self.refine}, mirror={self.mirror is not None}, "
                f"cold={self.cold}, hysteresis={self.hysteresis}, every={self.every}, distinct={self.distinct})")

    def bound(self, optimizer: Callable[..., SQPResult], cold_plan: Callable | None = None) -> MultiStart:
        """A copy that runs ``optimizer`` unless this one has an optimizer of its own, with a controller's cold plan.

        ``cold_plan(problem, t0) -> (theta, tau)`` gives the cold seed of a step
        (:class:`~sqpbmpc.MPCController` passes its ``initial_plan``).
        """
        new = MultiStart(self.optimizer or optimizer, samples=self.samples, refine=self.refine, mirror=self.mirror,
                         cold=self.cold, hysteresis=self.hysteresis, refine_iter=self.refine_iter, seed=self.seed,
                         every=self.every, promising=self.promising, distinct=self.distinct)
        new._cold_plan = cold_plan
        return new

    def reset(self) -> None:
        """Restart the seeds' generator and the counters (the controller's ``reset`` calls it)."""
        self._rng = np.random.default_rng(self.seed)
        self._calls = 0
        self.switched = 0
        self.last = {}

    # ----------------------------------------------------------------- seeds
    def seeds(self, problem, warm: SQPResult, t0: float, min_first_interval: float) -> list[tuple[str, np.ndarray]]:
        """The seeds of a step as ``(kind, z)``, ``z = (theta, tau - t0)`` projected onto the feasible set.

        Seeds within ``distinct`` of the warm plan (scaled infinity norm, see
        the class docs) are left out.
        """
        kinds, Z = self._seed_rows(problem, warm, t0, min_first_interval)
        return list(zip(kinds, Z))

    def _seed_rows(self, problem, warm: SQPResult, t0: float,
                   min_first_interval: float) -> tuple[list[str], np.ndarray]:
        """:meth:`seeds` as the list of kinds and the array of the plans ``z``, one row each."""
        lay = problem.layout
        N, H = problem.n_switches, problem.horizon
        zw = np.concatenate((lay.pack_theta(warm.theta), np.asarray(warm.tau, dtype=float) - t0))
        lo, hi, scale = _sampling_box(problem.params_lower, problem.params_upper, zw[: lay.n_theta], N, float(H))
        kinds: list[str] = []
        rows: list[np.ndarray] = []
        if self.mirror is not None:
            th = [np.asarray(self.mirror(np.array(a), i), dtype=float).reshape(a.shape)
                  for i, a in enumerate(warm.theta)]
            kinds.append("mirror")
            rows.append(np.concatenate((lay.pack_theta(th), zw[lay.n_theta:]))[None])
        if self.cold:
            kinds.append("cold")
            rows.append(self._cold(problem, t0)[None])
        if self.samples:
            drawn = self._rng.uniform(lo, hi, (self.samples, lay.n_theta))
            s = np.sort(self._rng.uniform(0.0, H, (self.samples, N)), axis=1)
            kinds += ["sample"] * self.samples
            rows.append(np.hstack((drawn, s)))
        if not kinds:
            return [], np.zeros((0, lay.size))
        Z = problem.feasible_set(min_first_interval).project_rows(np.vstack(rows))
        far = _far_from(Z, zw, scale, self.distinct)
        return [kind for kind, keep in zip(kinds, far) if keep], Z[far]

    def _cold(self, problem, t0: float) -> np.ndarray:
        """The cold seed ``z``: the bound controller's initial plan, else mid-bounds with even switch times."""
        lay = problem.layout
        if self._cold_plan is not None:
            theta, tau = self._cold_plan(problem, t0)
            return np.concatenate((lay.pack_theta(theta), np.asarray(tau, dtype=float) - t0))
        lo, hi = problem.params_lower, problem.params_upper
        both = np.isfinite(lo) & np.isfinite(hi)
        mid = np.where(both, 0.5 * (np.where(both, lo, 0.0) + np.where(both, hi, 0.0)), np.clip(0.0, lo, hi))
        N = problem.n_switches
        return np.concatenate((mid, problem.horizon * np.arange(1, N + 1) / (N + 1)))

    # ----------------------------------------------------------------- the optimizer
    def __call__(self, problem, x0, t0: float, theta0, tau0, env: Any = None, *, options: SQPOptions | None = None,
                 hessian=None, min_first_interval: float = 0.0) -> SQPResult:
        """Optimize the warm start and the best seeds; the warm result unless a seed beats it by the hysteresis."""
        optimizer = self.optimizer or SQPOptimizer()
        warm = optimizer(problem, x0, t0, theta0, tau0, env, options=options, hessian=hessian,
                         min_first_interval=min_first_interval)
        self.last = {"seeds": 0, "refined": 0, "warm_cost": float(warm.fun), "best_seed_cost": np.inf,
                     "chosen": "warm"}
        self._calls += 1
        if not np.isfinite(warm.fun) or warm.theta is None or (self._calls - 1) % self.every:
            return warm
        kinds, Z = self._seed_rows(problem, warm, t0, min_first_interval)
        self.last["seeds"] = len(kinds)
        if not kinds or not self.refine:
            return warm
        costs = problem.costs(x0, t0, Z, env)
        bar = warm.fun + (self.promising - 1.0) * max(abs(warm.fun), 1.0)
        order = [k for k in np.argsort(costs, kind="stable") if np.isfinite(costs[k]) and costs[k] <= bar]
        order = order[: self.refine]
        opts = options or SQPOptions.for_mpc()
        if self.refine_iter is not None:
            opts = opts.with_budget(max(self.refine_iter, 1))
        lay, tol = problem.layout, opts.constraint_tol
        best: tuple[str, SQPResult] | None = None
        for k in order:
            z = Z[k]
            try:
                res = optimizer(problem, x0, t0, lay.unpack_theta(z[: lay.n_theta]), t0 + z[lay.n_theta:], env,
                                options=opts, hessian=None, min_first_interval=min_first_interval)
            except SQPBMPCError:
                continue
            self.last["refined"] += 1
            if np.isfinite(res.fun) and res.theta is not None and (best is None or better_result(res, best[1], tol)):
                best = (kinds[k], res)
        if best is None:
            return warm
        self.last["best_seed_cost"] = float(best[1].fun)
        if better_result(best[1], warm, tol, self.hysteresis):
            self.last["chosen"] = best[0]
            self.switched += 1
            return best[1]
        return warm


def better_result(a: SQPResult, b: SQPResult, constraint_tol: float, hysteresis: float = 0.0) -> bool:
    r"""Whether plan ``a`` beats plan ``b``: feasibility first, then cost (by more than the hysteresis).

    A plan that meets the nonlinear constraints (``constraint_violation <=
    constraint_tol``) beats one that does not; of two that do, the cost
    decides, :math:`J_a < J_b - h \max(|J_b|, 1)`; of two that do not, the
    smaller violation. :class:`MultiStart` keeps a seed's plan by this rule,
    and :class:`~sqpbmpc.MPCController` its restart from the safe plan.
    """
    fa, fb = a.constraint_violation <= constraint_tol, b.constraint_violation <= constraint_tol
    if fa != fb:
        return fa
    if not fa:
        return a.constraint_violation < b.constraint_violation
    return a.fun < b.fun - hysteresis * max(abs(b.fun), 1.0)

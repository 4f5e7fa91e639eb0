r"""The feasible set of the simple constraints, and the exact projection onto it.

The decision vector :math:`z = (\theta, s)`, :math:`s_i = \tau_i - t_0`, must
satisfy the parameter box (pinned parameters have equal bounds), the groups of
parameters that must be equal, and the ordered switch times with minimum
interval lengths (dwell times, the first-interval minimum):

.. math::

    \Omega = \{ z : \theta_{lb} \le \theta \le \theta_{ub},\
    s_1 \ge \delta_0,\ s_{i+1} - s_i \ge \delta_i,\ \Delta - s_N \ge \delta_N \}.

:class:`FeasibleSet` projects onto :math:`\Omega` exactly (every constraint holds
in floating point, no tolerance), which keeps every SQP iterate feasible to the
last bit whatever the QP backend's accuracy. :func:`plan_violation` is the one
measure of how far a plan is from meeting all of a problem's linear
constraints (the simple set and the general rows); the controller, the closed
loop and the outer methods use it.
"""

from __future__ import annotations

import numpy as np

from .exceptions import ProblemDefinitionError
from .jit import small_kernel

__all__ = ["FeasibleSet", "project_feasible", "isotonic_projection", "plan_violation"]

_EPS = float(np.finfo(float).eps)


@small_kernel
def _project_kernel(z, zlb, zub, n_theta, s_lo, s_hi, snap):
    """:func:`project_feasible` on prepared arrays (``snap`` of length ``z.size``, or empty for none)."""
    n = z.shape[0]
    out = np.empty(n)
    for j in range(n):
        v = z[j]
        if v < zlb[j]:
            v = zlb[j]
        if v > zub[j]:
            v = zub[j]
        out[j] = v
    ordered = True
    for k in range(n_theta + 1, n):
        ordered = ordered and not out[k] < out[k - 1]
    if not ordered:  # pool adjacent violators on the unclipped switch times, then clip
        m_max = n - n_theta
        vals = np.empty(m_max)
        wts = np.empty(m_max)
        lens = np.empty(m_max, dtype=np.int64)
        m = 0
        for i in range(m_max):
            vals[m], wts[m], lens[m] = z[n_theta + i], 1.0, 1
            while m > 0 and vals[m - 1] > vals[m]:
                w = wts[m - 1] + wts[m]
                vals[m - 1] = (wts[m - 1] * vals[m - 1] + wts[m] * vals[m]) / w
                wts[m - 1] = w
                lens[m - 1] += lens[m]
                m -= 1
            m += 1
        i = n_theta
        for b in range(m):
            v = min(max(vals[b], s_lo), s_hi)
            for _ in range(lens[b]):
                out[i] = v
                i += 1
    if snap.shape[0]:
        for j in range(n_theta):
            if out[j] - zlb[j] <= snap[j]:
                out[j] = zlb[j]
            elif zub[j] - out[j] <= snap[j]:
                out[j] = zub[j]
        for j in range(n_theta, n):
            if out[j] - s_lo <= snap[j]:
                out[j] = s_lo
            elif s_hi - out[j] <= snap[j]:
                out[j] = s_hi
        for j in range(n_theta + 1, n):
            if out[j] - out[j - 1] <= snap[j]:
                out[j] = out[j - 1]
    for j in range(n_theta + 1, n):  # the running maximum: order exact in floating point
        if out[j] < out[j - 1]:
            out[j] = out[j - 1]
    return out


_NO_SNAP = np.zeros(0)


def isotonic_projection(y: np.ndarray) -> np.ndarray:
    """Euclidean projection onto ``{x : x_1 <= x_2 <= ... <= x_n}`` (pool adjacent violators)."""
    y = np.ascontiguousarray(y, dtype=float)
    inf = np.full(y.shape[0], np.inf)
    return _project_kernel(y, -inf, inf, 0, -np.inf, np.inf, _NO_SNAP)


def project_feasible(z: np.ndarray, lb: np.ndarray, ub: np.ndarray, n_theta: int,
                     s_lo: float, s_hi: float, snap: np.ndarray | float = 0.0) -> np.ndarray:
    r"""Exact Euclidean projection onto the parameter box and the ordered switch times.

    ``lb`` and ``ub`` are the parameter bounds (or the bounds of the whole of
    ``z``, switch-time part included, as :class:`FeasibleSet` prepares them).
    The parameters are clipped to ``[lb, ub]``; the switch times are projected
    onto :math:`\{s_{lo} \le s_1 \le \dots \le s_N \le s_{hi}\}` by isotonic
    regression followed by clipping, which is the exact projection onto that
    set (clipping preserves order, and the bounded isotonic problem decouples).
    The result satisfies every bound and ordering constraint with no rounding
    slack: clipping returns the bound itself and the pooled values are
    non-decreasing by construction.

    With ``snap > 0`` (a scalar or one value per component of ``z``), values
    within ``snap`` of a bound are set onto it and switch times within
    ``snap`` of their predecessor are set equal to it. Interior-point backends
    return points a hair inside an active constraint; snapping identifies the
    active set, so that bounds active at the optimum are hit exactly.

    The loops run compiled by numba when it is installed (:class:`~sqpbmpc.jit.small_kernel`).
    """
    z = np.ascontiguousarray(z, dtype=float)
    n = z.shape[0]
    if lb.shape[0] != n:  # parameter bounds only: extend them with the switch-time range
        lb = np.concatenate((lb, np.full(n - n_theta, float(s_lo))))
        ub = np.concatenate((ub, np.full(n - n_theta, float(s_hi))))
    return _project_kernel(z, np.ascontiguousarray(lb, dtype=float), np.ascontiguousarray(ub, dtype=float),
                           int(n_theta), float(s_lo), float(s_hi), _snap_vector(snap, n))


def _snap_vector(snap, n: int) -> np.ndarray:
    """``snap`` as the kernel takes it: one float per component, or empty for no snapping."""
    if type(snap) is np.ndarray and snap.shape == (n,) and snap.dtype == np.float64:
        return snap
    if isinstance(snap, (int, float)):
        return np.full(n, float(snap)) if snap else _NO_SNAP
    if np.any(snap):
        return np.array(np.broadcast_to(np.asarray(snap, dtype=float), (n,)))
    return _NO_SNAP


class FeasibleSet:
    r"""The simple constraints of ``z``, with the exact Euclidean projection onto them.

    The set is the parameter box (pinned parameters have equal bounds), groups
    of parameters that must be equal, and the ordered switch times with
    minimum interval lengths :math:`\delta_0..\delta_N`:

    .. math::

        s_1 \ge \delta_0,\quad s_{i+1} - s_i \ge \delta_i,\quad \Delta - s_N \ge \delta_N .

    With :math:`c_i = \sum_{j < i} \delta_j` the shifted times :math:`u = s - c`
    are ordered in :math:`[0, \Delta - \sum_j \delta_j]`, so the projection is
    :func:`project_feasible` on :math:`u`; groups are projected onto their mean
    (then clipped to the intersection of their bounds). After shifting back,
    a gap that rounding left an ulp short is widened by single ulps, so the
    constraints hold exactly as evaluated in floating point.

    Parameters
    ----------
    lb, ub : ndarray
        Parameter bounds.
    n_switches : int
        ``N``.
    s_lo, s_hi : float
        Range of the relative switch times (``s_lo`` is the first interval's minimum).
    groups : sequence of int arrays, optional
        Parameter positions (in ``z``) that must be equal.
    min_lengths : ndarray, shape (N + 1,), optional
        Minimum length of each interval (``s_lo`` raises the first one).

    Raises
    ------
    ProblemDefinitionError
        If the minimum lengths cannot fit in the horizon.
    """

    def __init__(self, lb: np.ndarray, ub: np.ndarray, n_switches: int, s_lo: float, s_hi: float,
                 groups=(), min_lengths: np.ndarray | None = None):
        self.n_theta = lb.shape[0]
        self.N = int(n_switches)
        self.s_hi = float(s_hi)
        self.groups = [np.asarray(g, dtype=np.int64) for g in groups]
        lb = np.array(lb, dtype=float)
        ub = np.array(ub, dtype=float)
        for g in self.groups:
            lb[g] = lb[g].max()
            ub[g] = ub[g].min()
        gaps = np.zeros(self.N + 1) if min_lengths is None else np.array(min_lengths, dtype=float)
        if self.N:
            gaps[0] = max(gaps[0], float(s_lo))
        elif s_lo > 0:
            gaps[0] = max(gaps[0], float(s_lo))
        if gaps.sum() > self.s_hi * (1 + 1e-12):
            raise ProblemDefinitionError(
                f"the minimum interval lengths {gaps.tolist()} (sum {gaps.sum():.6g}) cannot fit in the "
                f"horizon {self.s_hi:.6g}")
        self.gaps = gaps
        self.shifted = bool(np.any(gaps[1:] > 0.0)) if self.N else False
        self.offsets = np.cumsum(gaps[:-1]) if self.N else np.zeros(0)  # c_1..c_N
        self.s_lo = float(gaps[0]) if self.N else 0.0
        if self.shifted:
            self.u_lo, self.u_hi = 0.0, self.s_hi - float(gaps.sum())
        else:
            self.u_lo, self.u_hi = self.s_lo, self.s_hi - (float(gaps[-1]) if self.N else 0.0)
        self.zlb = np.concatenate((lb, np.full(self.N, self.u_lo)))
        self.zub = np.concatenate((ub, np.full(self.N, self.u_hi)))
        self.lb, self.ub = lb, ub

    def project(self, z: np.ndarray, snap: np.ndarray | float = 0.0) -> np.ndarray:
        """The exact projection of ``z`` (see the class); ``snap`` as for :func:`project_feasible`.

        The result always passes :meth:`contains` (if any point in floating
        point does: minimum lengths that fill the horizon up to rounding may
        leave none). Without snapping, a point that already passes
        :meth:`contains` is returned unchanged (a copy), since shifting by the
        cumulative gaps and back, or averaging a group's equal values, would
        round it by an ulp; so without snapping the projection is idempotent.
        With ``snap > 0`` near-active values are still moved onto their
        constraints; the members of a group share the smallest of their snap
        tolerances, so that they stay equal.
        """
        n = self.zlb.shape[0]
        sv = _snap_vector(snap, n)
        if not self.groups and not self.shifted:
            return _project_kernel(np.ascontiguousarray(z, dtype=float), self.zlb, self.zub, self.n_theta,
                                   self.u_lo, self.u_hi, sv)
        w = np.array(z, dtype=float)
        if not sv.shape[0] and w.shape == (n,) and self.contains(w):
            return w
        if sv.shape[0] and self.groups:
            sv = sv.copy()
            for g in self.groups:
                sv[g] = sv[g].min()
        for g in self.groups:
            w[g] = w[g].mean()
        if self.shifted:
            w[self.n_theta:] -= self.offsets
        out = project_feasible(w, self.zlb, self.zub, self.n_theta, self.u_lo, self.u_hi, sv)
        if self.shifted:
            s = out[self.n_theta:] + self.offsets
            self._repair_gaps(s)
            out[self.n_theta:] = s
        return out

    def project_rows(self, Z: np.ndarray) -> np.ndarray:
        """:meth:`project` (without snapping) of every row of ``Z``, as a new array of the same shape."""
        Z = np.ascontiguousarray(Z, dtype=float)
        if self.groups or self.shifted:
            return np.array([self.project(z) for z in Z]).reshape(Z.shape)
        out = np.empty_like(Z)
        for b in range(Z.shape[0]):
            out[b] = _project_kernel(Z[b], self.zlb, self.zub, self.n_theta, self.u_lo, self.u_hi, _NO_SNAP)
        return out

    def _repair_gaps(self, s: np.ndarray) -> None:
        """Widen gaps that rounding left short, by single ulps (forwards, then from the end)."""
        g = self.gaps
        if s[0] < g[0]:
            s[0] = g[0]
        for i in range(1, s.size):
            while s[i] - s[i - 1] < g[i]:
                s[i] = np.nextafter(s[i], np.inf)
        k = s.size - 1
        while self.s_hi - s[k] < g[-1]:
            s[k] = np.nextafter(s[k], -np.inf)
            for i in range(k, 0, -1):
                while s[i] - s[i - 1] < g[i]:
                    s[i - 1] = np.nextafter(s[i - 1], -np.inf)

    def contains(self, z: np.ndarray) -> bool:
        """Whether ``z`` satisfies every simple constraint exactly (in floating point)."""
        th, s = z[:self.n_theta], z[self.n_theta:]
        ok = bool(np.all(th >= self.lb) and np.all(th <= self.ub))
        for grp in self.groups:
            ok = ok and bool(np.all(z[grp] == z[grp[0]]))
        if self.N:
            edges = np.concatenate(([0.0], s, [self.s_hi]))
            ok = ok and bool(np.all(np.diff(edges) >= self.gaps)) and s[0] >= self.s_lo
        return ok


@small_kernel
def _bounds_and_order_violation(flat, lb, ub, tau, t_lo, t_hi):
    r"""The largest violation of :math:`lb \le \theta \le ub`, :math:`t_{lo} \le \tau_1 \le .. \le \tau_N \le t_{hi}`.

    ``0.0`` if none (never ``-0.0``), ``inf`` if an entry of ``flat`` or ``tau`` is not finite. The
    differences are taken in the order of :func:`plan_violation`'s formulas.
    """
    for j in range(flat.shape[0]):
        if not np.isfinite(flat[j]):
            return np.inf
    for k in range(tau.shape[0]):
        if not np.isfinite(tau[k]):
            return np.inf
    v = 0.0
    for j in range(flat.shape[0]):
        d = lb[j] - flat[j]
        if d > v:
            v = d
    for j in range(flat.shape[0]):
        d = flat[j] - ub[j]
        if d > v:
            v = d
    N = tau.shape[0]
    if N:
        d = t_lo - tau[0]
        if d > v:
            v = d
        d = tau[N - 1] - t_hi
        if d > v:
            v = d
        for k in range(N - 1):
            d = tau[k] - tau[k + 1]
            if d > v:
                v = d
    return v


def plan_violation(problem, t: float, theta, tau, min_first_interval: float = 0.0) -> float:
    r"""Largest violation of a problem's linear constraints by a plan with absolute switch times.

    Covers every constraint that the SQP holds exactly: the parameter bounds
    (pinned parameters included), shared parameters, the order of the switch
    times, the horizon :math:`[t + s_{\min}, t + \Delta]`, the dwell times and
    the general rows :math:`r_l \le A z \le r_u` on ``z = (theta, tau - t)``.

    The bounds, the order and the horizon are compared in absolute time with
    no tolerance. Dwell times and general rows hold exactly in the relative
    coordinates the optimizers work in; absolute times are one rounding of
    :math:`t + s` away, so those two are measured beyond a few ulps of
    :math:`|t| + \Delta` (times the largest row entry, for rows).

    Parameters
    ----------
    problem : SwitchedProblem
        The problem whose constraints the plan must meet.
    t : float
        Start of the plan's horizon.
    theta : sequence of N + 1 array_like
        Parameters of every interval.
    tau : array_like, shape (N,)
        Absolute switch times.
    min_first_interval : float, default 0
        The smallest allowed :math:`\tau_1 - t`.

    Returns
    -------
    float
        ``0.0`` for a plan that meets every constraint, ``inf`` for a malformed
        or non-finite plan, else the largest violation.
    """
    lay = problem.layout
    try:
        if len(theta) != lay.n_intervals:
            return np.inf
        th = [np.asarray(a, dtype=float) for a in theta]
        if any(a.shape != (p,) for a, p in zip(th, lay.n_params)):
            return np.inf
        flat = np.concatenate(th) if th else np.zeros(0)
        tau = np.asarray(tau, dtype=float)
    except (TypeError, ValueError):
        return np.inf
    if tau.shape != (lay.n_switches,):
        return np.inf
    H = problem.horizon
    v = _bounds_and_order_violation(np.ascontiguousarray(flat), problem.params_lower, problem.params_upper,
                                    np.ascontiguousarray(tau), float(t + min_first_interval), float(t + H))
    if v == np.inf:  # a parameter or a switch time is not finite
        return np.inf
    cons = problem.constraints
    for g in cons.groups:
        v = max(v, float(np.max(np.abs(flat[g] - flat[g[0]]))))
    ulps = 8.0 * _EPS * (abs(t) + H)
    if tau.size and np.any(cons.min_lengths > 0):
        edges = np.concatenate(([t], tau, [t + H]))
        v = max(v, float(np.max(cons.min_lengths - ulps - np.diff(edges))))
    if cons.n_rows:
        rows = cons.row_violation(np.concatenate((flat, tau - t)))
        v = max(v, rows - ulps * (1.0 + float(np.max(np.abs(cons.A), initial=0.0))))
    return v

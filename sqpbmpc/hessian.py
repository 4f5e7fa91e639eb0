r"""The SQP's curvature: damped BFGS, or the exact Hessian of the Lagrangian by differences.

Damped BFGS
-----------

With step :math:`s = z_{k+1} - z_k` and gradient change :math:`y = g_{k+1} - g_k`,
Powell's damping (Nocedal & Wright, *Numerical Optimization*, 2nd ed.,
Procedure 18.2) replaces :math:`y` by

.. math::

    r = \phi\, y + (1 - \phi) B s, \qquad
    \phi = \begin{cases} 1 & s^T y \ge \eta\, s^T B s \\
    \dfrac{(1 - \eta)\, s^T B s}{s^T B s - s^T y} & \text{otherwise,} \end{cases}

(:math:`\eta = 0.2`) so that :math:`s^T r \ge \eta\, s^T B s > 0`, and updates

.. math::

    B_{k+1} = B_k - \frac{B s s^T B}{s^T B s} + \frac{r r^T}{s^T r},

which stays symmetric positive definite. The initial matrix is diagonal,
:math:`B_0 = \gamma\, \mathrm{diag}(1/D_j^2)`, with :math:`D_j` a typical scale of
variable :math:`j` (its bound range, or the horizon for switch times), since
``z`` mixes seconds and parameter units. At the first pair after a start or
a reset it is rescaled so that it matches the observed curvature along
:math:`s` (Shanno-Phua; Nocedal & Wright eq. 6.20), in the scaled variables
:math:`\hat s = s / D`, :math:`\hat y = D\, y`:

.. math::

    \gamma \leftarrow \hat y^T \hat y / \hat s^T \hat y
    \quad (\text{clipped to } [10^{-8}, 10^{8}]), \qquad \text{if } \hat s^T \hat y > 0 .

The raw :math:`y` is used, not the damped :math:`r`: :math:`r` depends on the
matrix being scaled, so the scaling must come first (and with
:math:`\hat s^T \hat y \le 0` there is no curvature to match, :math:`\gamma`
is kept). The rescaled diagonal is committed only together with an accepted
update: a pair whose update is rejected leaves both :math:`\gamma` and
:math:`B` as they were.

Directions in which the cost does not change at all (the parameters of a
zero-length interval, the scaling symmetry of the orbit field) see
:math:`y = 0` along :math:`s`, and repeated updates drive their curvature to
zero. To keep the QP well conditioned for every backend, the eigenvalues of
the updated matrix are floored at :math:`\lambda_{\max} / \kappa_{\max}`
(``max_condition``); the matrix is reset to the scaled diagonal only when an
update is not finite. The eigendecomposition is skipped when a Cholesky
factorization of :math:`B - c I`, :math:`c = 2 \operatorname{tr}(B) / \kappa_{\max}`,
succeeds: then every eigenvalue exceeds twice the floor, beyond the rounding
of either method, and the floor would leave :math:`B` as it is (for
:math:`n^2 \kappa_{\max} \le 10^{13}`, where the floor lies well above that
rounding).

The exact Hessian
-----------------
:class:`ExactHessian` (``SQPOptions(hessian="exact")``) takes the Hessian of
the Lagrangian :math:`\mathcal{L}(z) = J(z) + \lambda^T h(z)` (just :math:`J`
without nonlinear constraints) from central differences of its exact adjoint
gradient :math:`\nabla \mathcal{L} = \nabla J + J_h^T \lambda`, one column per
variable,

.. math::

    H_{:,j} = \frac{\nabla \mathcal{L}(z + \delta_j e_j) - \nabla \mathcal{L}(z - \delta_j e_j)}{2 \delta_j},
    \qquad \delta_j = \epsilon\, D_j ,

with the multipliers :math:`\lambda` held fixed, and symmetrizes it,
:math:`H \leftarrow (H + H^T)/2`. The step is relative to the variable's scale
:math:`D_j` (as for BFGS) with :math:`\epsilon = 10^{-5}` by default,
near :math:`\epsilon_{\text{mach}}^{1/3}`, which balances the
:math:`O(\delta^2)` truncation error of the central difference against the
:math:`O(\epsilon_{\text{mach}} / \delta)` rounding error of the gradients. The
gradient is the exact derivative of the discretized cost, so :math:`H` is the
Hessian of the cost that the SQP minimizes, up to the truncation error: on
the reference problems (fishing, orbit, navigation) it changes by about
:math:`10^{-8}` of its largest entry when the steps shrink tenfold.
Perturbed points need not be feasible: a negative interval length is
integrated backwards, the smooth extension of the cost. The price is
:math:`2 \dim z` gradient evaluations (forward simulation and adjoint sweep)
per SQP iteration, against none for BFGS, which suits problems with a small
:math:`\dim z` solved offline, or hard ones on which BFGS stalls.

:math:`H` is indefinite away from a minimum, and the QP needs a positive
definite matrix. It is convexified by an eigenvalue modification (Nocedal &
Wright, *Numerical Optimization*, 2nd ed., Section 3.4), the absolute-value
one (Greenstadt 1967): with :math:`H = V \Lambda V^T`,

.. math::

    B = V \max(|\Lambda|, \sigma)\, V^T, \qquad \sigma = \varphi \max_k |\lambda_k|,

so that negative eigenvalues change sign, eigenvalues of magnitude below
:math:`\sigma` are raised to it, and :math:`B` has condition number at most
:math:`1/\varphi` (``floor``, :math:`10^{-8}` by default: the bound that BFGS
keeps). Where :math:`H` is positive definite and well conditioned,
:math:`B = H` and the SQP takes Newton steps, which converge quadratically
near a minimum. Along a direction of negative curvature :math:`\lambda_k < 0`
the step is the descent step :math:`-g_k / |\lambda_k|` of the curvature's
own length scale. The other common choice, raising the eigenvalues to
:math:`\max(\lambda_k, \sigma)` (the modification of least Frobenius norm),
makes that step :math:`-g_k / \sigma`, far outside the region where the
quadratic model holds, which the bounds and the line search then cut
arbitrarily; on the fishing problem (:doc:`/convergence`) it stops at the
same poorer local minimum as BFGS.

Constraints that bind at the iterate are taken into account. A linear
constraint binds if it is active and the gradient presses against it: a
parameter on its lower bound with :math:`g_j > 0` or on its upper bound with
:math:`g_j < 0`, a general row :math:`a^T z \le u` within
``qp_violation_tol`` (relative to the scales) of its bound with
:math:`a^T g < 0` (and the mirror image for lower bounds). The QP keeps such
constraints active, so the step lies in the null space of their normals,
and only the Hessian on that subspace shapes it (as in the second-order
conditions). With :math:`Z` an orthonormal basis of the null space of the
binding normals and :math:`Y` one of its complement, the two parts are
convexified separately and the coupling between them is dropped,

.. math::

    B = Z\, \mathcal{C}(Z^T H Z)\, Z^T + Y\, \mathcal{C}(Y^T H Y)\, Y^T ,

with :math:`\mathcal{C}` the modification above (for bounds alone, :math:`B`
is block diagonal in the free and the bound variables). Convexifying the
whole matrix instead lets negative curvature across the binding directions
inflate the curvature of the free ones, and the steps shrink: on the
navigation problem, whose speeds sit on their upper bound, the whole-matrix
modification creeps along a valley and uses the 200 iterations in the gap and
zigzag environments, where the subspace one converges in about 30. The
switch times' ordering and horizon constraints, dwell times, shared
parameters and nonlinear constraints are not counted as binding.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .jit import small_kernel

__all__ = ["DampedBFGS", "ExactHessian", "central_difference_hessian", "convexify", "convexify_on_subspaces",
           "pressed_bounds"]

_SKIPPED, _RESET, _DAMPED, _FLOORED = -2, -1, 1, 2


@small_kernel
def _damped_update(B, s, y, eta, max_condition):
    """One damped update of ``B`` (module formulas); returns ``(B_new, code)``.

    ``code``: ``_SKIPPED`` (zero step or non-finite data, ``B`` unchanged),
    ``_RESET`` (no positive curvature along ``s`` or a non-finite update), else
    the bits ``_DAMPED`` and ``_FLOORED`` of what was applied.
    """
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))) or not np.any(s):
        return B, _SKIPPED
    Bs = B @ s
    sBs = float(s @ Bs)
    sy = float(s @ y)
    if sBs <= 0.0 or not np.isfinite(sBs):
        return B, _RESET
    code = 0
    if sy >= eta * sBs:
        r = y.copy()
    else:
        phi = (1.0 - eta) * sBs / (sBs - sy)
        r = phi * y + (1.0 - phi) * Bs
        code |= _DAMPED
    sr = float(s @ r)
    Bn = B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / sr
    Bn = 0.5 * (Bn + Bn.T)
    if not np.all(np.isfinite(Bn)):
        return B, _RESET
    n = Bn.shape[0]
    c = 2.0 * np.trace(Bn) / max_condition
    if c > 0.0 and n * n * max_condition <= 1e13:
        # A Cholesky factorization of Bn - c I proves every eigenvalue above c >= 2 lambda_max / max_condition,
        # twice the floor, beyond the rounding of either method: eigh would leave Bn as it is. Skip it.
        L = np.zeros((n, n))
        definite = True
        for j in range(n):
            d = Bn[j, j] - c
            for k in range(j):
                d -= L[j, k] * L[j, k]
            if not d > 0.0:
                definite = False
                break
            L[j, j] = np.sqrt(d)
            for i in range(j + 1, n):
                e = Bn[i, j]
                for k in range(j):
                    e -= L[i, k] * L[j, k]
                L[i, j] = e / L[j, j]
        if definite:
            return Bn, code
    lam, V = np.linalg.eigh(Bn)
    floor = lam[-1] / max_condition
    if lam[0] < floor:
        Bn = (V * np.maximum(lam, floor)) @ V.T
        Bn = 0.5 * (Bn + Bn.T)
        code |= _FLOORED
    return Bn, code


class DampedBFGS:
    r"""Damped BFGS approximation of the Hessian of the cost over ``z``.

    Parameters
    ----------
    scale : ndarray
        Typical magnitude :math:`D_j` of each variable (positive).
    gamma : float, default 1.0
        Initial curvature in the scaled variables.
    eta : float, default 0.2
        Powell's damping threshold.
    max_condition : float, default 1e8
        Largest condition number kept; smaller eigenvalues are raised to
        :math:`\lambda_{\max} / \kappa_{\max}`.
    B : ndarray, optional
        A starting matrix (warm start from a previous solve).
    """

    def __init__(self, scale: np.ndarray, gamma: float = 1.0, eta: float = 0.2,
                 max_condition: float = 1e8, B: np.ndarray | None = None):
        self.scale = np.asarray(scale, dtype=float)
        self.gamma = float(gamma)
        self.eta = float(eta)
        self.max_condition = float(max_condition)
        self.n_updates = 0
        self.n_damped = 0
        self.n_resets = 0
        self.n_floored = 0
        self._fresh = B is None
        self.B = self.initial() if B is None else np.array(B, dtype=float, order="C")

    def initial(self) -> np.ndarray:
        """The scaled diagonal :math:`\\gamma\\,\\mathrm{diag}(1/D^2)`."""
        return np.diag(self.gamma / self.scale**2)

    def reset(self) -> None:
        """Forget the curvature pairs; back to the scaled diagonal."""
        self.B = self.initial()
        self._fresh = True
        self.n_resets += 1

    def update(self, s: np.ndarray, y: np.ndarray) -> bool:
        """Apply one damped update of ``B`` with the pair ``(s, y)``.

        At the first pair after a start or a reset, the diagonal is first
        rescaled by Shanno-Phua (module docstring); the new ``gamma`` and the
        updated ``B`` are committed together, or neither is.

        Parameters
        ----------
        s : ndarray
            Step :math:`z_{k+1} - z_k`.
        y : ndarray
            Gradient change :math:`g_{k+1} - g_k`.

        Returns
        -------
        bool
            True if ``B`` was updated. False in two cases: the pair was
            skipped (a zero step or non-finite data; ``B``, ``gamma`` and
            the counters unchanged), or the update was rejected (no positive
            curvature :math:`s^T B s` or a non-finite result) and ``B`` was
            reset to the scaled diagonal with the current ``gamma``
            (``n_resets`` counts these; the next pair rescales again).
        """
        s = np.ascontiguousarray(s, dtype=float)
        y = np.ascontiguousarray(y, dtype=float)
        B, gamma = self.B, self.gamma
        if self._fresh:
            if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))) or not np.any(s):
                return False
            # Shanno-Phua: match the diagonal's scale to the curvature along s (a candidate until accepted).
            ss, ys = s / self.scale, y * self.scale
            sy = ss @ ys
            if sy > 0.0:
                gamma = float(np.clip((ys @ ys) / sy, 1e-8, 1e8))
                B = np.diag(gamma / self.scale**2)
        Bn, code = _damped_update(np.ascontiguousarray(B), s, y, self.eta, self.max_condition)
        if code == _SKIPPED:
            return False
        if code == _RESET:
            self.reset()
            return False
        self.n_damped += bool(code & _DAMPED)
        self.n_floored += bool(code & _FLOORED)
        self.gamma, self.B, self._fresh = gamma, Bn, False
        self.n_updates += 1
        return True


def central_difference_hessian(gradient_change: Callable[[np.ndarray, np.ndarray], np.ndarray], z: np.ndarray,
                               steps: np.ndarray) -> np.ndarray:
    r"""The symmetrized central-difference Hessian from the changes of an exact gradient.

    .. math::

        H_{:,j} = \frac{G(z + \delta_j e_j,\; z - \delta_j e_j)}{2 \delta_j}, \qquad
        H \leftarrow \tfrac12 (H + H^T),

    where :math:`G(a, b) = \nabla\mathcal{L}(a) - \nabla\mathcal{L}(b)` (module docstring).

    Parameters
    ----------
    gradient_change : callable
        ``gradient_change(a, b) -> ndarray``: the change of the gradient from point ``b`` to point ``a``.
    z : ndarray, shape (n,)
        The point.
    steps : ndarray, shape (n,)
        The positive steps :math:`\delta_j`.

    Returns
    -------
    ndarray, shape (n, n)
        The symmetric matrix :math:`H` (:math:`2n` gradients).
    """
    n = z.size
    H = np.empty((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = steps[j]
        H[:, j] = gradient_change(z + e, z - e) / (2.0 * steps[j])
    return 0.5 * (H + H.T)


def convexify(H: np.ndarray, floor: float) -> tuple[np.ndarray, int]:
    r"""Absolute-value eigenvalue modification of a symmetric matrix.

    With :math:`H = V \Lambda V^T`, :math:`B = V \max(|\Lambda|, \sigma) V^T` and
    :math:`\sigma = \varphi \max_k |\lambda_k|` (module docstring).

    Parameters
    ----------
    H : ndarray, shape (n, n)
        A finite symmetric matrix.
    floor : float
        :math:`\varphi`, in (0, 1].

    Returns
    -------
    B : ndarray, shape (n, n)
        Symmetric positive definite (:math:`H` itself, symmetrized, if every eigenvalue was at least :math:`\sigma`).
    modified : int
        How many eigenvalues were changed (negative ones flipped, small ones raised to :math:`\sigma`).

    Notes
    -----
    A zero matrix has no scale to floor against: it becomes the identity (every eigenvalue modified).
    """
    lam, V = np.linalg.eigh(H)
    top = float(np.max(np.abs(lam), initial=0.0))
    sigma = floor * top if top > 0.0 else 1.0
    low = lam < sigma
    if not np.any(low):
        return 0.5 * (H + H.T), 0
    B = (V * np.maximum(np.abs(lam), sigma)) @ V.T
    return 0.5 * (B + B.T), int(np.count_nonzero(low))


def pressed_bounds(x: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Which components sit on a bound that the gradient presses against.

    Returns
    -------
    ndarray of bool
        ``(x <= lower and g > 0) or (x >= upper and g < 0)``, componentwise.
    """
    return ((x <= lower) & (g > 0.0)) | ((x >= upper) & (g < 0.0))


def convexify_on_subspaces(H: np.ndarray, normals: np.ndarray, floor: float) -> tuple[np.ndarray, int]:
    r""":math:`B = Z \mathcal{C}(Z^T H Z) Z^T + Y \mathcal{C}(Y^T H Y) Y^T` (module docstring).

    Parameters
    ----------
    H : ndarray, shape (n, n)
        A finite symmetric matrix.
    normals : ndarray, shape (m, n)
        The normals of the binding constraints (any number of rows, dependent ones too).
        :math:`Y` is an orthonormal basis of their span, :math:`Z` of its orthogonal complement.
    floor : float
        :math:`\varphi`, as for :func:`convexify` (applied to each part).

    Returns
    -------
    B : ndarray, shape (n, n)
        Symmetric positive definite; :func:`convexify` of :math:`H` when there are no normals.
    modified : int
        How many eigenvalues of the two parts were changed.
    """
    if not normals.shape[0]:
        return convexify(H, floor)
    _, sv, Vt = np.linalg.svd(normals)
    rank = int(np.count_nonzero(sv > 1e-10 * sv[0])) if sv.size and sv[0] > 0.0 else 0
    B = np.zeros_like(H)
    modified = 0
    for Q in (Vt[rank:].T, Vt[:rank].T):
        if Q.shape[1]:
            Bq, m = convexify(Q.T @ H @ Q, floor)
            B += Q @ Bq @ Q.T
            modified += m
    return 0.5 * (B + B.T), modified


class ExactHessian:
    r"""The convexified central-difference Hessian of the Lagrangian (module docstring).

    It stands in for :class:`DampedBFGS` in the SQP: :attr:`B` is the QP's
    matrix, :meth:`reset` returns it to the scaled diagonal (for the
    projected-gradient fallback), and :meth:`compute` replaces it by the
    convexified Hessian at a new iterate.

    Parameters
    ----------
    scale : ndarray
        Typical magnitude :math:`D_j` of each variable (positive).
    rel_step : float, default 1e-5
        :math:`\epsilon`: the difference step of variable ``j`` is :math:`\epsilon D_j`.
    floor : float, default 1e-8
        :math:`\varphi`, the eigenvalue floor relative to the largest magnitude (:func:`convexify`).

    Attributes
    ----------
    B : ndarray
        The current matrix: the scaled diagonal :math:`\mathrm{diag}(1/D^2)` until the first :meth:`compute`.
    n_computed : int
        Hessians computed (each :math:`2 \dim z` gradients).
    n_modified : int
        Hessians whose convexification changed at least one eigenvalue.
    """

    def __init__(self, scale: np.ndarray, rel_step: float = 1e-5, floor: float = 1e-8):
        self.scale = np.asarray(scale, dtype=float)
        self.steps = float(rel_step) * self.scale
        self.floor = float(floor)
        self.n_computed = 0
        self.n_modified = 0
        self.B = self.initial()

    def initial(self) -> np.ndarray:
        """The scaled diagonal :math:`\\mathrm{diag}(1/D^2)`."""
        return np.diag(1.0 / self.scale**2)

    def reset(self) -> None:
        """Back to the scaled diagonal."""
        self.B = self.initial()

    def compute(self, z: np.ndarray, gradient_change: Callable[[np.ndarray, np.ndarray], np.ndarray],
                normals: np.ndarray | None = None) -> bool:
        """Set :attr:`B` to the convexified Hessian at ``z`` (:func:`central_difference_hessian`, :func:`convexify`).

        Parameters
        ----------
        z : ndarray
            The point.
        gradient_change : callable
            As for :func:`central_difference_hessian`.
        normals : ndarray, shape (m, n), optional
            The normals of the constraints that bind at ``z``: the matrix is convexified on their
            null space and its complement apart (:func:`convexify_on_subspaces`). None: no binding constraints.

        Returns
        -------
        bool
            False, with :attr:`B` unchanged, if the differences are not finite.
        """
        H = central_difference_hessian(gradient_change, z, self.steps)
        if not np.all(np.isfinite(H)):
            return False
        self.B, modified = convexify_on_subspaces(H, np.zeros((0, z.size)) if normals is None else normals,
                                                  self.floor)
        self.n_computed += 1
        self.n_modified += bool(modified)
        return True

r"""Damped BFGS: a positive-definite Hessian approximation for a non-convex cost.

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
update is not finite.
"""

from __future__ import annotations

import numpy as np

from .jit import small_kernel

__all__ = ["DampedBFGS"]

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

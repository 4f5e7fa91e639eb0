r"""Automatic derivatives by central differences.

Derivatives that a user does not supply are computed by central differences
with a per-coordinate step

.. math::

    h_j = \epsilon^{1/3} \max(1, |x_j|), \qquad
    \frac{\partial f}{\partial x_j} \approx \frac{f(x + h_j e_j) - f(x - h_j e_j)}{2 h_j},

where :math:`\epsilon` is the machine epsilon. The truncation error is
:math:`O(h^2 f''')` and the rounding error :math:`O(\epsilon |f| / h)`; with this
step both are about :math:`\epsilon^{2/3} \approx 4\cdot 10^{-11}` relative to the
scale of :math:`f` and its third derivative. The step is chosen once (not
adapted), so the approximation is a smooth function of ``x`` and the adjoint
gradient built on it stays consistent to about that accuracy. Each automatic
Jacobian costs ``2 n`` evaluations of the function; supply analytic Jacobians
for speed, and check them with :func:`~sqpbmpc.checks.check_derivatives`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["fd_jacobian", "fd_row_jacobians", "fd_gradient"]

_STEP = np.finfo(float).eps ** (1.0 / 3.0)


def fd_jacobian(fun: Callable[..., np.ndarray], x: np.ndarray, *args) -> np.ndarray:
    """Central-difference Jacobian of a vector function with respect to its first argument.

    Parameters
    ----------
    fun : callable
        ``fun(x, *args) -> ndarray (m,)``.
    x : ndarray, shape (k,)
        Point of differentiation.
    *args
        Further arguments passed to ``fun`` unchanged.

    Returns
    -------
    ndarray, shape (m, k)
        :math:`\\partial f / \\partial x` with columns computed as
        :math:`(f(x + h_j e_j) - f(x - h_j e_j)) / (2 h_j)`.
    """
    x = np.asarray(x, dtype=float)
    k = x.shape[0]
    cols = []
    xp = x.copy()
    for j in range(k):
        h = _STEP * max(1.0, abs(x[j]))
        xp[j] = x[j] + h
        fp = np.asarray(fun(xp, *args), dtype=float)
        xp[j] = x[j] - h
        fm = np.asarray(fun(xp, *args), dtype=float)
        xp[j] = x[j]
        cols.append((fp - fm) / (2.0 * h))
    if not cols:
        m = np.asarray(fun(x, *args), dtype=float).reshape(-1).shape[0]
        return np.zeros((m, 0))
    return np.stack([np.reshape(c, -1) for c in cols], axis=1)


def fd_row_jacobians(fun: Callable[..., np.ndarray], X: np.ndarray, *args) -> np.ndarray:
    """Central-difference Jacobians of a row-wise function, all rows at once.

    For ``fun(X, *args) -> ndarray (K, m)`` whose row ``k`` depends on ``X[k]``
    only (a function evaluated at ``K`` points in one call), the Jacobian of
    every row with respect to its own point, with the step rule of
    :func:`fd_jacobian` applied per element: ``2 k`` calls of ``fun`` for
    ``X`` of shape ``(K, k)``.

    Returns
    -------
    ndarray, shape (K, m, k)
    """
    X = np.asarray(X, dtype=float)
    K, k = X.shape
    m = np.asarray(fun(X, *args), dtype=float).reshape(K, -1).shape[1]
    out = np.zeros((K, m, k))
    Xp = X.copy()
    for j in range(k):
        h = _STEP * np.maximum(1.0, np.abs(X[:, j]))
        Xp[:, j] = X[:, j] + h
        fp = np.asarray(fun(Xp, *args), dtype=float).reshape(K, m)
        Xp[:, j] = X[:, j] - h
        fm = np.asarray(fun(Xp, *args), dtype=float).reshape(K, m)
        Xp[:, j] = X[:, j]
        out[:, :, j] = (fp - fm) / (2.0 * h[:, None])
    return out


def fd_gradient(fun: Callable[..., float], x: np.ndarray, *args) -> np.ndarray:
    """Central-difference gradient of a scalar function with respect to its first argument.

    Returns
    -------
    ndarray, shape (k,)
        The gradient, computed as :func:`fd_jacobian` of the scalar function.
    """
    return fd_jacobian(lambda y, *a: np.atleast_1d(fun(y, *a)), x, *args)[0]

r"""Ready-made unicycle behaviors with analytic derivatives.

The plant is the unicycle :math:`\dot x = f(x, u) = (v\cos x_3, v\sin x_3, \omega)`
with input :math:`u = (v, \omega)`. A behavior is the plant closed by a
feedback law :math:`u = \kappa(x, \theta)`; :func:`compose` forms
:math:`f(x, \kappa(x, \theta))` and its Jacobians by the chain rule

.. math::

    \frac{\partial f}{\partial x} = f_x + f_u \kappa_x, \qquad
    \frac{\partial f}{\partial \theta} = f_u \kappa_\theta .

Vector fields :math:`u(p, \theta)` over the position :math:`p = (x_1, x_2)`
are followed in the smooth form of the paper's eq. (23) (with
:math:`k_v = k_\omega = 1`): with :math:`h = (\cos x_3, \sin x_3)`,

.. math::

    v = u \cdot h, \qquad \omega = h \times u = h_1 u_2 - h_2 u_1,

which equals :math:`|u|\cos\varphi`, :math:`|u|\sin\varphi` for
:math:`\varphi = \operatorname{atan2}(u_2, u_1) - x_3` without any angle wrap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .problem import Behavior

__all__ = [
    "unicycle",
    "unicycle_jacobians",
    "FeedbackLaw",
    "VectorField",
    "compose",
    "unicycle_behavior",
    "vector_field_law",
    "orbit_field",
    "constant_velocity_law",
    "constant_velocity_arc",
]


def unicycle(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    r"""Unicycle dynamics :math:`(v\cos x_3, v\sin x_3, \omega)`."""
    c, s = np.cos(x[2]), np.sin(x[2])
    return np.array([u[0] * c, u[0] * s, u[1]])


def unicycle_jacobians(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Jacobians :math:`(\partial f/\partial x, \partial f/\partial u)` of :func:`unicycle`."""
    c, s = np.cos(x[2]), np.sin(x[2])
    fx = np.array([[0.0, 0.0, -u[0] * s], [0.0, 0.0, u[0] * c], [0.0, 0.0, 0.0]])
    fu = np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])
    return fx, fu


@dataclass(frozen=True)
class FeedbackLaw:
    r"""A parameterized feedback law :math:`u = \kappa(x, \theta)` with its Jacobians.

    Attributes
    ----------
    control : callable
        ``(x, theta) -> u``.
    jacobians : callable
        ``(x, theta) -> (u, du/dx, du/dtheta)``: the control and both Jacobians
        in one call (they share most of their work).
    n_params : int
        :math:`\dim\theta`.
    name : str
        Label.
    """

    control: Callable[[np.ndarray, np.ndarray], np.ndarray]
    jacobians: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
    n_params: int
    name: str = "feedback law"


@dataclass(frozen=True)
class VectorField:
    r"""A parameterized planar vector field :math:`u(p, \theta)` with its Jacobians.

    Attributes
    ----------
    value : callable
        ``(p, theta) -> u`` with ``p`` and ``u`` of shape (2,).
    jacobians : callable
        ``(p, theta) -> (u, du/dp (2, 2), du/dtheta (2, n_params))``.
    n_params : int
        :math:`\dim\theta`.
    name : str
        Label.
    """

    value: Callable[[np.ndarray, np.ndarray], np.ndarray]
    jacobians: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
    n_params: int
    name: str = "vector field"


def compose(
    plant: Callable[[np.ndarray, np.ndarray], np.ndarray],
    plant_jacobians: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    law: FeedbackLaw,
    name: str | None = None,
) -> Behavior:
    r"""Close a plant :math:`f(x, u)` with a feedback law :math:`\kappa(x, \theta)`.

    Parameters
    ----------
    plant : callable
        ``f(x, u) -> dx/dt``.
    plant_jacobians : callable
        ``(x, u) -> (df/dx, df/du)``.
    law : FeedbackLaw
        The feedback law.
    name : str, optional
        Label of the behavior (default: the law's).

    Returns
    -------
    Behavior
        :math:`f_i(x, \theta) = f(x, \kappa(x, \theta))` with analytic
        :math:`f_x + f_u\kappa_x` and :math:`f_u\kappa_\theta`.
    """

    def dynamics(x, theta):
        return plant(x, law.control(x, theta))

    def jac_x(x, theta):
        u, ux, _ = law.jacobians(x, theta)
        fx, fu = plant_jacobians(x, u)
        return fx + fu @ ux

    def jac_params(x, theta):
        u, _, ut = law.jacobians(x, theta)
        _, fu = plant_jacobians(x, u)
        return fu @ ut

    return Behavior(dynamics, law.n_params, jac_x=jac_x, jac_params=jac_params, name=name or law.name)


def unicycle_behavior(law: FeedbackLaw, name: str | None = None) -> Behavior:
    """:func:`compose` with the :func:`unicycle` plant."""
    return compose(unicycle, unicycle_jacobians, law, name)


def vector_field_law(field: VectorField) -> FeedbackLaw:
    r"""The vector-field follower of the paper's eqs. (22)/(23), in smooth form.

    .. math::

        v = u \cdot h, \quad \omega = h_1 u_2 - h_2 u_1, \quad h = (\cos x_3, \sin x_3),

    with the partials of the paper's Theorem 3.2:

    .. math::

        \frac{\partial v}{\partial p} = h^T u_p,\ \
        \frac{\partial v}{\partial x_3} = u \cdot h^\perp,\ \
        \frac{\partial \omega}{\partial p} = h_1 u_{2,p} - h_2 u_{1,p},\ \
        \frac{\partial \omega}{\partial x_3} = -u \cdot h,

    where :math:`h^\perp = (-\sin x_3, \cos x_3)`, and the same with
    :math:`u_\theta` in place of :math:`u_p` for the parameters.
    """

    def control(x, theta):
        u = field.value(x[:2], theta)
        c, s = np.cos(x[2]), np.sin(x[2])
        return np.array([u[0] * c + u[1] * s, c * u[1] - s * u[0]])

    def jacobians(x, theta):
        u, up, ut = field.jacobians(x[:2], theta)
        c, s = np.cos(x[2]), np.sin(x[2])
        v = u[0] * c + u[1] * s
        w = c * u[1] - s * u[0]
        ux = np.empty((2, 3))
        ux[0, :2] = c * up[0] + s * up[1]
        ux[0, 2] = -s * u[0] + c * u[1]
        ux[1, :2] = c * up[1] - s * up[0]
        ux[1, 2] = -v
        uth = np.vstack((c * ut[0] + s * ut[1], c * ut[1] - s * ut[0]))
        return np.array([v, w]), ux, uth

    return FeedbackLaw(control, jacobians, field.n_params, name=f"follow {field.name}")


def orbit_field(center=(0.0, 0.0)) -> VectorField:
    r"""The limit-cycle field of the paper's eq. (25) around ``center``.

    .. math::

        \tilde x = p - c,\quad \gamma = g_c (r - |\tilde x|),\quad
        u = g_s \begin{pmatrix} \gamma & \omega \\ -\omega & \gamma \end{pmatrix} \tilde x,
        \quad \theta = (g_s, g_c, \omega, r).

    Its Jacobians: :math:`u_p = g_s(\gamma I + \omega R - g_c \tilde x \tilde x^T/|\tilde x|)`
    with :math:`R = \begin{pmatrix}0 & 1\\ -1 & 0\end{pmatrix}`, and
    :math:`u_\theta = (u/g_s,\ g_s(r - |\tilde x|)\tilde x,\ g_s R\tilde x,\ g_s g_c \tilde x)`.
    """
    c0 = np.asarray(center, dtype=float).copy()

    def value(p, theta):
        gs, gc, w, r = theta
        d = p - c0
        gam = gc * (r - np.hypot(d[0], d[1]))
        return gs * np.array([gam * d[0] + w * d[1], -w * d[0] + gam * d[1]])

    def jacobians(p, theta):
        gs, gc, w, r = theta
        d = p - c0
        rho = np.hypot(d[0], d[1])
        gam = gc * (r - rho)
        rd = np.array([d[1], -d[0]])
        u = gs * (gam * d + w * rd)
        up = gs * np.array([[gam, w], [-w, gam]])
        if rho > 0.0:
            up -= (gs * gc / rho) * np.outer(d, d)
        ut = np.empty((2, 4))
        ut[:, 0] = gam * d + w * rd
        ut[:, 1] = gs * (r - rho) * d
        ut[:, 2] = gs * rd
        ut[:, 3] = gs * gc * d
        return u, up, ut

    return VectorField(value, jacobians, 4, name="orbit field")


def constant_velocity_law() -> FeedbackLaw:
    r"""Open-loop constant inputs :math:`u = \theta = (v, \omega)`: arcs and straight lines."""
    eye = np.eye(2)
    zero = np.zeros((2, 3))

    def control(x, theta):
        return np.asarray(theta, dtype=float)

    def jacobians(x, theta):
        return np.asarray(theta, dtype=float), zero, eye

    return FeedbackLaw(control, jacobians, 2, name="constant-velocity arc")


def constant_velocity_arc() -> Behavior:
    r"""The unicycle driven by constant :math:`(v, \omega)`: :math:`f = (v\cos x_3, v\sin x_3, \omega)`."""
    return unicycle_behavior(constant_velocity_law())

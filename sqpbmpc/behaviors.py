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
Every law here depends on the heading only through :math:`\cos x_3` and
:math:`\sin x_3`, so it is smooth and :math:`2\pi`-periodic in :math:`x_3`.

The library:

- feedback laws (:class:`FeedbackLaw`): :func:`vector_field_law` (follow a
  :class:`VectorField`), :func:`gradient_field_law` (descend a potential, the
  paper's eq. 17) and :func:`constant_velocity_law` (arcs);
- vector fields (:class:`VectorField`): :func:`orbit_field` (limit cycle,
  eq. 25), :func:`goal_field` (go to a goal), :func:`repulsion_field` (push
  away from obstacle points), and :func:`field_sum` to add fields;
- behaviors (:class:`~sqpbmpc.Behavior`): :func:`compose` for any plant,
  :func:`unicycle_behavior` and :func:`constant_velocity_arc` for the unicycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._validation import check_callable, positive_float
from .exceptions import ProblemDefinitionError
from .problem import Behavior

__all__ = [
    "unicycle",
    "unicycle_jacobians",
    "FeedbackLaw",
    "VectorField",
    "compose",
    "unicycle_behavior",
    "vector_field_law",
    "gradient_field_law",
    "orbit_field",
    "goal_field",
    "repulsion_field",
    "field_sum",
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
    state_dim: int | None = None,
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
    state_dim : int, optional
        The plant's state length, declared for the behavior
        (:attr:`Behavior.state_dim <sqpbmpc.Behavior.state_dim>`), so that a
        problem rejects a state of another length by name.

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

    return Behavior(dynamics, law.n_params, jac_x=jac_x, jac_params=jac_params, name=name or law.name,
                    state_dim=state_dim)


def unicycle_behavior(law: FeedbackLaw, name: str | None = None) -> Behavior:
    """:func:`compose` with the :func:`unicycle` plant (state length 3, declared)."""
    return compose(unicycle, unicycle_jacobians, law, name, state_dim=3)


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


def _fixed_gain(value, name: str) -> float | None:
    """A fixed positive gain, or ``None`` when the gain is a parameter."""
    return None if value is None else positive_float(value, f"{name} (a fixed gain, or None for a parameter)",
                                                     ProblemDefinitionError)


def gradient_field_law(
    potential_grad: Callable[[np.ndarray], np.ndarray],
    potential_hess: Callable[[np.ndarray], np.ndarray],
    k_v: float | None = None,
    k_w: float | None = None,
    name: str = "gradient field",
) -> FeedbackLaw:
    r"""The gradient-field follower of the paper's eq. (17): descend a potential :math:`U(p)`.

    With :math:`h = (\cos x_3, \sin x_3)`, the heading, and the 90-degree
    rotation of the paper's eq. (16),

    .. math::

        J = \begin{pmatrix} 0 & -1 \\ 1 & 0 \end{pmatrix}, \qquad
        Jh = (-\sin x_3, \cos x_3),

    the law is

    .. math::

        v = -k_v\, \nabla U(p)^T h, \qquad \omega = -k_\omega\, \nabla U(p)^T J h .

    Signs: the robot drives along :math:`h` when :math:`h` points downhill and
    backs up otherwise, so :math:`\dot U = \nabla U^T \dot p = -k_v (\nabla U^T h)^2 \le 0`;
    and it turns towards the descent direction :math:`-\nabla U`, since the
    turning part of :math:`\tfrac{d}{dt}\, h^T(-\nabla U) = \omega\,(Jh)^T(-\nabla U)
    = k_\omega ((Jh)^T \nabla U)^2 \ge 0`. With :math:`k_v = k_\omega = 1` this is
    :func:`vector_field_law` of the field :math:`u = -\nabla U`. For a positive
    definite :math:`U` it stabilizes the set :math:`\{p = 0\}` whatever the
    heading (the paper's Theorem 3.1; near :math:`p = 0` the convergence is
    slow, as the heading turns at a rate proportional to :math:`|\nabla U|`).

    Parameters
    ----------
    potential_grad : callable
        ``p -> ndarray (2,)``, the gradient :math:`\nabla U(p)`.
    potential_hess : callable
        ``p -> ndarray (2, 2)``, the Hessian :math:`\nabla^2 U(p)`, i.e. the
        Jacobian of ``potential_grad``: entry ``[i, j]`` is
        :math:`\partial (\nabla U)_i / \partial p_j`.
    k_v, k_w : float or None, default None
        The gains :math:`k_v, k_\omega`. ``None`` makes the gain a parameter of
        the behavior; a number fixes it (it must be finite and > 0). The
        parameter vector holds the free gains in the order
        :math:`\theta = (k_v, k_\omega)`: both by default (``n_params = 2``),
        one if the other is fixed, none (``n_params = 0``, pure switch-time
        optimization) if both are fixed.
    name : str, default "gradient field"
        Label; the law is called ``"descend <name>"``.

    Returns
    -------
    FeedbackLaw
        The law with analytic Jacobians

        .. math::

            \frac{\partial v}{\partial p} = -k_v\, h^T \nabla^2 U,\quad
            \frac{\partial v}{\partial x_3} = -k_v\, \nabla U^T J h,\quad
            \frac{\partial \omega}{\partial p} = -k_\omega\, (Jh)^T \nabla^2 U,\quad
            \frac{\partial \omega}{\partial x_3} = k_\omega\, \nabla U^T h,

        and :math:`\partial v/\partial k_v = -\nabla U^T h`,
        :math:`\partial \omega/\partial k_\omega = -\nabla U^T J h` (the other
        two parameter partials vanish).

    Raises
    ------
    ProblemDefinitionError
        If a callable is missing or a fixed gain is not a positive number.

    Examples
    --------
    Descend :math:`U(p) = \tfrac12 p^T p` with both gains as parameters:

    >>> import numpy as np
    >>> law = gradient_field_law(lambda p: p, lambda p: np.eye(2))
    >>> law.n_params
    2
    >>> v, w = law.control(np.array([1.0, 0.0, np.pi / 2]), np.array([1.0, 1.0]))
    >>> bool(abs(v) < 1e-12), float(w)  # facing across the descent direction: turn left
    (True, 1.0)
    """
    check_callable(potential_grad, "potential_grad", ProblemDefinitionError)
    check_callable(potential_hess, "potential_hess", ProblemDefinitionError)
    fixed = (_fixed_gain(k_v, "k_v"), _fixed_gain(k_w, "k_w"))
    free = tuple(i for i, g in enumerate(fixed) if g is None)  # 0: k_v, 1: k_w

    def gains(theta):
        k = list(fixed)
        for j, i in enumerate(free):
            k[i] = theta[j]
        return k

    def control(x, theta):
        kv, kw = gains(theta)
        g = np.asarray(potential_grad(x[:2]), dtype=float)
        c, s = np.cos(x[2]), np.sin(x[2])
        return np.array([-kv * (g[0] * c + g[1] * s), -kw * (g[1] * c - g[0] * s)])

    def jacobians(x, theta):
        kv, kw = gains(theta)
        g = np.asarray(potential_grad(x[:2]), dtype=float)
        H = np.asarray(potential_hess(x[:2]), dtype=float)
        c, s = np.cos(x[2]), np.sin(x[2])
        gh = g[0] * c + g[1] * s  # grad U . h
        gjh = g[1] * c - g[0] * s  # grad U . J h
        ux = np.empty((2, 3))
        ux[0, :2] = -kv * (c * H[0] + s * H[1])
        ux[0, 2] = -kv * gjh
        ux[1, :2] = -kw * (c * H[1] - s * H[0])
        ux[1, 2] = kw * gh
        ut = np.zeros((2, len(free)))
        for j, i in enumerate(free):
            ut[i, j] = -gh if i == 0 else -gjh
        return np.array([-kv * gh, -kw * gjh]), ux, ut

    return FeedbackLaw(control, jacobians, len(free), name=f"descend {name}")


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


def _as_point(value, name: str) -> np.ndarray:
    try:
        p = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemDefinitionError(f"{name} must be a point (x, y), got {value!r}") from exc
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ProblemDefinitionError(f"{name} must be a finite point of shape (2,), got {value!r}")
    return p


def goal_field(goal, saturation: float | None = None) -> VectorField:
    r"""A go-to-goal field: a linear pull towards ``goal``, optionally saturated.

    With :math:`e = x_g - p` and :math:`\theta = (g,)`, the gain,

    .. math::

        u = g\, q\, e, \qquad
        q = \begin{cases} 1 & \text{(no saturation)} \\
            \left(1 + |e|^2 / s^2\right)^{-1/2} & \text{(saturation } s\text{)} \end{cases}

    The linear field is :math:`-\nabla` of :math:`\tfrac{g}{2}|p - x_g|^2`. The
    saturated one behaves like the linear one near the goal and keeps
    :math:`|u| < g s` far from it, so a distant goal does not ask for a huge speed.

    Parameters
    ----------
    goal : array_like, shape (2,)
        The goal position :math:`x_g`.
    saturation : float, optional
        The distance scale :math:`s > 0` (fixed, not a parameter); no
        saturation when omitted.

    Returns
    -------
    VectorField
        ``n_params = 1`` with the Jacobians

        .. math::

            u_p = -g\left(q I - \frac{q^3}{s^2} e e^T\right), \qquad u_g = q\, e

        (:math:`u_p = -g I` without saturation).

    Raises
    ------
    ProblemDefinitionError
        If ``goal`` is not a finite point or ``saturation`` is not positive.
    """
    xg = _as_point(goal, "goal")
    inv_s2 = 0.0 if saturation is None else 1.0 / positive_float(saturation, "saturation", ProblemDefinitionError) ** 2
    eye = np.eye(2)

    def value(p, theta):
        e = xg - p
        q = 1.0 / np.sqrt(1.0 + inv_s2 * (e[0] ** 2 + e[1] ** 2))
        return (theta[0] * q) * e

    def jacobians(p, theta):
        g = theta[0]
        e = xg - p
        q = 1.0 / np.sqrt(1.0 + inv_s2 * (e[0] ** 2 + e[1] ** 2))
        up = -g * (q * eye - (inv_s2 * q**3) * np.outer(e, e))
        return (g * q) * e, up, (q * e).reshape(2, 1)

    label = "goal field" if saturation is None else "saturated goal field"
    return VectorField(value, jacobians, 1, name=label)


def repulsion_field(points, decay: float = 4.0) -> VectorField:
    r"""A smooth repulsion from obstacle points: the negative gradient of Gaussian bumps.

    With :math:`d_k = p - o_k` for the points :math:`o_k`, the fixed decay
    :math:`\beta` and :math:`\theta = (a,)`, the strength,

    .. math::

        u = a \sum_k e^{-\beta |d_k|^2}\, d_k
          = -\nabla_p \Bigl(\frac{a}{2\beta} \sum_k e^{-\beta |d_k|^2}\Bigr).

    The bumps are those of the navigation cost (``decay`` plays ``rho4``). Each
    point pushes radially outwards, hardest at distance :math:`1/\sqrt{2\beta}`
    (where its push is :math:`a/\sqrt{2 e \beta}`), and not at all at the point
    itself, so the field is smooth everywhere. A circle or a wall is
    represented by points on its boundary, as a range scan returns them; an
    empty set of points gives the zero field.

    Parameters
    ----------
    points : array_like, shape (m, 2) or (2,)
        The obstacle points :math:`o_k` (one point may be given as a pair).
    decay : float, default 4.0
        :math:`\beta > 0` (fixed, not a parameter).

    Returns
    -------
    VectorField
        ``n_params = 1`` with the Jacobians

        .. math::

            u_p = a \sum_k e^{-\beta |d_k|^2} \left(I - 2\beta\, d_k d_k^T\right), \qquad
            u_a = \sum_k e^{-\beta |d_k|^2}\, d_k .

    Raises
    ------
    ProblemDefinitionError
        If the points are not finite pairs or ``decay`` is not positive.
    """
    try:
        pts = np.array(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemDefinitionError(f"points must be an array of shape (m, 2), got {points!r}") from exc
    if pts.shape == (2,):
        pts = pts.reshape(1, 2)
    elif pts.size == 0:
        pts = pts.reshape(0, 2)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        raise ProblemDefinitionError(f"points must be finite, of shape (m, 2); got shape {pts.shape}")
    beta = positive_float(decay, "decay", ProblemDefinitionError)
    eye = np.eye(2)

    def push(p):
        d = p - pts
        b = np.exp(-beta * np.einsum("ij,ij->i", d, d))
        return d, b, b @ d

    def value(p, theta):
        return theta[0] * push(p)[2]

    def jacobians(p, theta):
        a = theta[0]
        d, b, bd = push(p)
        up = a * (b.sum() * eye - (2.0 * beta) * (d.T @ (b[:, None] * d)))
        return a * bd, up, bd.reshape(2, 1)

    return VectorField(value, jacobians, 1, name="repulsion field")


def field_sum(*fields: VectorField, name: str | None = None) -> VectorField:
    r"""The sum of vector fields, :math:`u(p, \theta) = \sum_j u_j(p, \theta_j)`.

    The parameter vector is the concatenation
    :math:`\theta = (\theta_1, \theta_2, \dots)` in the order of the arguments,
    and the Jacobians are

    .. math::

        u_p = \sum_j u_{j,p}, \qquad
        u_\theta = \begin{pmatrix} u_{1,\theta_1} & u_{2,\theta_2} & \cdots \end{pmatrix}.

    Parameters
    ----------
    *fields : VectorField
        At least one field.
    name : str, optional
        Label (default: the fields' labels joined by ``" + "``).

    Returns
    -------
    VectorField
        With ``n_params`` the sum of the fields' ``n_params``.

    Raises
    ------
    ProblemDefinitionError
        If no field is given or an argument is not a :class:`VectorField`.

    Examples
    --------
    Go to a goal around an obstacle point, :math:`\theta = (g, a)`:

    >>> f = field_sum(goal_field((10.0, 0.0)), repulsion_field([(5.0, 0.2)]))
    >>> f.n_params, f.name
    (2, 'goal field + repulsion field')
    """
    if not fields:
        raise ProblemDefinitionError("field_sum needs at least one VectorField")
    for j, f in enumerate(fields):
        if not isinstance(f, VectorField):
            raise ProblemDefinitionError(f"field_sum argument {j} is a {type(f).__name__}, not a VectorField")
    off = np.cumsum([0] + [f.n_params for f in fields])
    parts = tuple((f, int(off[j]), int(off[j + 1])) for j, f in enumerate(fields))
    n = int(off[-1])

    def value(p, theta):
        u = np.zeros(2)
        for f, a, b in parts:
            u = u + f.value(p, theta[a:b])
        return u

    def jacobians(p, theta):
        u = np.zeros(2)
        up = np.zeros((2, 2))
        ut = np.empty((2, n))
        for f, a, b in parts:
            ui, upi, uti = f.jacobians(p, theta[a:b])
            u = u + ui
            up = up + upi
            ut[:, a:b] = uti
        return u, up, ut

    return VectorField(value, jacobians, n, name=name or " + ".join(f.name for f in fields))


def constant_velocity_law() -> FeedbackLaw:
    r"""Open-loop constant inputs :math:`u = \theta = (v, \omega)`: arcs and straight lines.

    The control is a new array (not ``theta`` itself), and the Jacobians
    :math:`u_x = 0`, :math:`u_\theta = I` are new arrays on every call, so a
    caller may modify what it receives.
    """

    def control(x, theta):
        return np.array(theta, dtype=float)

    def jacobians(x, theta):
        return np.array(theta, dtype=float), np.zeros((2, len(x))), np.eye(2)

    return FeedbackLaw(control, jacobians, 2, name="constant-velocity arc")


def constant_velocity_arc() -> Behavior:
    r"""The unicycle driven by constant :math:`(v, \omega)`: :math:`f = (v\cos x_3, v\sin x_3, \omega)`."""
    return unicycle_behavior(constant_velocity_law())

"""Settings of the SQP (:func:`~sqpbmpc.solve_sqp`): one frozen dataclass, validated on creation."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Any, Iterator, Mapping

from ._validation import non_negative_float, non_negative_int, positive_float, real_number
from .exceptions import InvalidArgumentError

__all__ = ["SQPOptions", "HESSIANS"]

#: The values of :attr:`SQPOptions.hessian`.
HESSIANS = ("bfgs", "exact")


class _FrozenMapping(Mapping):
    """A read-only, picklable copy of a mapping."""

    def __init__(self, data: Mapping):
        self._data = dict(data)

    def __getitem__(self, key):
        return self._data[key]

    def __iter__(self) -> Iterator:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return repr(self._data)

    def __eq__(self, other) -> bool:
        return isinstance(other, Mapping) and dict(self) == dict(other)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._data.items(), key=repr)))


@dataclass(frozen=True)
class SQPOptions:
    """Settings of :func:`solve_sqp` (frozen; a misspelled field fails at once)."""

    #: Stop when the projected-gradient norm is at most this.
    tol: float = 1e-6
    #: Largest number of SQP iterations.
    max_iter: int = 200
    #: Wall-time budget in seconds (real-time use); the best iterate so far is returned.
    max_time: float = math.inf
    #: Stop when the accepted step is at most this (infinity norm).
    step_tol: float = 1e-12
    #: Stop when an accepted step lowers the cost by at most ``ftol * max(1, |J|)`` (0: off).
    #: Receding-horizon use wants this: the next step re-plans anyway.
    ftol: float = 0.0
    #: Armijo sufficient-decrease constant :math:`c_1`.
    armijo: float = 1e-4
    #: Backtracking factor of the line search.
    backtrack: float = 0.5
    #: Largest number of backtracking steps per line search.
    max_backtracks: int = 40
    #: Tolerance passed to the QP backend (mapped to its own option names); None keeps its defaults.
    qp_tol: float | None = 1e-10
    #: Further options passed verbatim to the QP backend.
    qp_options: Mapping[str, Any] = field(default_factory=dict)
    #: Backends tried, in order, when the chosen one fails (those not installed are skipped).
    qp_fallbacks: tuple[str, ...] = ("clarabel", "osqp")
    #: Bound on each component of a QP step.
    max_step: float = 1e4
    #: A backend point violating the QP's constraints by more than this (relative to each
    #: variable's scale) counts as a failed solve and the fallback takes over.
    qp_violation_tol: float = 1e-6
    #: Points of a QP step within this (relative to each variable's scale) of a bound or of the
    #: previous switch time are set onto it, so that active constraints are hit exactly.
    active_tol: float = 1e-9
    #: Nonlinear constraints count as met when ``h <= constraint_tol``.
    constraint_tol: float = 1e-6
    #: Initial weight of the l1 merit function's constraint term, relative to ``max(1, |J|)``.
    penalty: float = 10.0
    #: Largest weight of the merit function's constraint term.
    max_penalty: float = 1e8
    #: Initial radius :math:`\\Delta_0` of the trust region of problems with nonlinear constraints, in units of
    #: each variable's scale (:attr:`~sqpbmpc.SwitchedProblem.variable_scale`): ``|d_j| <= Delta D_j``.
    trust_radius: float = 0.1
    #: Largest trust-region radius, in the same units.
    max_trust_radius: float = 1.0
    #: Largest number of second-order corrections of a rejected trust-region step, each from the last
    #: corrected trial while its violation falls (Wachter and Biegler's :math:`p_{max} = 4`); 0: none.
    max_soc: int = 4
    #: Powell damping threshold :math:`\\eta` of the BFGS update.
    bfgs_damping: float = 0.2
    #: Largest condition number of the BFGS matrix (smaller eigenvalues are raised).
    bfgs_max_condition: float = 1e8
    #: The QP's matrix: ``"bfgs"`` (damped BFGS, no extra evaluations) or ``"exact"``, the Hessian of the
    #: Lagrangian by central differences of the adjoint gradient, convexified (:mod:`sqpbmpc.hessian`);
    #: ``"exact"`` costs ``2 * dim(z)`` gradient evaluations per iteration, for small, hard or offline problems.
    hessian: str = "bfgs"
    #: Relative difference step of the exact Hessian: variable ``j`` moves by ``hessian_step * D_j``
    #: (:attr:`~sqpbmpc.SwitchedProblem.variable_scale`).
    hessian_step: float = 1e-5
    #: Eigenvalue floor of the exact Hessian relative to its largest eigenvalue magnitude, in (0, 1].
    hessian_floor: float = 1e-8
    #: With ``hessian="bfgs"``: after this many iterations without convergence the QP's matrix becomes the
    #: exact Hessian (as ``hessian="exact"``) for the rest of the solve; ``None``: BFGS throughout.
    #: BFGS picks the basin, the exact Hessian finishes it (:mod:`sqpbmpc.sqp`); :meth:`for_mpc` sets ``None``.
    exact_after: int | None = 30
    #: Largest number of SQP iterations of a problem with nonlinear constraints (the trust-region
    #: iteration), if it should differ from ``max_iter``; ``None``: ``max_iter``. See :meth:`iteration_budget`.
    max_iter_nonlinear: int | None = None

    def __post_init__(self):
        # Checked, not converted: the fields keep the values given.
        err = InvalidArgumentError
        for name in ("tol", "max_time", "armijo", "max_step", "bfgs_max_condition", "constraint_tol", "penalty",
                     "max_penalty", "trust_radius", "max_trust_radius"):
            positive_float(getattr(self, name), f"SQPOptions.{name}", err, allow_inf=True)
        for name in ("step_tol", "ftol", "active_tol"):
            non_negative_float(getattr(self, name), f"SQPOptions.{name}", err, allow_inf=True)
        for name in ("backtrack", "bfgs_damping", "qp_violation_tol", "hessian_step", "hessian_floor"):
            real_number(getattr(self, name), f"SQPOptions.{name}", err)
        if self.qp_tol is not None:
            positive_float(self.qp_tol, "SQPOptions.qp_tol (or None)", err, allow_inf=True)
        for name in ("max_iter", "max_backtracks", "max_soc"):
            non_negative_int(getattr(self, name), f"SQPOptions.{name}", err)
        if self.max_iter_nonlinear is not None:
            non_negative_int(self.max_iter_nonlinear, "SQPOptions.max_iter_nonlinear (or None)", err)
        if self.exact_after is not None:
            non_negative_int(self.exact_after, "SQPOptions.exact_after (or None)", err)
        if not isinstance(self.qp_options, Mapping):
            raise InvalidArgumentError(f"SQPOptions.qp_options must be a mapping, got {self.qp_options!r}")
        if isinstance(self.qp_fallbacks, str) or not all(isinstance(f, str) for f in self.qp_fallbacks):
            raise InvalidArgumentError(f"SQPOptions.qp_fallbacks must be a tuple of names, got {self.qp_fallbacks!r}")
        if not (0.0 < self.backtrack < 1.0):
            raise InvalidArgumentError(f"SQPOptions.backtrack must lie in (0, 1), got {self.backtrack!r}")
        if not (0.0 < self.armijo < 0.5):
            raise InvalidArgumentError(f"SQPOptions.armijo must lie in (0, 0.5), got {self.armijo!r}")
        if not (0.0 < self.bfgs_damping < 1.0):
            raise InvalidArgumentError(f"SQPOptions.bfgs_damping must lie in (0, 1), got {self.bfgs_damping!r}")
        if self.hessian not in HESSIANS:
            raise InvalidArgumentError(f"SQPOptions.hessian must be one of {', '.join(map(repr, HESSIANS))}, "
                                       f"got {self.hessian!r}")
        if not (0.0 < self.hessian_step < 1.0):
            raise InvalidArgumentError(f"SQPOptions.hessian_step must lie in (0, 1), got {self.hessian_step!r}")
        if not (0.0 < self.hessian_floor <= 1.0):
            raise InvalidArgumentError(f"SQPOptions.hessian_floor must lie in (0, 1], got {self.hessian_floor!r}")
        if not (self.qp_violation_tol > 0.0):
            raise InvalidArgumentError(f"SQPOptions.qp_violation_tol must be > 0, got {self.qp_violation_tol!r}")
        object.__setattr__(self, "qp_options", _FrozenMapping(self.qp_options))
        object.__setattr__(self, "qp_fallbacks", tuple(self.qp_fallbacks))

    @classmethod
    def for_mpc(cls, **changes) -> "SQPOptions":
        """Real-time settings for receding-horizon use, the default of :class:`~sqpbmpc.MPCController`.

        ``ftol = 1e-5`` and ``max_iter = 25``: each step is warm-started from
        the previous plan and re-planned ``dt`` later, so the last digits of the
        optimum are not worth iterations. Measured on the reference problems
        (``docs/performance``), this stops after a median of 4 to 6
        iterations with closed-loop costs equal to full convergence within run
        to run scatter.

        With nonlinear constraints the budget is four times ``max_iter``
        (``max_iter_nonlinear = 100``) unless given: the trust-region
        iteration's BFGS needs 25 to 100 iterations in about one step in ten
        (after a new scan moved the constraints), and a step that stops
        short of a KKT point is not certified. Measured on the 7 quick
        constrained closed loops (``sqpbmpc experiment constrained --quick``):
        converged steps 89 to 96 % with 25 iterations, 98 to 100 % with 100,
        the median step unchanged (docs/results_constrained). BFGS
        throughout (``exact_after = None``): an exact Hessian's :math:`2 \\dim z`
        gradients per iteration are not worth a real-time step. Any field can
        be overridden; ``max_time`` bounds a step's wall time.
        """
        merged = {"ftol": 1e-5, "max_iter": 25, "exact_after": None, **changes}
        n = merged["max_iter"]
        merged.setdefault("max_iter_nonlinear",
                          4 * int(n) if isinstance(n, numbers.Integral) and not isinstance(n, bool) else None)
        return cls(**merged)

    def iteration_budget(self, nonlinear: bool) -> int:
        """The iteration budget of a solve.

        Parameters
        ----------
        nonlinear : bool
            Whether the problem has nonlinear constraints (the trust-region iteration).

        Returns
        -------
        int
            ``max_iter_nonlinear`` if ``nonlinear`` and it is set, else ``max_iter``.
        """
        return self.max_iter if not nonlinear or self.max_iter_nonlinear is None else self.max_iter_nonlinear

    def with_budget(self, max_iter: int) -> "SQPOptions":
        """A copy whose every iteration budget is ``max_iter``: ``max_iter`` set, ``max_iter_nonlinear`` cleared."""
        return self.replace(max_iter=max_iter, max_iter_nonlinear=None)

    def replace(self, **changes) -> "SQPOptions":
        """A copy with some fields changed."""
        known = {f.name for f in fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise InvalidArgumentError(f"unknown SQPOptions field(s): {sorted(unknown)}")
        return SQPOptions(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **changes})

"""The exception hierarchy of sqpbmpc.

Every error the library raises derives from :class:`SQPBMPCError`; each
subclass also derives from the built-in exception it resembles, so callers can
catch either the library root or the familiar built-in. Foreign errors are
chained (``raise ... from exc``).

Inputs are validated where they enter the library (problem construction,
:class:`~sqpbmpc.SQPOptions`, :func:`~sqpbmpc.solve_sqp`,
:class:`~sqpbmpc.MPCController` and its ``step``, the closed loop, the
reference problems' settings, the command line), so a bad input is one of
these errors with a message, never a raw NumPy or Python error from deep
inside. Faults at run time (a failing QP backend, a non-finite simulation) are
recovered by the SQP and the controller and reported in their results; see
the Reliability page of the documentation.
"""

from __future__ import annotations

__all__ = [
    "SQPBMPCError",
    "ProblemDefinitionError",
    "InvalidArgumentError",
    "SimulationError",
    "UnknownSolverError",
]


class SQPBMPCError(Exception):
    """Root of every exception raised by sqpbmpc."""


class ProblemDefinitionError(SQPBMPCError, ValueError):
    """A problem, behavior, cost or constraint is defined inconsistently."""


class InvalidArgumentError(SQPBMPCError, ValueError):
    """An argument of a call (state, parameters, switch times, options) is invalid."""


class SimulationError(SQPBMPCError, FloatingPointError):
    """The forward simulation produced a non-finite state or cost.

    Also raised for an :class:`ArithmeticError` (``OverflowError`` of Python
    floats, ``math.exp``, ...) raised by a behavior or a running cost during
    the simulation or the adjoint sweep. Inside :func:`~sqpbmpc.solve_sqp` it
    rejects a trial point (or ends the solve with status
    :attr:`~sqpbmpc.SQPStatus.SIMULATION_FAILED` at the start), and
    :meth:`MPCController.step <sqpbmpc.MPCController.step>` recovers from it;
    it reaches the caller from :meth:`~sqpbmpc.SwitchedProblem.cost` and its
    siblings, and from :func:`~sqpbmpc.simulate_closed_loop` when the true
    plant itself becomes non-finite.

    Attributes
    ----------
    interval : int
        Index of the interval in which the first non-finite value appeared.
    time : float
        Absolute time of the integration step that produced it.
    """

    def __init__(self, message: str, interval: int = -1, time: float = float("nan")):
        super().__init__(message)
        self.interval = interval
        self.time = time


class UnknownSolverError(SQPBMPCError, ValueError):
    """A QP backend name is not available; the message lists the available ones."""

"""The exception hierarchy of sqpbmpc.

Every error the library raises derives from :class:`SQPBMPCError`; each
subclass also derives from the built-in exception it resembles, so callers can
catch either the library root or the familiar built-in.
"""

from __future__ import annotations

__all__ = [
    "SQPBMPCError",
    "ProblemDefinitionError",
    "InvalidArgumentError",
    "SimulationError",
    "QPSolverError",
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


class QPSolverError(SQPBMPCError, RuntimeError):
    """A QP backend failed (raised, reported no solution, or returned non-finite values)."""


class UnknownSolverError(SQPBMPCError, ValueError):
    """A QP backend name is not available; the message lists the available ones."""

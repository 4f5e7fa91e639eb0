"""The argument checks shared by the library: one function per kind of value.

Every function takes the value, the name to report it under and the library
exception to raise (:class:`~sqpbmpc.ProblemDefinitionError` for what defines
a problem, behavior, cost or constraint; :class:`~sqpbmpc.InvalidArgumentError`
for the arguments of a call), and returns the value converted (a ``float``,
an ``int``, a float array). The message always starts with the name.

What counts as a number: an instance of :class:`numbers.Real` (``int``,
``float``, NumPy integer and floating scalars, ``fractions.Fraction``) or a
zero-dimensional real NumPy array; never a ``bool`` (``True`` is not a
horizon), a string, or an array with elements. An integer must be integral in
type (``2.0`` is not a number of steps).
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Callable

import numpy as np

from .exceptions import SQPBMPCError

__all__ = [
    "real_number",
    "finite_float",
    "positive_float",
    "non_negative_float",
    "integer",
    "non_negative_int",
    "positive_int",
    "float_vector",
    "check_callable",
]

ErrorType = type[SQPBMPCError]


def _real(value: Any) -> float | None:
    """``value`` as a float if it is a real scalar (see the module docstring), else ``None``."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf":
        return float(value)
    return None


def real_number(value: Any, name: str, error: ErrorType) -> float:
    """A real number, infinities allowed, NaN not.

    Parameters
    ----------
    value : object
        The value to check.
    name : str
        How the message names it (``"SQPOptions.tol"``, ``"horizon"``).
    error : type
        The library exception to raise.

    Returns
    -------
    float

    Raises
    ------
    error
        ``"<name> must be a number, got <value>"`` for anything else, NaN included.
    """
    v = _real(value)
    if v is None or math.isnan(v):
        raise error(f"{name} must be a number, got {value!r}")
    return v


def finite_float(value: Any, name: str, error: ErrorType) -> float:
    """A finite real number.

    Parameters are those of :func:`real_number`.

    Returns
    -------
    float

    Raises
    ------
    error
        ``"<name> must be a number, got ..."`` for a non-number, ``"<name> must
        be finite, got ..."`` for an infinity or NaN.
    """
    v = _real(value)
    if v is None:
        raise error(f"{name} must be a number, got {value!r}")
    if not math.isfinite(v):
        raise error(f"{name} must be finite, got {v}")
    return v


def positive_float(value: Any, name: str, error: ErrorType, *, allow_inf: bool = False) -> float:
    """A real number ``> 0``, finite unless ``allow_inf``.

    Parameters
    ----------
    value, name, error
        As for :func:`real_number`.
    allow_inf : bool, default False
        Whether ``inf`` is accepted (a time budget, a bound that may be off).

    Returns
    -------
    float

    Raises
    ------
    error
        ``"<name> must be a number, got ..."`` for a non-number, ``"<name> must
        be a finite positive number, got ..."`` (``"a positive number"`` with
        ``allow_inf``) for NaN, a value ``<= 0`` or a rejected infinity.
    """
    v = _real(value)
    if v is None:
        raise error(f"{name} must be a number, got {value!r}")
    if not (v > 0.0 and (allow_inf or math.isfinite(v))):
        kind = "a positive number" if allow_inf else "a finite positive number"
        raise error(f"{name} must be {kind}, got {value!r}")
    return v


def non_negative_float(value: Any, name: str, error: ErrorType, *, allow_inf: bool = False) -> float:
    """A real number ``>= 0``, finite unless ``allow_inf``.

    Parameters are those of :func:`positive_float`.

    Returns
    -------
    float

    Raises
    ------
    error
        ``"<name> must be a number, got ..."`` for a non-number, ``"<name> must
        be a finite number >= 0, got ..."`` (``"a number >= 0"`` with
        ``allow_inf``) for NaN, a negative value or a rejected infinity.
    """
    v = _real(value)
    if v is None:
        raise error(f"{name} must be a number, got {value!r}")
    if not (v >= 0.0 and (allow_inf or math.isfinite(v))):
        kind = "a number >= 0" if allow_inf else "a finite number >= 0"
        raise error(f"{name} must be {kind}, got {value!r}")
    return v


def integer(value: Any, name: str, error: ErrorType, *, minimum: int | None = None) -> int:
    """An integer (``int`` or a NumPy integer, not ``bool``), at least ``minimum`` if given.

    Parameters
    ----------
    value, name, error
        As for :func:`real_number`.
    minimum : int, optional
        Smallest accepted value.

    Returns
    -------
    int

    Raises
    ------
    error
        ``"<name> must be an integer, got ..."``, or with ``minimum`` 0 or 1
        ``"<name> must be a non-negative integer"`` / ``"a positive
        integer"`` (``"an integer >= m"`` otherwise).
    """
    ok = isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
    if not ok and isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iu":
        ok, value = True, value.item()
    if not ok or (minimum is not None and value < minimum):
        kind = {None: "an integer", 0: "a non-negative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}")
        raise error(f"{name} must be {kind}, got {value!r}")
    return int(value)


def non_negative_int(value: Any, name: str, error: ErrorType) -> int:
    """An integer ``>= 0``: :func:`integer` with ``minimum=0``."""
    return integer(value, name, error, minimum=0)


def positive_int(value: Any, name: str, error: ErrorType) -> int:
    """An integer ``>= 1``: :func:`integer` with ``minimum=1``."""
    return integer(value, name, error, minimum=1)


def float_vector(value: Any, name: str, error: ErrorType) -> np.ndarray:
    """A one-dimensional array of finite floats (a scalar becomes a vector of length 1).

    Parameters are those of :func:`real_number`.

    Returns
    -------
    ndarray, shape (n,)
        A float64 array (a new one unless ``value`` already is one).

    Raises
    ------
    error
        ``"<name> must be an array of numbers"``, ``"<name> must be
        one-dimensional, got shape ..."`` or ``"<name> contains non-finite
        values: ..."``.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be an array of numbers") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise error(f"{name} must be one-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} contains non-finite values: {arr}")
    return arr


def check_callable(value: Any, name: str, error: ErrorType, *, optional: bool = False) -> Callable | None:
    """A callable, or ``None`` when ``optional``.

    Parameters
    ----------
    value, name, error
        As for :func:`real_number`.
    optional : bool, default False
        Whether ``None`` is accepted.

    Returns
    -------
    callable or None
        ``value`` itself.

    Raises
    ------
    error
        ``"<name> must be callable, got <type>"``.
    """
    if value is None and optional:
        return None
    if not callable(value):
        raise error(f"{name} must be callable, got {type(value).__name__}")
    return value

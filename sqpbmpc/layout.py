"""Packing and unpacking of the decision vector ``z = (theta_0..theta_N, s_1..s_N)``.

The optimizer works on one flat vector. The parameter vectors of the ``N + 1``
intervals come first, in interval order, then the switch times measured from
the start of the horizon, ``s_i = tau_i - t0``. Relative switch times keep the
variables well scaled whatever the absolute time of an MPC step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ._validation import float_vector
from .exceptions import InvalidArgumentError

__all__ = ["Layout"]


@dataclass(frozen=True)
class Layout:
    """Sizes and offsets of the blocks of ``z``.

    Parameters
    ----------
    n_params : tuple of int
        Number of parameters of each of the ``N + 1`` intervals.

    Attributes
    ----------
    n_theta : int
        Total number of behavior parameters.
    offsets : ndarray of int64, shape (N + 2,)
        Start of each interval's parameters in ``z`` (read-only).
    """

    n_params: tuple[int, ...]
    # Derived once: every evaluation reads them.
    n_theta: int = field(init=False, repr=False, compare=False)
    offsets: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        off = np.concatenate(([0], np.cumsum(self.n_params, dtype=np.int64))).astype(np.int64)
        off.setflags(write=False)
        object.__setattr__(self, "n_theta", int(off[-1]))
        object.__setattr__(self, "offsets", off)

    @property
    def n_intervals(self) -> int:
        """Number of intervals ``N + 1``."""
        return len(self.n_params)

    @property
    def n_switches(self) -> int:
        """Number of switch times ``N``."""
        return len(self.n_params) - 1

    @property
    def size(self) -> int:
        """Length of ``z``."""
        return self.n_theta + self.n_switches

    @property
    def tau_slice(self) -> slice:
        """The slice of ``z`` that holds the relative switch times."""
        return slice(self.n_theta, self.size)

    def theta_slice(self, i: int) -> slice:
        """The slice of ``z`` that holds the parameters of interval ``i``."""
        off = self.offsets
        return slice(int(off[i]), int(off[i + 1]))

    def pack_theta(self, theta: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        """Validate a sequence of ``N + 1`` parameter vectors and concatenate them.

        Raises
        ------
        InvalidArgumentError
            If the number of vectors or any vector's length is wrong, or a value
            is not finite.
        """
        if isinstance(theta, np.ndarray) and theta.ndim == 2 and len(set(self.n_params)) == 1:
            theta = list(theta)
        try:
            seq = list(theta)
        except TypeError as exc:
            raise InvalidArgumentError(
                f"theta must be a sequence of {self.n_intervals} parameter vectors"
            ) from exc
        if len(seq) != self.n_intervals:
            raise InvalidArgumentError(
                f"theta has {len(seq)} parameter vectors; the problem has "
                f"{self.n_intervals} intervals (N + 1 with N = {self.n_switches})"
            )
        try:  # the common case at once: vectors of the right lengths, all finite
            parts = [np.asarray(th, dtype=float) for th in seq]
        except (TypeError, ValueError):
            parts = []
        if parts and all(a.shape == (p,) for a, p in zip(parts, self.n_params)):
            flat = np.concatenate(parts)
            if np.isfinite(flat).all():
                return flat
        parts = []  # else the checks that name the offending vector
        for i, (th, p) in enumerate(zip(seq, self.n_params)):
            arr = float_vector(th, f"theta[{i}]", InvalidArgumentError)
            if arr.shape != (p,):
                raise InvalidArgumentError(
                    f"theta[{i}] has shape {arr.shape}; interval {i} expects ({p},)"
                )
            parts.append(arr)
        flat = np.concatenate(parts) if parts else np.zeros(0)
        return flat

    def unpack_theta(self, z: np.ndarray) -> list[np.ndarray]:
        """The list of per-interval parameter vectors held in ``z`` (copies)."""
        off = self.offsets
        return [np.array(z[off[i] : off[i + 1]], dtype=float) for i in range(self.n_intervals)]

    def theta_views(self, z: np.ndarray) -> list[np.ndarray]:
        """The per-interval parameter vectors held in the array ``z``, as views of it (no copies)."""
        off = self.offsets
        return [z[off[i] : off[i + 1]] for i in range(self.n_intervals)]

    def pack(self, theta: Sequence[np.ndarray], s: np.ndarray) -> np.ndarray:
        """``z`` from parameter vectors and relative switch times.

        Parameters
        ----------
        theta : sequence of N + 1 array_like
            Parameters of every interval (checked by :meth:`pack_theta`).
        s : array_like, shape (N,)
            Switch times relative to the start of the horizon.

        Returns
        -------
        ndarray, shape (size,)

        Raises
        ------
        InvalidArgumentError
            If ``theta`` is malformed (see :meth:`pack_theta`), or ``s`` is not
            a vector of ``N`` finite numbers.
        """
        flat = self.pack_theta(theta)
        s = float_vector(s, "s", InvalidArgumentError)
        if s.shape != (self.n_switches,):
            raise InvalidArgumentError(
                f"s has length {s.shape[0]}; expected length {self.n_switches} (the relative switch times, "
                f"N = {self.n_switches})"
            )
        return np.concatenate((flat, s))

    def unpack(self, z: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Parameter vectors and relative switch times held in ``z`` (copies).

        Raises
        ------
        InvalidArgumentError
            If ``z`` is not a vector of length :attr:`size`.
        """
        z = np.asarray(z, dtype=float)
        if z.shape != (self.size,):
            raise InvalidArgumentError(
                f"z has shape {z.shape}; expected length {self.size} ({self.n_theta} parameters, "
                f"N = {self.n_switches} switch times)"
            )
        return self.unpack_theta(z), np.array(z[self.tau_slice], dtype=float)

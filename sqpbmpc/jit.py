"""Just-in-time compilation with numba, where it is installed.

One switch for the whole library: :func:`numba_available` says whether numba
can be imported, :func:`use_compiled` resolves a ``compiled=`` argument, and
:class:`small_kernel` compiles the optimizer's own small loops (the exact
projection, the damped BFGS update). The model contract, the compiled
simulation and adjoint kernels of a problem's dynamics, is
:mod:`sqpbmpc.compiled`.
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from .exceptions import ProblemDefinitionError

__all__ = ["numba_available", "use_compiled", "small_kernel", "JIT_OPTIONS", "require_numba"]

#: Options of every ``numba.njit`` of the library (the kernels add ``inline`` or ``cache``).
JIT_OPTIONS = dict(cache=False, nogil=True, error_model="numpy")


def numba_available() -> bool:
    """Whether numba can be imported (the compiled path needs it)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def use_compiled(compiled: bool | None) -> bool:
    """Resolve a ``compiled=`` switch: ``None`` means "if numba is installed".

    Raises
    ------
    ProblemDefinitionError
        If ``compiled`` is ``True`` and numba is not installed, or not a bool or ``None``.
    """
    if compiled is None:
        return numba_available()
    if not isinstance(compiled, (bool, np.bool_)):
        raise ProblemDefinitionError(f"compiled must be True, False or None, got {compiled!r}")
    if compiled:
        require_numba()
    return bool(compiled)


def require_numba():
    """The imported :mod:`numba` module.

    Raises
    ------
    ProblemDefinitionError
        If numba is not installed.
    """
    try:
        import numba
    except ImportError as exc:
        raise ProblemDefinitionError(
            "the compiled path needs numba (pip install numba); use the plain path (compiled=False) without it"
        ) from exc
    return numba


class small_kernel:
    """A loop over small arrays, run compiled by numba when it is installed, else as written.

    Used as a decorator on the optimizer's own hot helpers (the projection, the
    BFGS update): plain Python on scalars and preallocated arrays that numba
    compiles as they are. The function is compiled on its first call
    (``numba.njit(cache=True)``, so later processes load it from numba's disk
    cache); without numba the same source runs interpreted and gives the same
    numbers. ``py_func`` is the undecorated function.
    """

    def __init__(self, fn: Callable):
        functools.update_wrapper(self, fn)
        self.py_func = fn
        self._impl = None

    def __call__(self, *args):
        """Call the function, compiling it by numba at the first call when numba is installed."""
        impl = self._impl
        if impl is None:
            impl = self._impl = (require_numba().njit(**{**JIT_OPTIONS, "cache": True})(self.py_func)
                                 if numba_available() else self.py_func)
        return impl(*args)

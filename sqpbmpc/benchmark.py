"""Moved: the timing helper is :func:`sqpbmpc.timing.time_evaluations`.

This module only re-exports it for the callers that still import it from here
(it documents nothing of its own); import from :mod:`sqpbmpc.timing`.
"""

from .timing import time_evaluations  # noqa: F401

__all__: list[str] = []

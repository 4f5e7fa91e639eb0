"""Atomic file writes: a file holds either its old or its whole new content, never a part.

The one place where the library writes files (the experiments' results and
reports through :mod:`sqpbmpc.experiments.io`, the symbolic models' cache).
"""

from __future__ import annotations

import os
import stat
import tempfile
import threading
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text"]


_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's current umask, without changing it where the system tells (Linux), else by a locked swap."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:  # os.umask only reads by writing; restore at once
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _file_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` would leave: the existing file's, or ``0o666`` less the umask for a new one."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def atomic_write_bytes(path, data: bytes) -> None:
    """:func:`atomic_write_text` for bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _file_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates the file 0600 whatever the umask; give it the mode a plain write would.
        if hasattr(os, "fchmod"):
            os.fchmod(fd, mode)
        else:
            os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened or synced)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. Windows, where a folder cannot be opened this way
        return
    try:
        os.fsync(fd)
    except OSError:  # file systems that do not sync folders
        pass
    finally:
        os.close(fd)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` so that ``path`` holds either the old or the whole new content, never a part.

    The content goes to a temporary file in the same folder, which is synced
    and renamed over ``path``; then the folder is synced, so that the rename
    survives a power loss too. The file gets the permissions a plain
    ``open(path, "w")`` would give it: those of the file it replaces, or
    ``0o666`` less the process's umask for a new one (``0o644`` under the usual
    umask ``022``), not the ``0o600`` of a temporary file.
    """
    atomic_write_bytes(path, text.encode("utf-8"))

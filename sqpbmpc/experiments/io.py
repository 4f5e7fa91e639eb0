"""Atomic file writes and output folders that are never overwritten unasked."""

from __future__ import annotations

import csv
import io
import json
import os
import stat
import tempfile
import threading
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..exceptions import InvalidArgumentError

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_write_csv", "atomic_savefig",
           "prepare_output_dir", "to_jsonable"]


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


def _atomic_write(path: Path, data: bytes) -> None:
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
    _atomic_write(Path(path), text.encode("utf-8"))


def to_jsonable(obj: Any) -> Any:
    """Numbers, arrays and containers converted to plain JSON types (non-finite floats as strings)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if np.isfinite(f) else str(f)
    return obj


def atomic_write_json(path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")


def atomic_write_csv(path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """Atomically write a CSV table."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(r)
    atomic_write_text(path, buf.getvalue())


def atomic_savefig(fig, path) -> None:
    """Save a matplotlib figure atomically (PNG), then close it (pyplot keeps open figures alive)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    _atomic_write(Path(path), buf.getvalue())


def prepare_output_dir(path, force: bool = False, marker: str = "summary.json") -> Path:
    """Create an output folder, refusing to overwrite earlier results unless ``force``.

    Raises
    ------
    InvalidArgumentError
        If the folder already holds ``marker`` and ``force`` is false, or the
        path exists and is not a folder, or it cannot be created.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InvalidArgumentError(f"output path {p} exists and is not a folder")
    if (p / marker).exists() and not force:
        raise InvalidArgumentError(f"{p / marker} exists; pass --force to overwrite earlier results")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidArgumentError(f"cannot create the output folder {p}: {exc}") from exc
    return p

"""Atomic file writes and output folders that are never overwritten unasked."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .._atomic import atomic_write_bytes, atomic_write_text
from ..exceptions import InvalidArgumentError

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_write_csv", "atomic_savefig",
           "prepare_output_dir", "to_jsonable"]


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
    atomic_write_bytes(Path(path), buf.getvalue())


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

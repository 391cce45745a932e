"""Crash-safe file writes: a kill at any instant leaves the previous complete version readable.

The new content goes to a temporary file in the same folder, is fsynced, and replaces the old
file by an atomic rename; the folder is fsynced so the rename itself survives a power cut.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import pandas as pd


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> None:
    """Call write(f) on a temporary binary file and atomically move it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically replace a text file's content."""
    atomic_write(path, lambda f: f.write(text.encode()))


def atomic_write_csv(path: str | os.PathLike, frame: pd.DataFrame) -> None:
    """Atomically replace a CSV file with a data frame (no index column)."""
    atomic_write_text(path, frame.to_csv(index=False))

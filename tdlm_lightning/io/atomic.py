"""Crash-safe file writes: a kill or a failed write at any instant leaves the previous complete version.

The new content goes to a temporary file in the same folder, is fsynced, and replaces the old
file by an atomic rename; the folder is fsynced so the rename itself survives a power cut. The
file gets the mode `open()` would give it: that of the file it replaces, else 0666 less the
umask. Any `OSError` on the way (a full disk, a quota, a read-only or lost mount) becomes an
`OutputError` naming the file and the errno, with the previous version still in place. With
``keep`` the version being replaced is first kept under that name (a hard link, so both names
are complete files at every instant; a rename where the file system has no hard links).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import stat
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import pandas as pd

__all__ = ["OutputError", "atomic_write", "atomic_write_csv", "atomic_write_text", "remove_leftovers"]

PLAIN_WORDS = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system",
               errno.EACCES: "permission denied", errno.EPERM: "operation not permitted",
               errno.EIO: "input/output error (a failing disk or a lost network mount)"}
LEFTOVER = re.compile(r"^\..+\.[0-9A-Za-z_]{8}\.tmp$")  # `_temporary`'s names (and mkstemp's of the same form)


class OutputError(OSError):
    """Writing an output failed: the message names the file and the errno; earlier files are intact."""

    def __init__(self, path: Path, cause: OSError) -> None:
        code = cause.errno
        what = PLAIN_WORDS.get(code, cause.strerror) if code is not None else None
        detail = f"{what} ({errno.errorcode.get(code, code)}: {cause.strerror})" if what else str(cause)
        super().__init__(code, f"cannot write {path}: {detail}; the files written before are intact")
        self.path = path

    def __str__(self) -> str:
        return self.strerror


class _Recording:
    """A file that remembers the first OSError of its writes: writers such as torch.save report a
    failed write as another exception, which is then traced back to it."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.error: OSError | None = None

    def record(self, operation: Callable[..., Any], *args: Any) -> Any:
        """operation(file, *args), remembering its OSError."""
        try:
            return operation(self._f, *args)
        except OSError as error:
            self.error = self.error or error
            raise

    def write(self, data: Any) -> int:
        return self.record(type(self._f).write, data)

    def flush(self) -> None:
        self.record(type(self._f).flush)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


def _temporary(path: Path) -> tuple[Path, int]:
    """A new temporary file next to ``path``, with the mode `open()` would give ``path``."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
        except FileExistsError:
            continue
        try:
            os.fchmod(fd, stat.S_IMODE(os.stat(path).st_mode))  # replacing a file keeps its mode
        except FileNotFoundError:
            pass
        return tmp, fd


def _keep(path: Path, keep: Path) -> None:
    """Keep the current ``path`` under ``keep`` before it is replaced."""
    link = keep.with_name(f".{keep.name}.{secrets.token_hex(4)}.tmp")
    try:
        os.link(path, link)
    except OSError:  # no hard links here: `path` is missing until the new one is renamed into place
        os.replace(path, keep)
        return
    try:
        os.replace(link, keep)
    finally:
        link.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None], keep: str | os.PathLike | None = None
                 ) -> None:
    """Call write(f) on a temporary binary file and atomically move it onto `path` (see the module)."""
    path = Path(path)
    tmp: Path | None = None
    recording: _Recording | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp, fd = _temporary(path)
        with os.fdopen(fd, "wb") as f:
            recording = _Recording(f)
            write(recording)
            recording.flush()
            os.fsync(f.fileno())
        if keep is not None and path.exists():
            _keep(path, Path(keep))
        os.replace(tmp, path)
        tmp = None
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except BaseException as error:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        cause = recording.error if recording is not None and recording.error is not None else error
        if isinstance(cause, OSError) and not isinstance(cause, OutputError):
            raise OutputError(path, cause) from error
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically replace a text file's content."""
    atomic_write(path, lambda f: f.write(text.encode()))


def atomic_write_csv(path: str | os.PathLike, frame: pd.DataFrame) -> None:
    """Atomically replace a CSV file with a data frame (no index column)."""
    atomic_write_text(path, frame.to_csv(index=False))


def remove_leftovers(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files a killed writer left in ``folder``; the caller must be the folder's
    only writer (it holds the run directory's lock). Returns what was deleted."""
    folder = Path(folder)
    gone = [p for p in folder.iterdir() if LEFTOVER.match(p.name) and p.is_file()] if folder.is_dir() else []
    for p in gone:
        p.unlink(missing_ok=True)
    return gone

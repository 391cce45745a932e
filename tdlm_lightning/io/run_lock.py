"""One run per run directory: an exclusive lock on `run.lock`, which the OS releases when its holder dies.

A second process started into the same directory (a requeued job while its old copy still
runs, two commands with one `hydra.run.dir`) stops at once with `RunDirBusy`, naming the holder's
pid, host and start time from the file. The lock is `flock`'s, so a holder that was killed (even by
SIGKILL) holds nothing: the file it leaves behind does not block a resume. Within one process the
lock is re-entrant (the Hydra job and the run it builds both take it). A file system without
locks (ENOLCK, EOPNOTSUPP) gives a warning: there two writers are not detected.
"""

from __future__ import annotations

import errno
import fcntl
import os
import socket
import time
import warnings
from pathlib import Path

from tdlm_lightning.io.run_dir import RunDir

__all__ = ["RunDirBusy", "RunDirLock"]

UNSUPPORTED = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


class RunDirBusy(RuntimeError):
    """Another live process holds the run directory."""


class RunDirLock:
    """A hold on a run directory's lock; `release` gives it up (the last hold of a process unlocks)."""

    _held: dict[Path, list[int]] = {}  # lock file -> [fd (or -1 where locks are unsupported), holds]

    def __init__(self, path: Path) -> None:
        self.path = path
        self._released = False

    @classmethod
    def acquire(cls, run_dir: str | os.PathLike) -> RunDirLock:
        """Hold ``run_dir``'s lock (making the folder if needed); RunDirBusy where another process holds it."""
        path = RunDir(Path(run_dir).resolve()).lock
        if path in cls._held:
            cls._held[path][1] += 1
            return cls(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 1024).decode(errors="replace").strip() or "a process that has not yet written its pid"
            os.close(fd)
            raise RunDirBusy(f"run directory {path.parent} is in use by {holder}: one process writes a run; wait for "
                             "it to end (a resume then continues it), or give this one another hydra.run.dir") from None
        except OSError as error:
            os.close(fd)
            if error.errno not in UNSUPPORTED:
                raise
            warnings.warn(f"cannot lock {path} ({errno.errorcode.get(error.errno)}: this file system has no locks): "
                          "a second process started into this run directory would not be stopped", stacklevel=2)
            fd = -1
        else:
            os.ftruncate(fd, 0)
            os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                     .encode())
        cls._held[path] = [fd, 1]
        return cls(path)

    def release(self) -> None:
        """Give up this hold (once); the process's last hold unlocks the directory."""
        if self._released:
            return
        self._released = True
        entry = self._held[self.path]
        entry[1] -= 1
        if entry[1] == 0:
            del self._held[self.path]
            if entry[0] >= 0:
                os.close(entry[0])  # closing the descriptor releases the flock

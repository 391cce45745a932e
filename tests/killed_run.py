"""A training run, as `python train.py` makes it, that meets a fault at a chosen point.

    python tests/killed_run.py RUN_DIR FAULT [KEY=VALUE ...]

FAULT is one of
    N or kill@N          SIGKILL at MD step N, once every other reporter has finished that step
    kill-in-write@NAME:K SIGKILL during the K-th write of the file NAME, with half of it written
    term-twice@N         SIGTERM at MD step N, and again while the checkpoint it asks for is written
    pause@N:FILE         at MD step N create FILE.reached, then wait until FILE exists, and go on
A test-only reporter asks the run to stop at MD step N (its `next_step`).
A kill leaves no cleanup and no flush, as a pre-empted or OOM-killed job; the fault-injection
tests run this script in a subprocess.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir

from tdlm_lightning.io import atomic
from tdlm_lightning.run import build_run, execute
from tdlm_lightning.simulation import SimulationView
from tdlm_lightning.train import CONF_DIR

PAUSE_LIMIT_S = 300


class AtStep:
    """A reporter that ends the chunk at MD step `step` and calls `act()` once the run is there."""

    def __init__(self, step: int, act: Any) -> None:
        self.step, self.act, self.done = step, act, False

    def next_step(self, step: int) -> int | None:
        return self.step if step < self.step else None

    def report(self, view: SimulationView) -> None:
        if view.step >= self.step and not self.done:
            self.done = True
            self.act()


def on_write(name: str, act: Any) -> None:
    """Call act(fd) each time a temporary file of `name` is fsynced (its content all written), until
    it returns True."""
    temporary, fsync, files, done = atomic._temporary, atomic.os.fsync, {}, [False]

    def tracked(path: Path) -> tuple[Path, int]:
        tmp, fd = temporary(path)
        files[fd] = path.name
        return tmp, fd

    def synced(fd: int) -> None:
        if files.pop(fd, None) == name and not done[0]:
            done[0] = bool(act(fd))
        fsync(fd)

    atomic._temporary = tracked
    atomic.os.fsync = synced  # the module's os is the os module: every fsync of the process passes here


def nth(n: int, act: Any) -> Any:
    """An `on_write` action that calls act(fd) at the n-th write."""
    seen = [0]

    def counted(fd: int) -> bool:
        seen[0] += 1
        if seen[0] == n:
            act(fd)
        return seen[0] >= n

    return counted


def kill_half_written(fd: int) -> None:
    os.ftruncate(fd, os.fstat(fd).st_size // 2)
    os.kill(os.getpid(), signal.SIGKILL)


def pause(marker: str) -> None:
    Path(marker + ".reached").touch()
    deadline = time.time() + PAUSE_LIMIT_S
    while not Path(marker).exists():
        if time.time() > deadline:
            sys.exit(f"error: nobody released the pause at {marker}")
        time.sleep(0.05)


def fault_callback(fault: str) -> AtStep | None:
    """The callback of FAULT (None for a fault injected into the writes)."""
    kind, _, where = fault.rpartition("@") if "@" in fault else ("kill", "@", fault)
    if kind == "kill":
        return AtStep(int(where), lambda: os.kill(os.getpid(), signal.SIGKILL))
    if kind == "kill-in-write":
        name, n = where.split(":")
        on_write(name, nth(int(n), kill_half_written))
        return None
    if kind == "term-twice":
        sent = [False]

        def first() -> None:
            sent[0] = True
            os.kill(os.getpid(), signal.SIGTERM)

        on_write("last.ckpt", lambda fd: sent[0] and not os.kill(os.getpid(), signal.SIGTERM))  # during its save
        return AtStep(int(where), first)
    if kind == "pause":
        step, marker = where.split(":", 1)
        return AtStep(int(step), lambda: pause(marker))
    raise SystemExit(f"error: unknown fault {fault!r}")


def main(run_dir: str, fault: str, *overrides: str) -> None:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    callback = fault_callback(fault)
    run = build_run(cfg, run_dir)
    if callback is not None:
        run.machine.reporters.append(callback)  # last: the other reporters see step N first
    execute(run)
    if not fault.startswith("pause"):
        sys.exit(f"error: the run ended without meeting its fault {fault}")


if __name__ == "__main__":
    main(*sys.argv[1:])

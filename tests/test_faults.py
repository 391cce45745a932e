"""Fault injection: kills, signals, full disks, damaged checkpoints and a second writer, then resume.

Every case ends either in the uninterrupted run's files, bit for bit, or in one named error
with every earlier output intact, after which a resume ends in the uninterrupted run's files.
The runs are the tiny ones of `run_outputs.ARGS` (150 MD steps, replicas spawned at step 50,
checkpoints every 13 steps). The suite tries 22 cases:

- a chain of kills and damage: SIGKILL at a random MD step before t_w; the resumed run SIGKILLed
  halfway through its first checkpoint write after t_w (a half-written temporary file left
  behind); the last complete checkpoint then truncated, so that `ckpt_path=last` falls back to
  previous.ckpt with a warning; the dead processes' lock file blocks nothing (4 cases);
- SIGTERM twice, the second while the checkpoint the first asked for is written; then, while
  the resumed run waits at a step, a second `train.py` into its directory, which stops at once
  naming the holder's pid and host before Hydra writes there; the first then completes (2 cases);
- a full disk (ENOSPC injected under the buffered file, as the kernel reports it) at each kind of
  write, one resumed run after the other: the tidy table (metrics.csv), the checkpoint that keeps
  its predecessor (last.ckpt) and the one that does not (before_t_w.ckpt), the overlap matrices
  (overlaps.npz), run.json, a figure, and the end-of-run tables (layers.csv) (7 cases);
- a real full disk: a 600 KiB tmpfs in a private mount namespace, where one can be made (1 case);
- checkpoints refused with their named error and nothing written: empty, truncated, random bytes,
  a CSV, a foreign checkpoint, another format version, other settings, and last.ckpt and
  previous.ckpt both damaged, where the error names before_t_w.ckpt, from which the run then
  resumes (8 cases).
Random steps come from a fixed seed, so a failure reproduces.
"""

from __future__ import annotations

import errno
import io
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

from conftest import compose
from killed_run import AtStep, on_write
from run_outputs import ARGS, ENV, ROOT, assert_same_run, leftovers, snapshot, train
from tdlm_lightning.io import atomic
from tdlm_lightning.io.atomic import OutputError
from tdlm_lightning.io.checkpoint_file import FORMAT_KEY, CheckpointError
from tdlm_lightning.lightning.callbacks.checkpointing import RunInterrupted
from tdlm_lightning.run import build_run, execute

RANDOM = random.Random(30)
EVERY, SPAWN, LAST = 13, 50, 150
DISK = "600k"


def run(run_dir: Path, *extra: str) -> dict:
    """A run in this process, as train.py makes it."""
    return execute(build_run(compose(ARGS + list(extra)), run_dir))


def steps_saved(run_dir: Path, name: str = "last.ckpt") -> int:
    return torch.load(run_dir / "checkpoints" / name, weights_only=False)["tdlm"]["md_step"]


def unchanged(run_dir: Path) -> dict[str, bytes]:
    """The files a refused or failed run must leave as they were (its lock file aside)."""
    return {k: v for k, v in snapshot(run_dir).items() if k != "run.lock" and not k.endswith(".tmp")}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    run(run_dir)
    return run_dir


def test_kills_at_random_steps_and_in_a_checkpoint_write_then_a_damaged_last_checkpoint(reference, tmp_path):
    run_dir = tmp_path / "run"
    first = RANDOM.randint(EVERY + 1, SPAWN - 1)
    killed = train(run_dir, "ckpt_path=last", fault=f"kill@{first}")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert (run_dir / "run.lock").read_text().startswith("pid ")  # the dead holder's, blocking nothing
    resumed_from = steps_saved(run_dir)
    nth = -(-(SPAWN + 1 - resumed_from) // EVERY)  # the first save after t_w
    killed = train(run_dir, "ckpt_path=last", fault=f"kill-in-write@last.ckpt:{nth}")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert leftovers(run_dir / "checkpoints")  # the half-written temporary file
    complete, before = steps_saved(run_dir), steps_saved(run_dir, "previous.ckpt")
    assert (complete, before) == (resumed_from + (nth - 1) * EVERY, resumed_from + (nth - 2) * EVERY)
    last = run_dir / "checkpoints" / "last.ckpt"
    os.truncate(last, last.stat().st_size // 3)
    with pytest.warns(UserWarning, match=rf"last.ckpt is truncated .* resuming from .*previous.ckpt.*MD step {before}"):
        run(run_dir, "ckpt_path=last")
    assert (run_dir / "checkpoints" / "last.ckpt.damaged").exists() and not leftovers(run_dir)
    assert_same_run(reference, run_dir)


def test_sigterm_twice_then_a_second_writer_into_the_running_run(reference, tmp_path, monkeypatch):
    """In this process, whose SIGTERM handler the run holds while it trains: the second signal comes
    while the checkpoint the first asked for is written, the second writer while the resumed run
    waits at a step."""
    run_dir = tmp_path / "run"
    when = RANDOM.randint(SPAWN + 1, LAST - 2 * EVERY)
    monkeypatch.setattr(atomic, "_temporary", atomic._temporary)  # restored after the test: on_write replaces them
    monkeypatch.setattr(atomic.os, "fsync", atomic.os.fsync)
    sent: list[int] = []
    on_write("last.ckpt", lambda fd: bool(sent) and not os.kill(os.getpid(), signal.SIGTERM))
    stopped = build_run(compose(ARGS), run_dir)
    stopped.machine.reporters.append(AtStep(when, lambda: sent.append(1) or os.kill(os.getpid(), signal.SIGTERM)))
    with pytest.raises(RunInterrupted, match=f"signal {int(signal.SIGTERM)} at MD step"):
        execute(stopped)
    saved = steps_saved(run_dir)
    assert when <= saved < LAST  # at the end of the chunk the signal stopped

    second: list[tuple[subprocess.CompletedProcess, bool]] = []

    def second_writer() -> None:
        before = unchanged(run_dir)
        result = train(run_dir, "ckpt_path=last")
        second.append((result, unchanged(run_dir) == before))

    resumed = build_run(compose(ARGS + ["ckpt_path=last"]), run_dir)
    resumed.machine.reporters.append(AtStep(saved + 1, second_writer))
    execute(resumed)
    refused, untouched = second[0]
    assert refused.returncode == 1 and untouched
    assert refused.stderr.strip().splitlines()[-1].startswith(f"error: run directory {run_dir} is in use by pid "
                                                              f"{os.getpid()} on {socket.gethostname()}")
    assert not (run_dir / ".hydra").exists() and not (run_dir / "train.log").exists()  # stopped before Hydra wrote
    assert_same_run(reference, run_dir)


class FullDisk(io.RawIOBase):
    """A file on a disk with `room` bytes left: writes past it fail with ENOSPC."""

    def __init__(self, fd: int, room: int) -> None:
        self.fd, self.room = fd, room

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self.fd

    def write(self, data) -> int:
        if self.room == 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written = os.write(self.fd, bytes(data[:self.room]))
        self.room -= written
        return written

    def close(self) -> None:
        if not self.closed:
            os.close(self.fd)
        super().close()


def fill_disk_at(patch: pytest.MonkeyPatch, run_dir: Path, name: str, nth: int) -> dict[str, bytes]:
    """The disk fills during the nth write of the file `name` (a glob): a few bytes of a binary file
    fit, none of a text one. Returns the run directory's files as they were at that write."""
    temporary, fdopen, failing, seen, taken = atomic._temporary, os.fdopen, set(), [0], {}

    def counted(path: Path):
        tmp, fd = temporary(path)
        if path.match(name):
            seen[0] += 1
            if seen[0] == nth:
                failing.add(fd)
        return tmp, fd

    def opened(fd: int, *args, **kwargs):
        if fd not in failing:
            return fdopen(fd, *args, **kwargs)
        taken.update(unchanged(run_dir))
        return io.BufferedWriter(FullDisk(fd, 0 if name.endswith((".csv", ".json")) else 1000))

    patch.setattr(atomic, "_temporary", counted)
    patch.setattr(atomic.os, "fdopen", opened)
    return taken


# One resumed run after the other, in the order a run writes them (overlaps.npz at its one overlap
# time, t_max), so that each comes after the previous failure's resume point.
DISK_FULL = [("metrics.csv", 6), ("last.ckpt", 2), ("before_t_w.ckpt", 1), ("overlaps.npz", 1), ("run.json", 1),
             ("*.png", 1), ("layers.csv", 1)]


def test_a_full_disk_at_each_kind_of_write_is_named_and_keeps_every_earlier_file(reference, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    for name, nth in DISK_FULL:
        with monkeypatch.context() as patch:
            taken = fill_disk_at(patch, run_dir, name, nth)
            with pytest.raises(OutputError) as failed:
                run(run_dir, "ckpt_path=last")
        assert failed.value.path.match(name) and "disk full (ENOSPC" in str(failed.value), str(failed.value)
        assert taken and unchanged(run_dir) == taken and not leftovers(run_dir), name
    run(run_dir, "ckpt_path=last")
    assert_same_run(reference, run_dir)


def _private_mounts() -> bool:
    return shutil.which("unshare") is not None and subprocess.run(
        ["unshare", "-rm", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$(mktemp -d)"'],
        capture_output=True).returncode == 0


@pytest.mark.skipif(not _private_mounts(), reason="no private mount namespace (unshare -rm) to mount a small tmpfs")
def test_a_real_full_disk_ends_in_a_named_error_and_the_run_resumes(reference, tmp_path):
    mount, out = tmp_path / "small_disk", tmp_path / "out"
    mount.mkdir()
    out.mkdir()
    script = (f'mount -t tmpfs -o size={DISK} tmpfs "$MNT" || exit 90; cd "$MNT"; '
              f'"$PY" "$ROOT/train.py" {" ".join(ARGS)} hydra.run.dir="$MNT/run" 2> "$OUT/stderr" > /dev/null; '
              'echo $? > "$OUT/rc"; cp -a "$MNT/run" "$OUT/run"')
    env = {**os.environ, **ENV, "MNT": str(mount), "OUT": str(out), "PY": sys.executable, "ROOT": str(ROOT)}
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    stderr = (out / "stderr").read_text()
    assert (out / "rc").read_text().strip() == "1", stderr[-2000:]
    message = stderr.strip().splitlines()[-1]
    assert message.startswith(f"error: cannot write {mount / 'run'}") and "disk full (ENOSPC" in message, message
    run_dir = out / "run"
    assert not leftovers(run_dir)
    rows = pd.read_csv(run_dir / "metrics.csv")
    pd.testing.assert_frame_equal(rows, pd.read_csv(reference / "metrics.csv").iloc[: len(rows)])
    for checkpoint in (run_dir / "checkpoints").glob("*.ckpt"):
        torch.load(checkpoint, weights_only=False)  # every checkpoint there is complete
    run(run_dir, "ckpt_path=last")
    assert_same_run(reference, run_dir)


def _damaged(folder: Path, reference: Path) -> dict[str, tuple[Path, str]]:
    """Checkpoint files that cannot be resumed, each with the fault its error must name."""
    folder.mkdir()
    empty, truncated, noise = folder / "empty.ckpt", folder / "truncated.ckpt", folder / "noise.ckpt"
    empty.touch()
    whole = (reference / "checkpoints" / "last.ckpt").read_bytes()
    truncated.write_bytes(whole[: len(whole) // 2])
    noise.write_bytes(random.Random(1).randbytes(5000))
    foreign, newer = folder / "foreign.ckpt", folder / "newer.ckpt"
    torch.save({"state_dict": {"weight": torch.zeros(2)}, "epoch": 3}, foreign)
    checkpoint = torch.load(reference / "checkpoints" / "last.ckpt", weights_only=False)
    torch.save({**checkpoint, FORMAT_KEY: 2}, newer)
    return {"empty": (empty, "empty (0 bytes)"), "truncated": (truncated, "truncated"),
            "random bytes": (noise, "neither a torch zip archive nor text"),
            "a CSV": (reference / "metrics.csv", "not a checkpoint but a text file, starting 'quantity,layer"),
            "foreign": (foreign, "not a tdlm-lightning run checkpoint (no 'tdlm' entry)"),
            "newer": (newer, "another version of tdlm-lightning (checkpoint format 2")}


def test_checkpoints_that_cannot_be_resumed_are_named_and_nothing_is_written(reference, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    before = unchanged(run_dir)
    for case, (path, fault) in _damaged(tmp_path / "files", reference).items():
        with pytest.raises(CheckpointError, match=re.escape(f"checkpoint {path}: ") + ".*" + re.escape(fault)):
            build_run(compose(ARGS + [f"ckpt_path={path}"]), run_dir)
        assert unchanged(run_dir) == before, case
    with pytest.raises(CheckpointError, match=r"other settings \(width: checkpoint 4 vs config 5\)"):
        build_run(compose(ARGS + ["machine.width=5", f"ckpt_path={reference / 'checkpoints' / 'last.ckpt'}"]), run_dir)
    assert unchanged(run_dir) == before

    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"")
    (run_dir / "checkpoints" / "previous.ckpt").write_bytes(random.Random(2).randbytes(3000))
    before = unchanged(run_dir)
    way_back = run_dir / "checkpoints" / "before_t_w.ckpt"
    with pytest.raises(CheckpointError, match=rf"last.ckpt: empty .*previous.ckpt.*neither .*ckpt_path={way_back} "
                                              rf"\(MD step {SPAWN}\)"):
        build_run(compose(ARGS + ["ckpt_path=last"]), run_dir)
    assert unchanged(run_dir) == before
    run(run_dir, f"ckpt_path={way_back}")
    assert_same_run(reference, run_dir)

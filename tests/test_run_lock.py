"""The run directory's lock: a second process stops naming the holder, a dead holder blocks
nothing, one process may hold it twice, and a file system without locks only warns."""

from __future__ import annotations

import errno
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from tdlm_lightning.io import run_lock
from tdlm_lightning.io.run_lock import RunDirBusy, RunDirLock

HOLD = textwrap.dedent("""
    import sys, time
    from tdlm_lightning.io.run_lock import RunDirLock
    RunDirLock.acquire(sys.argv[1])
    print("held", flush=True)
    time.sleep(120)
""")


def hold_in_another_process(run_dir) -> subprocess.Popen:
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_a_second_process_is_refused_with_the_holders_pid_and_host_and_a_dead_one_blocks_nothing(tmp_path):
    holder = hold_in_another_process(tmp_path)
    try:
        with pytest.raises(RunDirBusy, match=f"run directory {tmp_path} is in use by pid {holder.pid} on "
                                             f"{socket.gethostname()} since "):
            RunDirLock.acquire(tmp_path)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert f"pid {holder.pid}" in (tmp_path / "run.lock").read_text()  # the dead holder's file stays
    lock = RunDirLock.acquire(tmp_path)
    assert (tmp_path / "run.lock").read_text().startswith(f"pid {os.getpid()} on ")
    lock.release()


def test_one_process_holds_it_twice_and_the_last_release_unlocks(tmp_path):
    first = RunDirLock.acquire(tmp_path)
    second = RunDirLock.acquire(tmp_path / ".")  # the same directory, another spelling
    first.release()
    first.release()  # a hold is given up once
    probe = subprocess.run([sys.executable, "-c", HOLD.replace("time.sleep(120)", ""), str(tmp_path)],
                           capture_output=True, text=True)
    assert probe.returncode != 0 and "RunDirBusy" in probe.stderr
    second.release()
    probe = subprocess.run([sys.executable, "-c", HOLD.replace("time.sleep(120)", ""), str(tmp_path)],
                           capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr


def test_a_file_system_without_locks_warns_and_goes_on(tmp_path, monkeypatch):
    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(run_lock.fcntl, "flock", no_locks)
    with pytest.warns(UserWarning, match="ENOLCK.*would not be stopped"):
        lock = RunDirLock.acquire(tmp_path)
    lock.release()

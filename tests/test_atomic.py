"""Atomic writes: a write that fails at any point leaves the previous complete file and no
temporary file behind. Failures are injected with monkeypatch."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest

from tdlm_lightning.io import atomic
from tdlm_lightning.io.atomic import atomic_write, atomic_write_csv, atomic_write_text


class Injected(Exception):
    """The failure the tests inject."""


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_a_write_that_fails_halfway_keeps_the_old_content(tmp_path):
    path = tmp_path / "run.json"
    atomic_write_text(path, "old complete content")

    def half_then_fail(f):
        f.write(b"new con")
        raise Injected

    with pytest.raises(Injected):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "old complete content"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_a_failed_fsync_or_rename_keeps_the_old_content(tmp_path, monkeypatch, failing):
    path = tmp_path / "metrics.csv"
    old = pd.DataFrame({"step": [0, 1], "mean": [1.0, 0.5]})
    atomic_write_csv(path, old)

    def fail(*args, **kwargs):
        raise OSError(f"injected {failing} failure")

    with monkeypatch.context() as patch:
        patch.setattr(atomic.os, failing, fail)
        with pytest.raises(OSError, match=f"injected {failing} failure"):
            atomic_write_csv(path, pd.DataFrame({"step": [0, 1, 2], "mean": [1.0, 0.5, 0.2]}))
    pd.testing.assert_frame_equal(pd.read_csv(path), old)
    assert leftovers(tmp_path) == []


def test_an_interrupt_during_the_rename_keeps_the_old_content(tmp_path, monkeypatch):
    """Ctrl-C (a BaseException, not an Exception) with the new content cut halfway."""
    path = tmp_path / "overlaps.npz"
    atomic_write(path, lambda f: f.write(b"complete"))

    def interrupted(src, dst):
        os.truncate(src, os.path.getsize(src) // 2)
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(atomic.os, "replace", interrupted)
        with pytest.raises(KeyboardInterrupt):
            atomic_write(path, lambda f: f.write(b"a longer new version"))
    assert path.read_bytes() == b"complete"
    assert leftovers(tmp_path) == []
    atomic_write(path, lambda f: f.write(b"next"))  # and the next write goes through
    assert path.read_bytes() == b"next"


def test_the_folder_is_made_and_a_new_file_appears_whole(tmp_path):
    path = tmp_path / "checkpoints" / "last.ckpt"
    atomic_write(path, lambda f: f.write(b"x" * 1000))
    assert path.read_bytes() == b"x" * 1000
    assert leftovers(path.parent) == []

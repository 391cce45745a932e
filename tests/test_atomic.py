"""Atomic writes: a write that fails at any point leaves the previous complete file and no
temporary file behind, and names the file and the errno; outputs get the mode open() would give
them; the replaced version can be kept. Failures are injected with monkeypatch."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import pandas as pd
import pytest

from tdlm_lightning.io import atomic
from tdlm_lightning.io.atomic import OutputError, atomic_write, atomic_write_csv, atomic_write_text, remove_leftovers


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


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_a_new_output_gets_the_mode_open_would_give_it(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "run.json", "{}")
        with open(tmp_path / "plain.txt", "w") as f:  # what open() gives
            f.write("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "run.json").stat().st_mode) == mode == stat.S_IMODE(
        (tmp_path / "plain.txt").stat().st_mode)


def test_a_replaced_output_keeps_its_mode(tmp_path):
    path = tmp_path / "metrics.csv"
    atomic_write_text(path, "a\n")
    path.chmod(0o640)
    atomic_write_text(path, "b\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o640 and path.read_text() == "b\n"


@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "disk full (ENOSPC"),
                                         (errno.EDQUOT, "disk quota exceeded (EDQUOT"),
                                         (errno.EROFS, "read-only file system (EROFS")])
def test_a_failed_write_names_the_file_and_the_errno(tmp_path, monkeypatch, code, words):
    """Also where the writer reports the failed write in its own words, as torch.save does
    ("unexpected pos ..."): the OSError under it is the one named."""
    path = tmp_path / "checkpoints" / "last.ckpt"
    atomic_write(path, lambda f: f.write(b"previous"))

    def full_disk(f, data):
        raise OSError(code, os.strerror(code))

    def torch_like(f):
        try:
            f.write(b"new")
        except OSError:
            raise RuntimeError("[enforce fail at inline_container.cc] unexpected pos 704 vs 598") from None

    monkeypatch.setattr(atomic._Recording, "write", lambda self, data: atomic._Recording.record(self, full_disk, data))
    with pytest.raises(OutputError) as raised:
        atomic_write(path, torch_like)
    assert str(raised.value) == (f"cannot write {path}: {words}: {os.strerror(code)}); the files written before "
                                 "are intact")
    assert raised.value.errno == code and path.read_bytes() == b"previous" and leftovers(path.parent) == []


def test_keep_holds_the_replaced_version_with_or_without_hard_links(tmp_path, monkeypatch):
    path, kept = tmp_path / "last.ckpt", tmp_path / "previous.ckpt"
    atomic_write(path, lambda f: f.write(b"one"), keep=kept)
    assert not kept.exists()
    atomic_write(path, lambda f: f.write(b"two"), keep=kept)
    assert (path.read_bytes(), kept.read_bytes()) == (b"two", b"one")

    def no_links(*args):
        raise OSError(errno.EPERM, "no hard links on this file system")

    monkeypatch.setattr(atomic.os, "link", no_links)
    atomic_write(path, lambda f: f.write(b"three"), keep=kept)
    assert (path.read_bytes(), kept.read_bytes()) == (b"three", b"two") and leftovers(tmp_path) == []


def test_leftovers_of_a_killed_writer_are_removed_and_nothing_else(tmp_path):
    for name in (".last.ckpt.0a1b2c3d.tmp", ".metrics.csv.k_7xq9zz.tmp", "notes.tmp", ".hidden", "run.json"):
        (tmp_path / name).write_text("x")
    removed = sorted(p.name for p in remove_leftovers(tmp_path))
    assert removed == [".last.ckpt.0a1b2c3d.tmp", ".metrics.csv.k_7xq9zz.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "notes.tmp", "run.json"]

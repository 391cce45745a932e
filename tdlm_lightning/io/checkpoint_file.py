"""Reading a run's checkpoint: what is wrong with a file that is not one, and the way back to a good one.

`read_checkpoint` names the file and its fault in one `CheckpointError`: empty, truncated (a zip
archive cut short, as by a full disk or an interrupted copy), not a checkpoint at all (a CSV
given as `ckpt_path`), damaged inside, not a run checkpoint of this project, or of a newer
format. `resume_point` is `ckpt_path=last`: `last.ckpt`, or where that one is damaged or missing,
`previous.ckpt` (the checkpoint before it, which continues the same trajectory from an earlier
step) with a warning; the damaged file is kept as `last.ckpt.damaged`. Where neither can be read
the error names the ways back that remain (`before_t_w.ckpt`, or a fresh start).
"""

from __future__ import annotations

import os
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from tdlm_lightning.io.run_dir import BEFORE_SPAWN_CHECKPOINT, LAST_CHECKPOINT, PREVIOUS_CHECKPOINT, RunDir

__all__ = ["FORMAT", "FORMAT_KEY", "CheckpointError", "read_checkpoint", "resume_point"]

FORMAT = 1
"""The layout of the checkpoints this version writes and reads (checkpoints without the key are 1)."""
FORMAT_KEY = "tdlm_checkpoint_format"
RUN_KEYS = ("tdlm", "state_dict", "optimizer_states", "hyper_parameters")
DAMAGED_SUFFIX = ".damaged"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: the file, what is wrong with it, and what can be done."""

    def __init__(self, path: Path, problem: str, advice: str = "", damaged: bool = True) -> None:
        super().__init__(f"checkpoint {path}: {problem}" + (f"; {advice}" if advice else ""))
        self.path, self.problem, self.damaged = path, problem, damaged


def _not_a_zip(path: Path) -> str:
    """What a file that is not a zip archive is."""
    with open(path, "rb") as f:
        head = f.read(256)
    if not head:
        return "empty (0 bytes): not a checkpoint"
    if head.startswith(b"PK\x03\x04"):
        return (f"truncated ({path.stat().st_size} bytes, a zip archive whose end is missing, as a full disk or an "
                "interrupted copy leaves it)")
    try:
        text = head.decode()
    except UnicodeDecodeError:
        return "not a checkpoint (neither a torch zip archive nor text)"
    return f"not a checkpoint but a text file, starting {text.splitlines()[0][:60]!r}" if text.strip() else \
        "not a checkpoint (blank text)"


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint at ``path`` (its tensors mapped from the file, not read); CheckpointError naming
    the fault where it is not a readable run checkpoint of this format."""
    path = Path(path)
    if not zipfile.is_zipfile(path):
        raise CheckpointError(path, _not_a_zip(path))
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as error:  # torch's reader reports damage in many types; its first line says which
        detail = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(path, f"damaged: torch cannot read it ({detail[:160]})") from None
    missing = [k for k in RUN_KEYS if not isinstance(checkpoint, dict) or k not in checkpoint]
    if missing:
        raise CheckpointError(path, f"not a tdlm-lightning run checkpoint (no {missing[0]!r} entry)")
    made = checkpoint.get(FORMAT_KEY, 1)
    if not isinstance(made, int) or made > FORMAT:
        raise CheckpointError(path, f"made by another version of tdlm-lightning (checkpoint format {made!r}, this "
                                    f"version reads up to {FORMAT})", "resume it with the version that made it",
                              damaged=False)
    return checkpoint


def md_step(checkpoint: dict[str, Any]) -> int:
    """The MD step a run checkpoint was saved at."""
    return int(checkpoint["tdlm"]["md_step"])


def ways_back(folder: Path, besides: Path | None = None) -> str:
    """Advice naming the readable checkpoints left in ``folder`` (other than ``besides``), or a fresh start."""
    options = []
    for name in (PREVIOUS_CHECKPOINT, BEFORE_SPAWN_CHECKPOINT, LAST_CHECKPOINT):
        path = folder / name
        if path == besides or not path.is_file():
            continue
        try:
            step = md_step(read_checkpoint(path))
        except CheckpointError:
            continue
        options.append(f"ckpt_path={path} (MD step {step})")
    fresh = "start again without ckpt_path in a new hydra.run.dir"
    return f"resume from {' or '.join(options)}, or {fresh}" if options else fresh


def resume_point(files: RunDir) -> tuple[Path, dict[str, Any]] | None:
    """What ``ckpt_path=last`` resumes (see the module): the file and its checkpoint, or None where the
    run has no checkpoint yet."""
    last, previous = files.last_checkpoint, files.previous_checkpoint
    if not last.exists() and not previous.exists():
        return None
    problems: list[CheckpointError] = []
    if last.exists():
        try:
            return last, read_checkpoint(last)
        except CheckpointError as error:
            if not error.damaged:
                raise
            problems.append(error)
    if previous.exists():
        try:
            checkpoint = read_checkpoint(previous)
        except CheckpointError as error:
            problems.append(error)
        else:
            why = f"is {problems[0].problem}" if problems else "is missing"
            if problems:
                os.replace(last, last.with_name(last.name + DAMAGED_SUFFIX))
            kept = f" (kept as {last.name}{DAMAGED_SUFFIX})" if problems else ""
            warnings.warn(f"{last} {why}{kept}: resuming from {previous}, the checkpoint before it (MD step "
                          f"{md_step(checkpoint)}); the run continues the same trajectory from there", stacklevel=2)
            return previous, checkpoint
    problem = problems[0].problem if last.exists() else "missing"
    if len(problems) == 2 or not last.exists():
        problem += f"; {previous.name}, the checkpoint before it: {problems[-1].problem}"
    raise CheckpointError(last, problem, ways_back(files.checkpoints, besides=last))

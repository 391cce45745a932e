"""A run's output files checked before the analysis reads them: the first damaged one, named.

A run writes every file atomically, so a complete CSV ends with a line break and every row has
the header's number of fields, and a finished run's tidy table reaches the MD step its summary
says it finished at; a file cut short (by a copy, a sync or a disk) breaks one of these. An npz
archive must open and every array in it must read (its CRC checked); JSON and YAML must parse.
"""

from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path

import numpy as np
import yaml

from tdlm_lightning.io.run_dir import RunDir

__all__ = ["damage"]


def _csv_damage(path: Path) -> str | None:
    text = path.read_text()
    if not text.endswith("\n"):
        return "cut short (its last line has no line break)"
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        return "empty"
    for number, row in enumerate(rows[1:], start=2):
        if len(row) != len(rows[0]):
            return f"line {number} has {len(row)} of the header's {len(rows[0])} fields (cut or damaged)"
    return None


def _npz_damage(path: Path) -> str | None:
    try:
        with np.load(path) as archive:
            for name in archive.files:
                archive[name]
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as error:
        return f"not a complete npz archive ({type(error).__name__}: {error})"
    return None


def _text_damage(path: Path, parse) -> str | None:
    try:
        parse(path.read_text())
    except (ValueError, yaml.YAMLError, UnicodeDecodeError) as error:
        return f"does not parse ({type(error).__name__}: {str(error).splitlines()[0]})"
    return None


def _finished_at(files: RunDir) -> int | None:
    info = json.loads(files.run_info.read_text()) if files.run_info.is_file() else {}
    steps = (info.get("summary") or {}).get("md_steps")
    return int(steps) if steps is not None else None


def damage(run_dir: str | Path) -> str | None:
    """'<file>: what is wrong' for the first damaged output of the run in ``run_dir``, or None."""
    files = RunDir(run_dir)
    checks = [(files.run_info, lambda p: _text_damage(p, json.loads)),
              (files.hydra_overrides, lambda p: _text_damage(p, yaml.safe_load)),
              (files.hydra_config, lambda p: _text_damage(p, yaml.safe_load)),
              (files.metrics, _csv_damage), (files.layers, _csv_damage), (files.relaxation, _csv_damage),
              (files.overlaps, _npz_damage)]
    for path, check in checks:
        if path.is_file() and (problem := check(path)) is not None:
            return f"{path.relative_to(files.root)}: {problem}"
    finished = _finished_at(files)
    if finished is not None and files.metrics.is_file():
        steps = [int(row["step"]) for row in csv.DictReader(files.metrics.read_text().splitlines())]
        if steps and max(steps) != finished:
            return f"{files.metrics.name}: ends at MD step {max(steps)}, the run finished at {finished} (cut short)"
    return None

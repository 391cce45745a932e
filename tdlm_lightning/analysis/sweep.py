"""Load a sweep folder: one row per run (its overrides, key config values, status) and its tables.

A run is any folder below the sweep folder holding `run.json` (written by `build_run` before the
first MD step, with a "summary" once the run is finished) or Hydra's `.hydra/overrides.yaml`
(written for every job, even one whose config was rejected). Status:
    finished     run.json has a summary
    unfinished   run.json without summary: still running, killed or crashed during training
    not_started  no run.json: the job failed before training (e.g. an invalid config value)
                 or has not started yet
    damaged      one of its files is damaged or cut short (`analysis.inputs`); `damage` names it
Nothing is recomputed here: the values come from run.json and the run's CSV files.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from tdlm_lightning.analysis.inputs import damage
from tdlm_lightning.io.run_dir import HYDRA_OVERRIDES, RUN_INFO, RunDir

FINISHED, UNFINISHED, NOT_STARTED, DAMAGED = "finished", "unfinished", "not_started", "damaged"

# Summary entries copied into the run table (absent ones become NaN).
SUMMARY_KEYS = ("energy_ratio_final", "test_accuracy_sign_final", "test_accuracy_sign_final_sem",
                "test_accuracy_tanh_final", "test_accuracy_tanh_final_sem", "xi_s", "xi_l",
                "steps_per_second", "wall_seconds")


def find_runs(sweep_dir: str | os.PathLike) -> list[Path]:
    """Every run folder below sweep_dir (itself included), in natural order (job 2 before job 10)."""
    root = Path(sweep_dir)
    if not root.is_dir():
        raise ValueError(f"sweep_dir {str(root)!r} is not a folder")
    found = []
    for folder, subdirs, files in os.walk(root):
        subdirs[:] = sorted(d for d in subdirs if not d.startswith("."))
        here = Path(folder)
        if RUN_INFO in files or RunDir(here).hydra_overrides.is_file():
            found.append(here)
    return sorted(found, key=lambda p: [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(p))])


def _get(config: dict[str, Any], dotted: str) -> Any:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _read_run(path: Path, root: Path) -> dict[str, Any]:
    files = RunDir(path)
    overrides = yaml.safe_load(files.hydra_overrides.read_text()) if files.hydra_overrides.is_file() else []
    info = json.loads(files.run_info.read_text()) if files.run_info.is_file() else None
    if info is not None:
        config, summary = info["config"], info.get("summary")
        status = FINISHED if summary is not None else UNFINISHED
    else:  # the composed (unresolved) config of a job that never wrote run.json
        config = yaml.safe_load(files.hydra_config.read_text()) if files.hydra_config.is_file() else {}
        summary, status = None, NOT_STARTED
    m, n = _get(config, "data.n_train"), _get(config, "machine.width")
    if info is not None:  # N or M as resolved from alpha / ln_alpha by the run itself
        ln_alpha = math.log(m / n)
    elif _get(config, "ln_alpha") is not None:
        ln_alpha = float(_get(config, "ln_alpha"))
    elif _get(config, "alpha") is not None:
        ln_alpha = math.log(float(_get(config, "alpha"))) if float(_get(config, "alpha")) > 0 else math.nan
    else:
        ln_alpha = math.log(m / n) if isinstance(m, int) and isinstance(n, int) and m > 0 and n > 0 else math.nan
    spawned = (_get(config, "replicas.n_replicas") or 1) > 1
    row = {
        "run": str(path.relative_to(root)) if path != root else ".",
        "status": status,
        "overrides": ",".join(overrides),
        "ln_alpha": ln_alpha,
        "alpha": math.exp(ln_alpha) if math.isfinite(ln_alpha) else math.nan,
        "M": m,
        "N": n,
        "L": _get(config, "machine.depth"),
        "T": _get(config, "dynamics.temperature"),
        "schedule": _get(config, "dynamics.schedule.kind") or "quench",  # the temperature protocol
        "t_w": _get(config, "replicas.t_w") if spawned else None,
        "t_max": _get(config, "t_max"),
        "n_samples": _get(config, "replicas.n_samples"),
        "n_replicas": _get(config, "replicas.n_replicas"),
        "seed": _get(config, "seed"),
        "data": _get(config, "data.kind") or "mnist",  # runs from before the data scenarios are MNIST runs
    }
    row.update({key: (summary or {}).get(key, math.nan) for key in SUMMARY_KEYS})
    return row


def load_sweep(sweep_dir: str | os.PathLike) -> pd.DataFrame:
    """One row per run below sweep_dir: run (path relative to sweep_dir), status, overrides, the key
    config values (ln_alpha = ln(M/N) as run, alpha, M, N, L, T, schedule (the temperature
    protocol's kind), t_w of the replica spawn or None, t_max, n_samples, n_replicas, seed, the data
    kind) and the summary values of `SUMMARY_KEYS` (NaN if absent).

    Raises ValueError when no run is found.
    """
    root = Path(sweep_dir)
    runs = find_runs(root)
    if not runs:
        raise ValueError(f"sweep_dir {str(root)!r} holds no run (no {RUN_INFO} or {HYDRA_OVERRIDES} below it)")
    rows = []
    for p in runs:
        problem = damage(p)  # a damaged file is named; the run's status says so and the others go on
        rows.append(_read_run(p, root) if problem is None else
                    {"run": str(p.relative_to(root)) if p != root else ".", "status": DAMAGED, "damage": problem})
    return pd.DataFrame(rows)


def gather(sweep_dir: str | os.PathLike, runs: pd.DataFrame, filename: str) -> pd.DataFrame:
    """The CSV `filename` (metrics.csv, layers.csv, relaxation.csv) of every finished run, stacked,
    with the run's key columns (run, data, ln_alpha, M, N, L, T, t_w as spawn_t_w) in front.

    Runs without the file (e.g. no replicas, hence no layers.csv) are left out; an empty frame
    is returned when none has it.
    """
    keys = ["run", "data", "ln_alpha", "M", "N", "L", "T", "t_w"]
    frames = []
    for row in runs[runs.status == FINISHED].itertuples(index=False):
        path = Path(sweep_dir) / row.run / filename
        if path.is_file():
            table = pd.read_csv(path)
            for k in reversed(keys):
                table.insert(0, "spawn_t_w" if k == "t_w" else k, getattr(row, k))
            frames.append(table)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def load_overlaps(run_dir: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The arrays of a run's overlaps.npz (layout: tdlm_lightning.simulation.reporters.correlations), or None."""
    path = RunDir(run_dir).overlaps
    if not path.is_file():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}

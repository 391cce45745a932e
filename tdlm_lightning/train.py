"""The Hydra app that trains a thermal deep learning machine: `tdlm-train [-m] key=value ...` from
any directory, or `python train.py ...` in a checkout (see README); the configs ship in `conf/`.

A single run that cannot start or go on says why in one line and exits non-zero: a bad config
key, a checkpoint that cannot be resumed, a run directory another process is writing, an output
that cannot be written (the disk full, say); SIGTERM/SIGUSR1 save a checkpoint and exit with the
command that resumes. In a sweep (`-m`) the error goes to Hydra, and the other jobs go on.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from tdlm_lightning.config.schema import ConfigError
from tdlm_lightning.config.validate import check_override_keys
from tdlm_lightning.console import quiet_third_party
from tdlm_lightning.io.atomic import OutputError
from tdlm_lightning.io.checkpoint_file import CheckpointError
from tdlm_lightning.io.run_lock import RunDirBusy
from tdlm_lightning.lightning.callbacks.checkpointing import RunInterrupted
from tdlm_lightning.run import build_run, execute

CONF_DIR = Path(__file__).resolve().parent / "conf"
"""The Hydra config directory, inside the package (package data)."""
NAMED = (ConfigError, CheckpointError, RunDirBusy, OutputError, RunInterrupted)


def one_line(error: BaseException, run_dir: str) -> str:
    """The message a single run exits with."""
    if isinstance(error, RunInterrupted):
        return f"interrupted: {error}"
    if isinstance(error, OutputError):
        return f"error: {error}; once it can be written, resume with ckpt_path=last hydra.run.dir={run_dir}"
    return f"error: {error}"


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    quiet_third_party()
    hydra_cfg = HydraConfig.get()
    run_dir = hydra_cfg.runtime.output_dir
    try:
        return execute(build_run(cfg, run_dir))
    except NAMED as error:
        if hydra_cfg.mode == RunMode.RUN:  # one run: the message alone; in a sweep the other jobs go on
            sys.exit(one_line(error, run_dir))
        raise


def cli() -> None:
    """The `tdlm-train` command: unknown keys named before Hydra composes, then the app."""
    try:
        check_override_keys(sys.argv[1:], {p.name for p in CONF_DIR.iterdir() if p.is_dir()} | {"experiment"})
    except ConfigError as error:
        sys.exit(f"error: {error}")
    main()

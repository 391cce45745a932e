"""A training run, as `python train.py` makes it, that SIGKILLs its own process at MD step N.

    python tests/killed_run.py RUN_DIR N [KEY=VALUE ...]

A test-only callback asks the machine to end an integration chunk at step N (`next_md_step`),
lets every other callback finish that step, and then kills the process: no cleanup, no flush,
as a pre-empted or OOM-killed job. The kill-and-resume tests run it in a subprocess.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any

import lightning as L
from hydra import compose, initialize_config_dir

from tdlm_lightning.run import build_run, execute

CONF = Path(__file__).resolve().parents[1] / "conf"


class KillAtStep(L.Callback):
    """Ends the chunk at MD step `step` and SIGKILLs this process once the machine is there."""

    def __init__(self, step: int) -> None:
        self.step = step

    def next_md_step(self, step: int) -> int | None:
        return self.step if step < self.step else None

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        if pl_module.md_step >= self.step:
            os.kill(os.getpid(), signal.SIGKILL)


def main(run_dir: str, step: str, *overrides: str) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    run = build_run(cfg, run_dir)
    run.trainer.callbacks.append(KillAtStep(int(step)))  # last: the other callbacks see step N first
    execute(run)
    sys.exit(f"error: the run ended without reaching MD step {step}")


if __name__ == "__main__":
    main(*sys.argv[1:])

"""Train a thermal deep learning machine: `python train.py [-m] key=value ...` (see README)."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from tdlm_lightning.config import ConfigError, check_override_keys
from tdlm_lightning.run import build_run, execute

CONF = Path(__file__).resolve().parent / "conf"


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    hydra_cfg = HydraConfig.get()
    try:
        run = build_run(cfg, hydra_cfg.runtime.output_dir)
    except ConfigError as error:
        if hydra_cfg.mode == RunMode.RUN:  # one run: the message alone; in a sweep the other jobs go on
            sys.exit(f"error: {error}")
        raise
    return execute(run)


if __name__ == "__main__":
    try:
        check_override_keys(sys.argv[1:], {p.name for p in CONF.iterdir() if p.is_dir()} | {"experiment"})
    except ConfigError as error:
        sys.exit(f"error: {error}")
    main()

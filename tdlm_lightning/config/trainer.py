"""`trainer.*` keys beyond the schema's: any `lightning.Trainer` argument the run does not set itself.

The schema holds the four trainer keys a run reads (`trainer.accelerator`, `devices`,
`enable_progress_bar`, `cuda_graph_steps`); any other argument of `lightning.Trainer`
(`+trainer.log_every_n_steps=10`, `+trainer.precision=64`) goes to the Trainer as it is, and
Lightning checks its value. The arguments the run sets itself are refused, each with its reason.
"""

from __future__ import annotations

import functools
import inspect

from tdlm_lightning.config.schema import SCHEMA, ConfigError, unknown_key_error

SET_BY_THE_RUN = {
    "callbacks": "the run's observers, recorder, guard and checkpoint, in their fixed order",
    "logger": "set by logger.tensorboard",
    "strategy": "set by trainer.devices (the replica shards for more than one)",
    "use_distributed_sampler": "the data is one full batch, never sampled",
    "max_epochs": "a run is one endless epoch of MD chunks that ends at t_max",
    "max_steps": "a run ends at t_max (MD time), not after a number of Lightning steps",
    "max_time": "a run ends at t_max (MD time); stop it with a signal and resume it instead",
    "min_epochs": "a run ends at t_max (MD time)",
    "min_steps": "a run ends at t_max (MD time)",
    "limit_train_batches": "a run ends at t_max (MD time)",
    "limit_val_batches": "a run has no validation loop",
    "num_sanity_val_steps": "a run has no validation loop",
    "enable_checkpointing": "checkpoints are the run's own exact ones (checkpoint.*)",
    "enable_model_summary": "off: the console holds the run's own progress and summary",
    "deterministic": "always on: a seed fixes a run bit for bit",
    "default_root_dir": "the run directory is hydra.run.dir",
}
"""The `lightning.Trainer` arguments a run sets itself, with why a config may not set them."""


@functools.cache
def trainer_arguments() -> frozenset[str]:
    """The arguments `lightning.Trainer` takes (imported here, not at import of the config)."""
    import lightning

    return frozenset(inspect.signature(lightning.Trainer).parameters)


def check_trainer_option(key: str) -> str:
    """The `lightning.Trainer` argument of a `trainer.*` key outside the schema; ConfigError naming
    the key where the Trainer has no such argument or the run sets it itself."""
    name = key.removeprefix("trainer.")
    if name in SET_BY_THE_RUN:
        raise ConfigError(key, f"set by the run itself: {SET_BY_THE_RUN[name]}")
    if "." in name or name not in trainer_arguments():
        known = [k for k in SCHEMA if k.startswith("trainer.")] + [f"trainer.{n}" for n in trainer_arguments()]
        raise unknown_key_error(key, known, "unknown key: not in the schema nor an argument of lightning.Trainer")
    return name

"""A run's key config and summary in TensorBoard's HParams tab, so a sweep compares there as is.

At the end of a run every TensorBoard logger gets one `log_hyperparams(params, metrics)` (the
Trainer's own call at the start writes none: the loggers are made with `default_hp_metric=False`): the
flattened key config (alpha, L, T, N, M, ...) and the summary metrics A*, E*/E0, xi_s, ... under
`METRICS`' names, which are also logged as scalars, so the tab shows their values. A metric the
run did not measure (xi_s without replicas) is NaN, so every run of a sweep has the same columns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from lightning.pytorch.loggers import Logger, TensorBoardLogger

__all__ = ["METRICS", "log_run_hparams", "run_hparams"]

METRICS = {  # run summary entry -> HParams metric (and scalar tag)
    "energy_ratio_final": "hparams/E_star_over_E0",
    "test_accuracy_sign_final": "hparams/A_star_sign",
    "test_accuracy_tanh_final": "hparams/A_star_tanh",
    "train_accuracy_sign_final": "hparams/A_star_train_sign",
    "xi_s": "hparams/xi_s",
    "xi_l": "hparams/xi_l",
}

_CONFIG_KEYS = {  # HParams name -> dotted config key
    "L": "machine.depth", "N": "machine.width", "M": "data.n_train", "N_0": "machine.n_input",
    "N_L": "machine.n_output", "T": "dynamics.temperature", "friction": "dynamics.friction", "dt": "dynamics.dt",
    "scheme": "dynamics.scheme", "seed": "seed", "data": "data.kind", "inputs": "data.inputs",
    "n_samples": "replicas.n_samples", "n_replicas": "replicas.n_replicas", "t_max": "t_max",
}


def _select(config: Mapping[str, Any], dotted: str) -> Any:
    node: Any = config
    for part in dotted.split("."):
        node = node[part]
    return node


def run_hparams(config: Mapping[str, Any]) -> dict[str, float | int | str]:
    """The key config of a resolved run config (a plain dict): alpha = M/N, ln alpha, the sizes, the
    dynamics, the seed, the data scenario and the replica layout (t_w NaN without a spawn)."""
    params = {name: _select(config, key) for name, key in _CONFIG_KEYS.items()}
    alpha = params["M"] / params["N"]
    spawned = params["n_replicas"] > 1
    return {"alpha": alpha, "ln_alpha": math.log(alpha), **params,
            "t_w": float(_select(config, "replicas.t_w")) if spawned else math.nan}


def log_run_hparams(loggers: list[Logger], config: Mapping[str, Any], summary: Mapping[str, Any],
                    step: int) -> None:
    """Write the HParams session of a finished run to every TensorBoard logger, metrics at `step`."""
    metrics = {tag: float(summary.get(key, math.nan)) for key, tag in METRICS.items()}
    for logger in loggers:
        if isinstance(logger, TensorBoardLogger):
            logger.log_hyperparams(run_hparams(config), metrics=metrics, step=step)
            logger.finalize("success")  # the Trainer closed its writer: close the one just opened

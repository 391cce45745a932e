"""The composed config checked once, before any compute, into typed settings.

`validate` checks every key against the schema (`config.schema`), derives N or M from alpha and
the boundary widths (`config.derived`), applies the rules between keys and the integrator's own
rules for the dynamics keys, converts the times to MD steps, and returns `RunSettings`.
`check_override_keys` names an unknown command-line key before Hydra composes anything.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict

from tdlm_lightning.config.derived import resolve_boundary_widths, resolve_storage_ratio
from tdlm_lightning.config.schema import SCHEMA, ConfigError, check_key, leaves, unknown_key_error
from tdlm_lightning.config.settings import RunSettings, RunSteps, from_values
from tdlm_lightning.config.trainer import check_trainer_option
from tdlm_lightning.md import hyper, schedule
from tdlm_lightning.md.clock import md_steps


def validate(cfg: DictConfig) -> RunSettings:
    """Check every key of the composed config (not hydra's own node); the keys it derives (N or M
    from alpha, N_0, N_L) are written back into `cfg`. Raises ConfigError naming the key."""
    node = {k: v for k, v in cfg.items() if k != "hydra"}
    trainer = node.get("trainer", {})
    options = {check_trainer_option(f"trainer.{k}"): v for k, v in trainer.items() if f"trainer.{k}" not in SCHEMA}
    node["trainer"] = {k: v for k, v in trainer.items() if f"trainer.{k}" in SCHEMA}
    values = {key: check_key(key, value) for key, value in leaves(node)}
    for key in SCHEMA:
        if key not in values:
            raise ConfigError(key, f"missing ({SCHEMA[key].meaning})")
    values = {key: OmegaConf.to_container(v) if OmegaConf.is_list(v) else v for key, v in values.items()}
    storage_ratio = resolve_storage_ratio(values)
    derived = {**({storage_ratio["derived_key"]: storage_ratio["rounded"]} if storage_ratio else {}),
               **resolve_boundary_widths(values)}
    with open_dict(cfg):
        for key, value in derived.items():
            OmegaConf.update(cfg, key, value)
    _check_cross_fields(values)
    steps = _resolve_steps(values, _check_dynamics(values))
    options = {k: OmegaConf.to_container(v) if OmegaConf.is_config(v) else v for k, v in options.items()}
    return from_values(RunSettings, {**values, "steps": steps, "storage_ratio": storage_ratio,
                                     "trainer.options": options})


def _steps(key: str, t: float, dt: float) -> int:
    try:
        return md_steps(t, dt, key)
    except ValueError:
        raise ConfigError(key, f"{t} is not a whole number of steps of dynamics.dt={dt}") from None


def _resolve_steps(v: dict[str, Any], protocol: schedule.Protocol) -> RunSteps:
    """The time rules (whole steps, t_w < t_max, overlap times within t*) and the conversion."""
    dt, t_max, t_w = v["dynamics.dt"], v["t_max"], v["replicas.t_w"]
    total = _steps("t_max", t_max, dt)
    spawns = v["replicas.n_replicas"] > 1
    if spawns and t_w is None:
        raise ConfigError("replicas.t_w", "must be set when replicas.n_replicas > 1")
    waiting = {}
    if t_w is not None:
        if t_w >= t_max:
            raise ConfigError("replicas.t_w", f"must be < t_max={t_max}, got {t_w}")
        waiting[float(t_w)] = _steps("replicas.t_w", t_w, dt)
    for t in v["observe.t_w_auto"]:
        if t >= t_max:
            raise ConfigError("observe.t_w_auto", f"entry {t} must be < t_max={t_max}")
        waiting[float(t)] = _steps("observe.t_w_auto", t, dt)
    spawn = waiting[float(t_w)] if spawns else None
    spawn_t_w = float(t_w) if spawns else None
    overlaps = {total} if spawns else set()
    if v["observe.overlap_times"] is not None:
        if not spawns:
            raise ConfigError("observe.overlap_times", "needs replicas.n_replicas >= 2 (overlaps are between replicas)")
        overlaps = set()
        for t in v["observe.overlap_times"]:
            if t > t_max - t_w:
                raise ConfigError("observe.overlap_times", f"entry {t} lies beyond t* = t_max - t_w = {t_max - t_w}")
            overlaps.add(spawn + _steps("observe.overlap_times", t, dt))
    if v["trainer.cuda_graph_steps"] and not protocol.constant:  # a graphed block of steps holds kT fixed
        raise ConfigError("trainer.cuda_graph_steps", "must be 0 while dynamics.schedule changes kT")
    return RunSteps(total, dict(sorted(waiting.items())), spawn_t_w, tuple(sorted(overlaps)), protocol)


def _check_dynamics(v: dict[str, Any]) -> schedule.Protocol:
    """The dynamics keys by the integrator's own rules (`md.hyper`, `md.schedule`); returns the schedule in steps."""
    group = {key: v[f"dynamics.{key}"] for key in ("dt", "temperature", "friction", "mass", "scheme")}
    prefix = "dynamics."
    try:
        hyper.parse({**group, "bounds": None})
        prefix = "dynamics.schedule."
        return schedule.Protocol.from_times(**{k: v[prefix + k] for k in schedule.TIME_FIELDS},
                                            T_end=group["temperature"], dt=group["dt"], t_max=v["t_max"])
    except ValueError as error:
        message = str(error)
        key = message.split()[0].split("*")[0].split("=")[0]  # the messages start with the key
        raise ConfigError("dynamics.temperature" if key == "T_end" else prefix + key,
                          message.removeprefix(f"{key} ")) from None


def _check_cross_fields(v: dict[str, Any]) -> None:
    high = v["guard.kinetic_temperature_max"]
    if high is not None and high <= v["guard.kinetic_temperature_min"]:
        raise ConfigError("guard.kinetic_temperature_max", f"must be > guard.kinetic_temperature_min, got {high}")
    if v["data.source"] == "torchvision" and v["data.root"] is None and v["data.inputs"] == "mnist":
        raise ConfigError("data.root", "must be set for data.source=torchvision")
    if v["trainer.cuda_graph_steps"] and v["trainer.accelerator"] == "cpu":
        raise ConfigError("trainer.cuda_graph_steps", f"must be 0 with trainer.accelerator=cpu (CUDA graphs need a "
                                                      f"GPU), got {v['trainer.cuda_graph_steps']}")
    if v["replicas.n_samples"] % v["trainer.devices"]:  # a process holds whole samples and their replicas
        raise ConfigError("trainer.devices", f"must divide replicas.n_samples={v['replicas.n_samples']}")
    if v["machine.backend"] == "native" and v["trainer.accelerator"] in ("gpu", "cuda"):
        raise ConfigError("machine.backend", "native runs the compiled CPU kernels: it needs trainer.accelerator=cpu, "
                                             f"got {v['trainer.accelerator']}")


def check_override_keys(overrides: list[str], groups: set[str]) -> None:
    """Reject `key=value` command-line overrides of unknown keys before Hydra composes anything.

    Hydra's own message for a typo says only that the key is not in the struct; this one names
    the nearest valid key (a `trainer.*` key may be any lightning.Trainer argument the run does
    not set itself, added as `+trainer.<argument>=...`). Group selections (`data=torchvision`),
    `hydra.*` and `~` forms are left to Hydra.
    """
    for item in overrides:
        if item.startswith(("-", "~", "hydra", "+hydra")) or "=" not in item:
            continue
        key = item.split("=", 1)[0].lstrip("+")
        if key in SCHEMA or key in groups or key.split("/")[0] in groups:
            continue
        if key.startswith("trainer."):
            check_trainer_option(key)
        else:
            raise unknown_key_error(key)

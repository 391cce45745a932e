"""A validated config as typed values: one frozen dataclass per config group.

`config.validate` builds them from the checked values; every schema key is exactly one field
(`from_values` fails on a key without a field or a field without a key), so the schema and
these classes cannot drift apart. The modules that build a run read these, never a DictConfig.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from tdlm_lightning.data.scenarios import DataSpec
from tdlm_lightning.md import schedule


@dataclass(frozen=True)
class RunSteps:
    """The config's MD times as whole MD steps, converted once (`config.validate`)."""

    total: int  # t_max
    waiting: dict[float, int]  # each waiting time with a snapshot (replicas.t_w, observe.t_w_auto), sorted
    spawn_t_w: float | None  # the waiting time at which replicas are spawned (None: no spawn)
    overlaps: tuple[int, ...]  # MD steps whose full overlap matrices go to overlaps.npz
    protocol: schedule.Protocol  # the heat bath's kT per MD step (dynamics.schedule)

    @property
    def spawn(self) -> int | None:
        """The MD step of the replica spawn."""
        return None if self.spawn_t_w is None else self.waiting[self.spawn_t_w]


@dataclass(frozen=True)
class MachineSpec:
    width: int
    depth: int
    n_input: int
    n_output: int
    forces: str
    dtype: str
    backend: str


@dataclass(frozen=True)
class ScheduleSpec:
    kind: str
    T_start: float | None
    t_start: float
    t_end: float | None
    jumps: int


@dataclass(frozen=True)
class DynamicsSpec:
    scheme: str
    dt: float
    temperature: float
    friction: float
    mass: float
    init_velocity: str
    schedule: ScheduleSpec


@dataclass(frozen=True)
class ReplicaSpec:
    n_samples: int
    n_replicas: int
    t_w: float | None
    velocities: str


@dataclass(frozen=True)
class ObserveSpec:
    points_per_decade: float
    t_w_auto: tuple[float, ...]
    overlap_times: tuple[float, ...] | None
    test_overlaps: bool


@dataclass(frozen=True)
class CheckpointSpec:
    every_steps: int
    on_signal: bool


@dataclass(frozen=True)
class GuardSpec:
    enabled: bool
    kinetic_temperature_max: float | None
    kinetic_temperature_min: float
    window: float


@dataclass(frozen=True)
class TrainerSpec:
    accelerator: str
    devices: int
    enable_progress_bar: bool
    cuda_graph_steps: int
    options: Mapping[str, Any]  # the other lightning.Trainer arguments, passed through (`config.trainer`)


@dataclass(frozen=True)
class LoggerSpec:
    tensorboard: bool


@dataclass(frozen=True)
class RunSettings:
    """Every key of a validated config (`docs/configuration.md`), with its times as MD steps and
    how alpha / ln_alpha were resolved."""

    seed: int
    alpha: float | None
    ln_alpha: float | None
    fix: str
    t_max: float
    ckpt_path: str | None
    data: DataSpec
    machine: MachineSpec
    dynamics: DynamicsSpec
    replicas: ReplicaSpec
    observe: ObserveSpec
    checkpoint: CheckpointSpec
    guard: GuardSpec
    trainer: TrainerSpec
    logger: LoggerSpec
    steps: RunSteps
    storage_ratio: dict[str, Any]


def from_values(cls: type, values: dict[str, Any]) -> Any:
    """An instance of the dataclass `cls` from dotted keys -> values (lists as tuples); TypeError
    where a key has no field, KeyError where a field has no key."""
    left = dict(values)
    made = _take(cls, left, "")
    if left:
        raise TypeError(f"{cls.__name__} has no field for {sorted(left)}")
    return made


def _take(cls: type, values: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for field in dataclasses.fields(cls):
        key = prefix + field.name
        if key not in values and dataclasses.is_dataclass(hints[field.name]):
            kwargs[field.name] = _take(hints[field.name], values, key + ".")
        else:
            value = values.pop(key)
            kwargs[field.name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)

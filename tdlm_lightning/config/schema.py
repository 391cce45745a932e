"""Every config key, its meaning, unit and allowed values: the one schema of the config.

`SCHEMA` is the single description of the config: `check_key` enforces one entry (type, range,
choices; an unknown key gets a nearest-key suggestion), `config.validate` the whole config, and
`config.page` renders docs/configuration.md from it. Each choice list is the one its
implementation holds, imported here.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig

from tdlm_lightning.data.mnist import SOURCES
from tdlm_lightning.data.scenarios import DATA_KINDS, INPUTS
from tdlm_lightning.kernels.backend import BACKENDS
from tdlm_lightning.md import hyper, schedule
from tdlm_lightning.md.langevin import INIT_VELOCITIES
from tdlm_lightning.physics.state import DTYPES
from tdlm_lightning.simulation.simulation import VELOCITIES


class ConfigError(ValueError):
    """A config value is invalid; the message starts with the offending key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"config key '{key}': {message}")
        self.key = key


@dataclass(frozen=True)
class Key:
    """One config key: its type(s), an optional check, unit and meaning."""

    kind: str  # int | float | bool | str | choice | list | null-or-<kind>
    meaning: str
    unit: str = ""
    allowed: str = ""
    check: Callable[[Any], bool] | None = None
    choices: tuple[str, ...] = ()

    @property
    def nullable(self) -> bool:
        return self.kind.startswith("null-or-")

    @property
    def base(self) -> str:
        return self.kind.removeprefix("null-or-")


def _positive(x: Any) -> bool:
    return x > 0


def _non_negative(x: Any) -> bool:
    return x >= 0


def _at_least(n: float) -> Callable[[Any], bool]:
    return lambda x: x >= n


SCHEMA: dict[str, Key] = {
    "seed": Key("int", "seeds data split, initial state, velocities and noise", allowed=">= 0", check=_non_negative),
    "alpha": Key("null-or-float", "storage ratio alpha = M/N; derives N (fix=M) or M (fix=N)", allowed="> 0",
                 check=_positive),
    "ln_alpha": Key("null-or-float", "ln(M/N) as in Table S1 (alternative to alpha)", allowed="any real"),
    "fix": Key("choice", "which of M and N alpha / ln_alpha keeps fixed", choices=("M", "N")),
    "t_max": Key("float", "total MD time of the run (t_w + t*)", unit="MD time", allowed="> 0, whole steps",
                 check=_positive),
    "ckpt_path": Key("null-or-str", "checkpoint to resume from; 'last' = <run dir>/checkpoints/last.ckpt"),
    "data.kind": Key("choice", "what fixes the boundaries S_0, S_L: MNIST digits, iid +/-1 patterns, or a teacher "
                     "network's labels (docs/data_scenarios.md)", choices=DATA_KINDS),
    "data.inputs": Key("choice", "the inputs S_0: MNIST images (data.source) or iid +/-1; only data.kind=teacher "
                       "may choose, the others draw their own", choices=INPUTS),
    "data.source": Key("choice", "where the MNIST images come from", choices=SOURCES),
    "data.root": Key("null-or-str", "torchvision MNIST root folder (holds MNIST/raw)"),
    "data.download": Key("bool", "let torchvision download MNIST into root (never in tests)"),
    "data.n_train": Key("int", "M, training images (boundary S_0, labels S_L)", allowed=">= 1", check=_at_least(1)),
    "data.n_test": Key("int", "M_test, test images for A(t)", allowed=">= 1", check=_at_least(1)),
    "data.digits": Key("list", "the two digits to classify (first -> label (+1,-1))", allowed="2 distinct ints 0..9",
                       check=lambda d: len(d) == 2 and len(set(d)) == 2 and all(
                           isinstance(x, int) and 0 <= x <= 9 for x in d)),
    "machine.width": Key("int", "N, neurons per hidden layer", allowed=">= 1", check=_at_least(1)),
    "machine.depth": Key("int", "L, number of layers of weights (L-1 hidden layers)", allowed=">= 2",
                         check=_at_least(2)),
    "machine.n_input": Key("null-or-int", "N0, input neurons; null: 784 (28 x 28 pixels) for MNIST inputs, N for "
                           "random ones", allowed=">= 1; 784 with MNIST inputs", check=_at_least(1)),
    "machine.n_output": Key("null-or-int", "N_L, output neurons; null: 2 for the MNIST digits, N for random or "
                            "teacher labels", allowed=">= 1; 2 with data.kind=mnist", check=_at_least(1)),
    "machine.forces": Key("choice", "force computation", choices=("analytic", "autograd")),
    "machine.dtype": Key("choice", "floating point type of the state", choices=tuple(DTYPES)),
    "machine.backend": Key("choice", "which implementation runs the forces and the Langevin update; auto picks "
                           "native on a CPU where the kernels build, triton on a GPU where triton imports, else torch",
                           choices=BACKENDS),
    "dynamics.scheme": Key("choice", "Langevin integrator (baoa samples kT; paper = literal Appendix C)",
                           choices=hyper.SCHEMES),
    # The dynamics keys are checked by the integrator's own rules (`md.hyper`, `md.schedule`) in `config.validate`.
    "dynamics.dt": Key("float", "MD time step", unit="MD time", allowed="> 0"),
    "dynamics.temperature": Key("float", "kT of the heat bath (the schedule's end)", unit="energy", allowed=">= 0"),
    "dynamics.friction": Key("float", "friction rate: velocity damping exp(-friction*dt) per step",
                             unit="1 / MD time", allowed=">= 0 (with scheme=paper: < 2 and friction*dt/mass < 2)"),
    "dynamics.mass": Key("float", "mass of every degree of freedom", allowed="> 0"),
    "dynamics.init_velocity": Key("choice", "velocities at t = 0", choices=INIT_VELOCITIES),
    "dynamics.schedule.kind": Key("choice", "the heat bath's kT(t), ending at dynamics.temperature "
                                  "(docs/temperature_protocols.md)", choices=schedule.KINDS),
    "dynamics.schedule.T_start": Key("null-or-float", "kT up to t_start (null: dynamics.temperature, only for "
                                     "quench)", unit="energy", allowed=">= 0, > 0 for exponential, stepped"),
    "dynamics.schedule.t_start": Key("float", "when kT leaves T_start", unit="MD time", allowed=">= 0, whole steps"),
    "dynamics.schedule.t_end": Key("null-or-float", "when kT reaches dynamics.temperature (null: t_max; not for "
                                   "quench)", unit="MD time", allowed="t_start < t_end <= t_max, whole steps"),
    "dynamics.schedule.jumps": Key("int", "stepped: jumps, equal factors at equal intervals to t_end", allowed=">= 1"),
    "replicas.n_samples": Key("int", "N_s, independent initial conditions", allowed=">= 1", check=_at_least(1)),
    "replicas.n_replicas": Key("int", "N_r, replicas per sample spawned at t_w (1 = none)", allowed=">= 1",
                               check=_at_least(1)),
    "replicas.t_w": Key("null-or-float", "waiting time of the replica spawn", unit="MD time",
                        allowed="0 <= t_w < t_max, whole steps", check=_non_negative),
    "replicas.velocities": Key("choice", "the replicas' velocities at t_w: fresh Maxwell-Boltzmann at kT (the "
                               "paper's, a quench from the machine's kinetic temperature) or their sample's own "
                               "(replicas then differ only by their noise)", choices=VELOCITIES),
    "observe.points_per_decade": Key("float", "measurements per decade of the log-spaced clock", allowed=">= 1",
                                     check=_at_least(1)),
    "observe.t_w_auto": Key("list", "extra waiting times with their own snapshot for c, C (no spawn)",
                            unit="MD time", allowed="each 0 <= t_w < t_max, whole steps",
                            check=lambda ts: all(isinstance(t, (int, float)) and t >= 0 for t in ts)),
    "observe.overlap_times": Key("null-or-list", "times t after the spawn at which the full overlap matrices are "
                                 "saved to overlaps.npz (null: t* only)", unit="MD time",
                                 allowed="each 0 <= t <= t_max - t_w, whole steps",
                                 check=lambda ts: all(isinstance(t, (int, float)) and t >= 0 for t in ts)),
    "observe.test_overlaps": Key("bool", "also measure overlaps of the sign test network's internal representations"),
    "checkpoint.every_steps": Key("int", "save <run dir>/checkpoints/last.ckpt every this many MD steps (0: only "
                                  "at the end and on a signal)", unit="MD steps", allowed=">= 0", check=_non_negative),
    "checkpoint.on_signal": Key("bool", "on SIGTERM/SIGUSR1 save a checkpoint at the next MD step and stop"),
    "guard.enabled": Key("bool", "stop on a non-finite state or an out-of-band kinetic temperature"),
    "guard.kinetic_temperature_max": Key("null-or-float", "upper kinetic-temperature bound (null: 10 x "
                                         "(2 (E(0)+K(0)) / n_dof + T))", unit="energy", allowed="> 0",
                                         check=_positive),
    "guard.kinetic_temperature_min": Key("float", "lower kinetic-temperature bound", unit="energy", allowed=">= 0",
                                         check=_non_negative),
    "guard.window": Key("float", "how long the kinetic temperature may stay out of band", unit="MD time",
                        allowed=">= 0", check=_non_negative),
    "trainer.accelerator": Key("choice", "Lightning accelerator", choices=("cpu", "gpu", "cuda", "auto")),
    "trainer.devices": Key("int", "processes sharing the replicas", allowed=">= 1, divides N_s", check=_at_least(1)),
    "trainer.enable_progress_bar": Key("bool", "show the MD-step progress bar"),
    "trainer.cuda_graph_steps": Key("int", "on a GPU, replay blocks of this many MD steps from one CUDA graph, checked "
                                    "bit for bit against eager steps first (0: eager steps only)", unit="MD steps",
                                    allowed=">= 0, 0 with trainer.accelerator=cpu", check=_non_negative),
    "logger.tensorboard": Key("bool", "write TensorBoard event files to <run dir>/tensorboard"),
}


def leaves(node: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """The (dotted key, value) pairs of a config node, down to the schema's keys."""
    if isinstance(node, (DictConfig, Mapping)):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, (DictConfig, Mapping)) and key not in SCHEMA:
                yield from leaves(v, key + ".")
            else:
                yield key, v
    else:
        yield prefix.rstrip("."), node


def _check_type(key: str, spec: Key, value: Any) -> Any:
    if value is None:
        if spec.nullable:
            return None
        raise ConfigError(key, f"must be set ({spec.meaning})")
    base = spec.base
    if base == "bool":
        ok = isinstance(value, bool)
    elif base == "int":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif base == "float":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok and not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value}")
    elif base == "list":
        ok = isinstance(value, (list, tuple, ListConfig))
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(key, f"must be of type {base}, got {value!r} ({type(value).__name__})")
    if spec.choices and value not in spec.choices:
        raise ConfigError(key, f"must be one of {list(spec.choices)}, got {value!r}")
    if spec.check is not None and not spec.check(list(value) if base == "list" else value):
        raise ConfigError(key, f"must be {spec.allowed}, got {value!r}")
    return value


def check_key(key: str, value: Any) -> Any:
    """One key's value checked against its schema entry (type, choices, range); returns it."""
    if key not in SCHEMA:
        raise unknown_key_error(key)
    return _check_type(key, SCHEMA[key], value)


def unknown_key_error(key: str, known: Iterable[str] = SCHEMA, problem: str = "unknown key") -> ConfigError:
    """The error of a key the config does not have, naming the nearest of the `known` keys."""
    near = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return ConfigError(key, problem + (f"; did you mean '{near[0]}'?" if near else ""))

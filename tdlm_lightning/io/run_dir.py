"""The layout of a run directory: every file and folder a run writes, named in one place.

    run.json                     config, storage ratio and step count; the summary once finished
    metrics.csv                  the tidy table of every measurement (`tdlm_lightning.io.records`)
    layers.csv                   q_l* (raw, self-normalised), <S_l^2>, phase, test-time overlap per hidden layer
    relaxation.csv               tau_l^c, tau_l^C per waiting time
    overlaps.npz                 replica overlap matrices (`lightning.callbacks.correlations`)
    teacher.npz                  a teacher scenario's teacher (`lightning.callbacks.teacher_overlap`)
    figures/                     end-of-run PNG figures
    tensorboard/                 TensorBoard event files
    checkpoints/last.ckpt        the latest full checkpoint (resume with ckpt_path=last)
    checkpoints/previous.ckpt    the one before it (ckpt_path=last falls back to it if last.ckpt is damaged)
    checkpoints/before_t_w.ckpt  the state just before the replica spawn
    run.lock                     held by the process writing the run (`tdlm_lightning.io.run_lock`)
    .hydra/                      Hydra's composed config and the job's overrides
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

RUN_INFO = "run.json"
METRICS = "metrics.csv"
LAYERS = "layers.csv"
RELAXATION = "relaxation.csv"
OVERLAPS = "overlaps.npz"
TEACHER = "teacher.npz"
FIGURES = "figures"
TENSORBOARD = "tensorboard"
CHECKPOINTS = "checkpoints"
LAST_CHECKPOINT = "last.ckpt"
PREVIOUS_CHECKPOINT = "previous.ckpt"
BEFORE_SPAWN_CHECKPOINT = "before_t_w.ckpt"
RUN_LOCK = "run.lock"
HYDRA_OVERRIDES = Path(".hydra") / "overrides.yaml"
HYDRA_CONFIG = Path(".hydra") / "config.yaml"


@dataclass(frozen=True)
class RunDir:
    """The paths of one run directory's files."""

    root: Path  # a str or os.PathLike is turned into a Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def run_info(self) -> Path:
        return self.root / RUN_INFO

    @property
    def metrics(self) -> Path:
        return self.root / METRICS

    @property
    def layers(self) -> Path:
        return self.root / LAYERS

    @property
    def relaxation(self) -> Path:
        return self.root / RELAXATION

    @property
    def overlaps(self) -> Path:
        return self.root / OVERLAPS

    @property
    def teacher(self) -> Path:
        return self.root / TEACHER

    @property
    def figures(self) -> Path:
        return self.root / FIGURES

    @property
    def tensorboard(self) -> Path:
        return self.root / TENSORBOARD

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS

    @property
    def last_checkpoint(self) -> Path:
        return self.checkpoints / LAST_CHECKPOINT

    @property
    def previous_checkpoint(self) -> Path:
        return self.checkpoints / PREVIOUS_CHECKPOINT

    @property
    def lock(self) -> Path:
        return self.root / RUN_LOCK

    @property
    def before_spawn_checkpoint(self) -> Path:
        return self.checkpoints / BEFORE_SPAWN_CHECKPOINT

    @property
    def hydra_overrides(self) -> Path:
        return self.root / HYDRA_OVERRIDES

    @property
    def hydra_config(self) -> Path:
        return self.root / HYDRA_CONFIG

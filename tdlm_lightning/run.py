"""Turn a composed config into a datamodule, a machine, callbacks and a Trainer, and run it.

Before any compute a run holds its run directory's lock (`io.run_lock`), deletes what killed
writers left there, and reads the checkpoint it resumes (`io.checkpoint_file`), refusing with
one named error a damaged one, a foreign one or one of other settings; nothing is written into
the run directory before all of that has passed.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.experimental.callback import Callback as HydraCallback
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from tdlm_lightning.analysis.run_summary import summarize_run
from tdlm_lightning.config.schema import ConfigError
from tdlm_lightning.config.settings import RunSettings, RunSteps
from tdlm_lightning.config.validate import validate
from tdlm_lightning.console import summary_table
from tdlm_lightning.data.mnist import TdlmDataModule
from tdlm_lightning.data.scenarios import datamodule_for
from tdlm_lightning.io.atomic import atomic_write_text, remove_leftovers
from tdlm_lightning.io.checkpoint_file import CheckpointError, read_checkpoint, resume_point, ways_back
from tdlm_lightning.io.run_dir import BEFORE_SPAWN_CHECKPOINT, TENSORBOARD, RunDir
from tdlm_lightning.io.run_lock import RunDirBusy, RunDirLock
from tdlm_lightning.io.tensorboard_layout import write_aging_layout
from tdlm_lightning.lightning.callbacks.checkpointing import AtomicCheckpointIO, MdCheckpoint, RunInterrupted
from tdlm_lightning.lightning.callbacks.progress import MdProgressBar
from tdlm_lightning.lightning.callbacks.reporting import Reporting
from tdlm_lightning.lightning.hparams import log_run_hparams
from tdlm_lightning.lightning.machine import ThermalMachine
from tdlm_lightning.lightning.strategy import ReplicaShards
from tdlm_lightning.simulation import Reporter, Simulation
from tdlm_lightning.simulation.cuda_graph import GraphedSteps
from tdlm_lightning.simulation.reporters.correlations import CorrelationMonitor
from tdlm_lightning.simulation.reporters.figures import RunFigures
from tdlm_lightning.simulation.reporters.guard import DivergenceGuard
from tdlm_lightning.simulation.reporters.recorder import RunRecorder
from tdlm_lightning.simulation.reporters.spawner import ReplicaSpawner
from tdlm_lightning.simulation.reporters.teacher_overlap import TeacherOverlapMonitor
from tdlm_lightning.simulation.reporters.training_monitor import TrainingMonitor
from tdlm_lightning.simulation.sharding import check_devices
from tdlm_lightning.physics.state import DTYPES

log = logging.getLogger(__name__)


@dataclass
class Run:
    """Everything one training run is made of."""

    cfg: DictConfig
    run_dir: Path
    datamodule: TdlmDataModule
    machine: ThermalMachine
    recorder: RunRecorder
    checkpoint: MdCheckpoint
    trainer: L.Trainer
    ckpt_path: Path | None
    steps: RunSteps
    lock: RunDirLock | None = None  # the run directory's, held until `execute` ends (rank 0)

    @property
    def simulation(self) -> Simulation:
        return self.machine.simulation


# Bytes per state element held at once: position, velocity, force, noise and force temporaries.
BYTES_PER_ELEMENT_FACTOR = 8


def check_memory(settings: RunSettings) -> None:
    """Refuse a state that cannot fit in RAM before allocating it (names the biggest key)."""
    m, d = settings.machine, settings.data
    replicas = settings.replicas.n_samples * settings.replicas.n_replicas
    per_replica = (m.depth - 1) * d.n_train * m.width + m.width * m.n_input + (m.depth - 2) * m.width**2 \
        + m.n_output * m.width
    itemsize = 8 if m.dtype == "float64" else 4
    needed = BYTES_PER_ELEMENT_FACTOR * itemsize * per_replica * replicas
    available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if needed > available:
        key = "machine.width" if m.width >= d.n_train else "data.n_train"
        raise ConfigError(key, f"N={m.width}, M={d.n_train}, L={m.depth} with {replicas} replicas needs about "
                               f"{needed / 2**30:.1f} GiB, more than this machine's {available / 2**30:.1f} GiB")


def check_accelerator(settings: RunSettings) -> None:
    """Refuse a GPU accelerator where torch sees no CUDA device, before Lightning fails on it later
    (a check of this machine, not of the config: `prepare_config` validates GPU presets anywhere)."""
    accelerator = settings.trainer.accelerator
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError("trainer.accelerator", f"{accelerator} asks for a CUDA device and torch sees none here "
                                                 "(torch.cuda.is_available() is False); run with trainer=cpu")


def prepare_config(cfg: DictConfig) -> RunSettings:
    """Validate every key (resolving alpha / ln_alpha and the boundary widths in `cfg`) and check
    that the state fits in memory; raises ConfigError naming the key."""
    settings = validate(cfg)
    check_memory(settings)
    return settings


def observers(settings: RunSettings, simulation: Simulation, recorder: RunRecorder,
              checkpoint: MdCheckpoint) -> list[Reporter]:
    """The run's reporters in the order they must run at a shared step: the spawner before the
    correlations (at t_w the snapshot and the t = 0 overlaps are of the fresh replicas), the
    recorder after every measurement (it writes what they recorded), the guard before the
    checkpoint (a bad state never overwrites the last good one) and the checkpoint last (the
    files are never behind it)."""
    obs, steps, total = settings.observe, settings.steps, simulation.total_steps
    reporters: list[Reporter] = [TrainingMonitor(recorder, total, obs.points_per_decade)]
    if steps.spawn is not None:
        reporters.append(ReplicaSpawner(simulation, settings.replicas.n_replicas, steps.spawn, recorder,
                                        settings.replicas.velocities, lambda: checkpoint.save(BEFORE_SPAWN_CHECKPOINT)))
    if steps.waiting:
        reporters.append(CorrelationMonitor(recorder, total, obs.points_per_decade, steps.waiting,
                                            spawn_t_w=steps.spawn_t_w, overlap_steps=steps.overlaps,
                                            test_overlaps=obs.test_overlaps))
    if settings.data.kind == "teacher":
        reporters.append(TeacherOverlapMonitor(recorder, total, obs.points_per_decade, steps.waiting))
    reporters += [RunFigures(recorder, total, steps.spawn_t_w, recorder.loggers), recorder]
    if settings.guard.enabled:
        reporters.append(DivergenceGuard(settings.guard.kinetic_temperature_max, settings.guard.kinetic_temperature_min,
                                         settings.guard.window))
    return [*reporters, checkpoint]


def resolve_checkpoint(ckpt_path: str | None, run_dir: Path) -> tuple[Path, dict[str, Any]] | None:
    """None (a fresh run), or the checkpoint to resume and its content: 'last' is this run dir's
    last.ckpt (or the one before it, `io.checkpoint_file.resume_point`; None where there is none
    yet), anything else an existing file; CheckpointError naming a file that cannot be resumed."""
    if ckpt_path is None:
        return None
    if ckpt_path == "last":
        found = resume_point(RunDir(run_dir))
        if found is None:
            log.info("ckpt_path=last: no checkpoint in %s yet, starting from t = 0", RunDir(run_dir).checkpoints)
        return found
    path = Path(ckpt_path)
    if not path.is_file():
        raise ConfigError("ckpt_path", f"no checkpoint file at {path}")
    try:
        return path, read_checkpoint(path)
    except CheckpointError as error:
        if not error.damaged:
            raise
        raise CheckpointError(path, error.problem, ways_back(path.parent, besides=path)) from None


def check_resumable(path: Path, checkpoint: dict[str, Any], simulation: Simulation, devices: int) -> None:
    """Refuse, before any compute, a checkpoint of other settings or another trainer.devices."""
    try:
        simulation.check_settings(checkpoint.get("hyper_parameters", {}))
        check_devices(checkpoint, devices)
    except ValueError as error:
        raise CheckpointError(path, str(error), "give the overrides it was made with (its run's "
                                                ".hydra/overrides.yaml), or start afresh in another hydra.run.dir",
                              damaged=False) from None


def hold_run_dir(run_dir: Path) -> RunDirLock | None:
    """The run directory's lock, for the process that writes the run (rank 0 of a shared run), with
    the temporary files of killed writers deleted; RunDirBusy where a live process holds it."""
    if rank_zero_only.rank != 0:
        return None
    lock = RunDirLock.acquire(run_dir)
    files = RunDir(run_dir)
    for folder in (files.root, files.checkpoints, files.figures):
        for leftover in remove_leftovers(folder):
            log.info("deleted %s, left by a writer that was stopped", leftover)
    return lock


class LockRunDir(HydraCallback):
    """Hydra's hook that takes a single run's lock before Hydra writes into its directory (.hydra/,
    the job log), so that a second process into that directory changes nothing there."""

    def __init__(self) -> None:
        self.lock: RunDirLock | None = None

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            self.lock = hold_run_dir(Path(os.path.abspath(str(config.hydra.run.dir))))
        except RunDirBusy as error:
            sys.exit(f"error: {error}")

    def on_run_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self.lock is not None:
            self.lock.release()


def build_run(cfg: DictConfig, run_dir: str | Path) -> Run:
    """Validate the config, check this machine can run it, and build the run (no MD step is taken here)."""
    prepared = prepare_config(cfg)
    check_accelerator(prepared)
    run_dir = Path(run_dir)
    lock = hold_run_dir(run_dir)
    try:
        return _build(cfg, run_dir, prepared, lock)
    except BaseException:
        if lock is not None:
            lock.release()
        raise


def _build(cfg: DictConfig, run_dir: Path, settings: RunSettings, lock: RunDirLock | None) -> Run:
    """`build_run` once the run directory is held; reads the validated `settings`, records `cfg`."""
    resume = resolve_checkpoint(settings.ckpt_path, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(settings.seed, workers=True, verbose=False)
    d, m, dyn, rep = settings.data, settings.machine, settings.dynamics, settings.replicas
    protocol = settings.steps.protocol  # a constant kT keeps the machine's hyperparameters as they were
    datamodule = datamodule_for(settings.data, n_input=m.n_input, n_output=m.n_output, depth=m.depth,
                                width=m.width, seed=settings.seed, dtype=DTYPES[m.dtype])
    simulation = Simulation(
        width=m.width, depth=m.depth, n_train=d.n_train, n_input=m.n_input, n_output=m.n_output,
        n_samples=rep.n_samples, dt=dyn.dt, temperature=dyn.temperature, friction=dyn.friction, mass=dyn.mass,
        scheme=dyn.scheme, init_velocity=dyn.init_velocity, forces=m.forces, t_max=settings.t_max, dtype=m.dtype,
        seed=settings.seed, backend=m.backend, schedule=None if protocol.constant else protocol.as_dict(),
    )
    if resume is not None:
        check_resumable(*resume, simulation, settings.trainer.devices)
    if settings.trainer.cuda_graph_steps:
        simulation.graphed_steps = GraphedSteps(settings.trainer.cuda_graph_steps)
    loggers = [TensorBoardLogger(save_dir=str(run_dir), name=TENSORBOARD, version="", default_hp_metric=False)] \
        if settings.logger.tensorboard else []
    recorder = RunRecorder(run_dir, loggers)
    checkpoint = MdCheckpoint(simulation, run_dir, settings.checkpoint.every_steps, settings.checkpoint.on_signal)
    machine = ThermalMachine(simulation, observers(settings, simulation, recorder, checkpoint))
    callbacks: list[L.Callback] = [Reporting()]  # the reporters, in the order `observers` lists them
    if settings.trainer.enable_progress_bar:
        callbacks.append(MdProgressBar(recorder))
    callbacks.append(checkpoint)  # its signal handlers and its entries in every checkpoint
    trainer = L.Trainer(
        accelerator=settings.trainer.accelerator, devices=settings.trainer.devices, logger=loggers or False,
        strategy=ReplicaShards() if settings.trainer.devices > 1 else "auto", use_distributed_sampler=False,
        callbacks=callbacks, plugins=[AtomicCheckpointIO()], max_epochs=1, max_steps=-1, limit_val_batches=0, num_sanity_val_steps=0,
        enable_checkpointing=False, enable_progress_bar=settings.trainer.enable_progress_bar,
        enable_model_summary=False, deterministic=True, default_root_dir=str(run_dir),
        **settings.trainer.options,
    )
    info = {"config": OmegaConf.to_container(cfg, resolve=True), "storage_ratio": settings.storage_ratio,
            "alpha": d.n_train / m.width, "n_steps": simulation.total_steps}
    if rank_zero_only.rank == 0:  # of the processes sharing a run (trainer.devices), rank 0 alone writes
        atomic_write_text(RunDir(run_dir).run_info, json.dumps(info, indent=2))
        if loggers:  # the aging curves of every t_w on one chart, in the Custom Scalars tab
            write_aging_layout(RunDir(run_dir).tensorboard, m.depth)
    return Run(cfg, run_dir, datamodule, machine, recorder, checkpoint, trainer, None if resume is None else resume[0],
               settings.steps, lock)


def execute(run: Run) -> dict[str, Any]:
    """Integrate to t_max; returns the final summary (also written to run.json). The run directory's
    lock is given up at the end, whatever happens."""
    try:
        return _execute(run)
    finally:
        if run.lock is not None:
            run.lock.release()


def _execute(run: Run) -> dict[str, Any]:
    """`execute` itself."""
    started = time.perf_counter()
    if run.ckpt_path is not None:
        log.info("resuming from %s", run.ckpt_path)
    run.trainer.fit(run.machine, datamodule=run.datamodule, ckpt_path=run.ckpt_path)
    seconds = time.perf_counter() - started
    simulation = run.simulation
    if run.checkpoint.signal_received is not None:
        raise RunInterrupted(f"signal {run.checkpoint.signal_received} at MD step {simulation.md_step}: "
                             f"checkpoint saved to {run.checkpoint.path}; resume with ckpt_path=last "
                             f"and hydra.run.dir={run.run_dir}")
    summary = {
        "md_steps": simulation.md_step,
        "time": simulation.time,
        "wall_seconds": seconds,
        # Steps integrated by this process: a resumed run started at the checkpoint's step.
        "steps_per_second": (simulation.md_step - simulation.resumed_at_step) / seconds if seconds > 0
        else float("nan"),
        **summarize_run(run.recorder.table.frame(), run.cfg.machine.depth, run.steps.spawn_t_w,
                        run.run_dir if run.trainer.is_global_zero else None),
    }
    if not run.trainer.is_global_zero:
        return summary
    info_path = RunDir(run.run_dir).run_info
    info = json.loads(info_path.read_text())
    info["summary"] = summary
    info.update(simulation.force_paths())  # the trajectory's roundings depend on them
    choice = simulation.backend_choice  # and on the implementation that ran the step
    info.update(backend=choice.name, backend_reason=choice.reason)
    info["noise_stream"] = simulation.optimizer.noise_stream  # and its noise on this (a resume keeps the saved one)
    atomic_write_text(info_path, json.dumps(info, indent=2))
    log_run_hparams(run.trainer.loggers, info["config"], summary, simulation.md_step)
    log.info("%s", summary_table(summary, run.run_dir))
    return summary

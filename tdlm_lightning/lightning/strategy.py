"""The Lightning strategy of a run shared by K processes (`trainer.devices` = K > 1): DDP's
processes and collectives, without DistributedDataParallel.

Each process integrates its own block of the replicas (`simulation.sharding`). Replicas never
interact, so there is nothing to all-reduce: the machine is not wrapped (no parameter broadcast
from rank 0, no gradient hooks), and the processes meet only where an observer or the checkpoint
gathers. A checkpoint holds the whole run, in the layout one process has (positions, E(0) and
velocities gathered along the replica dimension), plus every rank's generator and noise stream;
each rank takes its block back on load. The processes are started by Lightning's launcher; under
Hydra each child runs this job again (its own overrides and output directory, so a job of a
sweep starts its processes, not the sweep); under SLURM they are srun's tasks.
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd, to_absolute_path
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.trainer.states import TrainerStatus
from torch.optim import Optimizer

from tdlm_lightning.lightning.private_api import SubprocessScriptLauncher, basic_subprocess_cmd
from tdlm_lightning.physics.state import REPLICA_DIM
from tdlm_lightning.simulation.sharding import REPLICA_ENTRIES, check_devices, replica_block, whole_replicas

__all__ = ["ReplicaShards", "rank_seed"]

LAUNCH_ENV = ("MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "WORLD_SIZE")
"""What the launcher tells its children, in its own environment too."""
PER_RANK = ("generator", "noise_stream")
"""The optimizer's state entries that each rank has its own of (a list over ranks in a checkpoint)."""


def rank_seed(seed: int, rank: int) -> int:
    """An independent seed for rank `rank` of a run seeded with `seed` (numpy's SeedSequence spawning)."""
    return int(np.random.SeedSequence(seed, spawn_key=(rank,)).generate_state(1)[0])


class JobLauncher(SubprocessScriptLauncher):
    """Lightning's subprocess launcher, whose children run the current Hydra job in its output
    directory (Lightning's own re-runs the command line, which in a sweep is the whole sweep)."""

    def _call_children_scripts(self) -> None:
        self._check_can_spawn_children()
        env = self.cluster_environment
        values = (env.main_address, env.main_port, env.node_rank(), env.local_rank(), self.num_processes * self.num_nodes)
        os.environ.update({key: str(value) for key, value in zip(LAUNCH_ENV, values)})
        command, cwd = self._command()
        self.procs = [subprocess.Popen(command, env={**os.environ, "LOCAL_RANK": str(rank)}, cwd=cwd)
                      for rank in range(1, self.num_processes)]

    def release(self, failed: bool) -> None:
        """Wait for the children to end (end them if this process failed: they wait for it in a
        collective), and forget the addresses, so that the next job of a sweep in this process
        starts its own."""
        for proc in self.procs:
            if failed:
                proc.kill()
            proc.wait()
        self.procs = []
        for key in LAUNCH_ENV:
            os.environ.pop(key, None)

    @staticmethod
    def _command() -> tuple[list[str], str | None]:
        """The children's command line and working directory: this script again, or this Hydra job
        in its output directory (logging to stdout: rank 0 alone writes into the run directory)."""
        if not HydraConfig.initialized():
            return list(basic_subprocess_cmd()), None
        hydra = HydraConfig.get()
        command = [sys.executable, to_absolute_path(sys.argv[0]), *hydra.overrides.task,
                   f'hydra.run.dir="{hydra.runtime.output_dir}"', "hydra.output_subdir=null",
                   "hydra/job_logging=stdout"]
        return command, get_original_cwd()


class ReplicaShards(DDPStrategy):
    """One process per device, each integrating its block of the run's replicas (see the module)."""

    strategy_name = "replica_shards"

    @property
    def restore_checkpoint_after_setup(self) -> bool:
        return True  # the checkpoint's blocks are loaded into the machine once it holds its own block

    def _configure_launcher(self) -> None:
        self._launcher = JobLauncher(self.cluster_environment, self.num_processes, self.num_nodes)

    def model_to_device(self) -> None:
        """Keep this rank's block of the machine's per-replica tensors, then move it to the device
        (which packs the state again)."""
        simulation = self.lightning_module.simulation
        for name, dim in REPLICA_ENTRIES.items():
            tensor = getattr(simulation.tensors, name)
            block = replica_block(simulation.shards, tensor.data, dim).clone()
            if isinstance(tensor, torch.nn.Parameter):
                tensor.data = block
            else:
                setattr(simulation.tensors, name, block)
        super().model_to_device()

    def configure_ddp(self) -> None:
        """No DistributedDataParallel: nothing is broadcast or all-reduced."""

    def teardown(self) -> None:
        """In the process that started the others: leave the process group once they ended."""
        super().teardown()
        if isinstance(self.launcher, JobLauncher) and self.launcher.procs:
            failed = self.lightning_module.trainer.state.status == TrainerStatus.INTERRUPTED
            self.launcher.release(failed)
            torch.distributed.destroy_process_group()

    def setup_optimizers(self, trainer: Any) -> None:
        """The optimizers, with the global RNG they seed their generators from forked per rank, so
        each rank's velocities and noise are its own."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(rank_seed(torch.initial_seed(), self.global_rank))
            super().setup_optimizers(trainer)

    # ---------------------------------------------------------------------- checkpoints
    def lightning_module_state_dict(self) -> dict[str, Any]:
        """The machine's state_dict with its per-replica entries of the whole run (a collective)."""
        state = super().lightning_module_state_dict()
        shards = self.lightning_module.simulation.shards
        return {k: whole_replicas(shards, v, REPLICA_ENTRIES[k]) if k in REPLICA_ENTRIES else v
                for k, v in state.items()}

    def optimizer_state(self, optimizer: Optimizer) -> dict[str, Any]:
        """The optimizer's state with the whole run's velocities and every rank's generator and
        noise stream (a collective)."""
        state = super().optimizer_state(optimizer)
        shards, dims = self.lightning_module.simulation.shards, self._velocity_dims()
        state["state"] = {i: {**entry, "velocity": whole_replicas(shards, entry["velocity"], dims[i])}
                          for i, entry in state["state"].items()}
        for key in PER_RANK:
            if key in state:
                everyone: list[Any] = [None] * self.world_size
                torch.distributed.all_gather_object(everyone, state[key])
                state[key] = everyone
        return state

    def load_checkpoint(self, checkpoint_path: Any, weights_only: bool | None = None) -> dict[str, Any]:
        """A whole-run checkpoint cut to this rank's block (refused if made with another trainer.devices)."""
        checkpoint = super().load_checkpoint(checkpoint_path, weights_only=weights_only)
        check_devices(checkpoint, self.world_size)
        shards, dims = self.lightning_module.simulation.shards, self._velocity_dims()
        state = checkpoint["state_dict"]
        for key, dim in REPLICA_ENTRIES.items():
            state[key] = replica_block(shards, state[key], dim).clone()
        for optimizer in checkpoint.get("optimizer_states", []):
            for i, entry in optimizer["state"].items():
                entry["velocity"] = replica_block(shards, entry["velocity"], dims[i]).clone()
            for key in PER_RANK:
                if key in optimizer:
                    optimizer[key] = optimizer[key][self.global_rank]
        return checkpoint

    def _velocity_dims(self) -> list[int]:
        """The replica dimension of each parameter's velocity, in the optimizer's order."""
        return [REPLICA_DIM[name] for name, _ in self.lightning_module.simulation.tensors.named_parameters()]

"""One run's replicas shared out over processes (`trainer.devices` = K): the block each holds,
and how the blocks are put together again.

Replicas never interact, so a process needs only its own. Rank k holds the k-th of K equal,
contiguous blocks along the replica dimension of every per-replica tensor: the samples
k N_s/K .. (k+1) N_s/K - 1 before t_w and, replicas being ordered sample-major, exactly their
replicas after it, so every replica is born on the rank that holds its sample (N_s must be a
multiple of K). One rule cuts the state, the velocities, E(0) and the t_w snapshots whatever
their length, and an all-gather of the blocks in rank order gives the whole run back, in the
order one process holds it.

Nothing is exchanged between MD steps. The observers gather what they measure, when they
measure: per-replica values (`whole_replicas`), the whole state where replicas of different
ranks meet (overlaps, snapshots: `whole_state`). With one process every
function here is the identity.

The layout is a `Shards` value (rank, number of processes, and the mean over processes the
run's driver provides), which a `Simulation` holds: (0, 1) on its own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.physics.state import REPLICA_DIM

__all__ = ["DEVICES_KEY", "REPLICA_ENTRIES", "Shards", "check_devices", "replica_block", "state_block",
           "whole_replicas", "whole_state"]

REPLICA_ENTRIES = {**REPLICA_DIM, "initial_energy": 0}
"""The machine's per-replica tensors (its tensors' state_dict entries) and their replica dimension."""

DEVICES_KEY = "trainer_devices"
"""The checkpoint entry that records how many processes shared the run."""


def _same(tensor: Tensor) -> Tensor:
    return tensor


@dataclass(frozen=True)
class Shards:
    """This process's place among the `size` processes that share a run's replicas; `mean` is the
    mean of a tensor over them (a collective), as the run's driver computes it."""

    rank: int = 0
    size: int = 1
    mean: Callable[[Tensor], Tensor] = _same


def replica_block(shards: Shards, tensor: Tensor, dim: int = 0) -> Tensor:
    """This rank's block of a whole-run per-replica `tensor` (a view)."""
    rank, size = shards.rank, shards.size
    if size == 1:
        return tensor
    if tensor.shape[dim] % size:
        raise ValueError(f"{tensor.shape[dim]} replicas cannot be split into {size} equal blocks (trainer.devices)")
    return tensor.chunk(size, dim)[rank]


def whole_replicas(shards: Shards, tensor: Tensor, dim: int = 0) -> Tensor:
    """Every rank's block of a per-replica `tensor`, joined along `dim` in rank order (a collective:
    every rank calls it at the same point)."""
    size = shards.size
    if size == 1:
        return tensor
    blocks = [torch.empty_like(tensor, memory_format=torch.contiguous_format) for _ in range(size)]
    torch.distributed.all_gather(blocks, tensor.contiguous())
    return torch.cat(blocks, dim)


def whole_state(shards: Shards, tensors: Sequence[Tensor]) -> tuple[Tensor, ...]:
    """The whole run's S, J_in, J_mid, J_out from every rank's block (a collective)."""
    return tuple(whole_replicas(shards, t, dim) for t, dim in zip(tensors, REPLICA_DIM.values()))


def state_block(shards: Shards, tensors: Sequence[Tensor]) -> tuple[Tensor, ...]:
    """This rank's block of a whole-run S, J_in, J_mid, J_out."""
    return tuple(replica_block(shards, t, dim) for t, dim in zip(tensors, REPLICA_DIM.values()))


def check_devices(checkpoint: dict[str, Any], devices: int) -> None:
    """Refuse a checkpoint of a run shared by another number of processes: each process's noise
    stream is its own, so the trajectory continues only with the same trainer.devices."""
    saved = checkpoint.get(DEVICES_KEY, 1)
    if saved != devices:
        raise ValueError(f"the checkpoint was made with trainer.devices={saved} and this run has "
                         f"trainer.devices={devices}: resume it with trainer.devices={saved}")

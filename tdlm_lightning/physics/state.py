"""The TDLM's free variables, packed layer-major with a replica dimension.

    S      [L-1, R, N, M]     hidden spins S_1..S_{L-1}, neuron-major: each neuron's values over
                              the M training images are contiguous
    J_in   [R, N, N0]         J_1
    J_mid  [L-2, R, N, N]     J_2..J_{L-1}
    J_out  [R, N_L, N]        J_L

Every replica is an independent system; R is N_s samples before t_w and N_s * N_r replicas
after it, replica-major by sample.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["DTYPES", "REPLICA_DIM", "TdlmState", "uniform_state"]

DTYPES = {"float32": torch.float32, "float64": torch.float64}
"""The floating point types a state may have, by name (`machine.dtype`)."""

REPLICA_DIM = {"S": 1, "J_in": 0, "J_mid": 1, "J_out": 0}
"""The replica dimension of each state tensor."""


class TdlmState(NamedTuple):
    """The free variables of a TDLM (see the module docstring for the shapes)."""

    S: Tensor
    J_in: Tensor
    J_mid: Tensor
    J_out: Tensor

    def spin_layers(self) -> list[Tensor]:
        """S_1..S_{L-1}, each [R, N, M] (views)."""
        return list(self.S.unbind(0))

    def weight_layers(self) -> list[Tensor]:
        """J_1..J_L, each [R, N_l, N_{l-1}] (views)."""
        return [self.J_in, *self.J_mid.unbind(0), self.J_out]


def uniform_state(depth: int, width: int, n_train: int, n_input: int, n_output: int, n_replicas: int,
                  generator: torch.Generator, dtype: torch.dtype) -> TdlmState:
    """Every variable drawn from U(-1, 1), in the order S, J_in, J_mid, J_out."""

    def uniform(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator, dtype=dtype) * 2 - 1

    R, M, N = n_replicas, n_train, width
    return TdlmState(uniform(depth - 1, R, N, M), uniform(R, N, n_input), uniform(depth - 2, R, N, N),
                     uniform(R, n_output, N))

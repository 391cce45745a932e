"""A simulation's tensors as one torch module: the state S, J_in, J_mid, J_out (Parameters, so
a torch optimizer integrates them), E(0) and the fixed boundaries (buffers).

Being a module, `.to(device)` and `.double()` move all of them and `state_dict()` holds the
state and E(0) under the names a checkpoint has always used (S, J_in, J_mid, J_out,
initial_energy). The four state tensors lie back to back in one buffer (`md.packing`), so the
optimizer updates them in one call; a conversion moves each tensor alone, so they are packed
again after it and `layout` counts the packings (what the forces' buffers are made for).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from tdlm_lightning.md.packing import pack, span
from tdlm_lightning.physics.state import REPLICA_DIM, TdlmState

__all__ = ["BOUNDARIES", "TdlmTensors"]

BOUNDARIES = ("images", "labels", "test_images", "test_labels")
"""The fixed boundaries S_0, S_L and the test set, buffers outside the state_dict."""


class TdlmTensors(nn.Module):
    """The state of N_s samples (or N_s * N_r replicas after a spawn), E(0) per replica and layer."""

    def __init__(self, state: TdlmState) -> None:
        super().__init__()
        for name, tensor in zip(TdlmState._fields, state):
            setattr(self, name, nn.Parameter(tensor))
        self.layout = 0
        self._pack()
        replicas, depth = state.J_in.shape[0], state.S.shape[0] + 1
        self.register_buffer("initial_energy", torch.full((replicas, depth), math.nan, dtype=state.S.dtype))
        for name in BOUNDARIES:
            self.register_buffer(name, None, persistent=False)

    @property
    def state(self) -> TdlmState:
        return TdlmState(self.S, self.J_in, self.J_mid, self.J_out)

    def _pack(self) -> None:
        """Lay S, J_in, J_mid, J_out back to back in one buffer (values kept)."""
        params = list(self.state)
        if span([p.data for p in params]) is None:
            for p, view in zip(params, pack([p.data for p in params])):
                p.data = view
        self.layout += 1

    def _apply(self, fn: Any, recurse: bool = True) -> TdlmTensors:
        """Module conversions move each tensor alone: pack them again."""
        module = super()._apply(fn, recurse)
        self._pack()
        return module

    def repeat_replicas(self, n_replicas: int) -> None:
        """Every replica n_replicas times in a row (replica-major by sample); the Parameters keep
        their identity, so an optimizer's param_groups stay valid."""
        for name, dim in REPLICA_DIM.items():
            p = getattr(self, name)
            p.data = p.data.repeat_interleave(n_replicas, dim=dim)
            p.grad = None
        self._pack()
        self.initial_energy = self.initial_energy.repeat_interleave(n_replicas, dim=0)

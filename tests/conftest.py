"""Shared fixtures: small random TDLM states."""

from __future__ import annotations

import pytest
import torch

from tdlm_lightning.hamiltonian import TdlmState


def random_state(depth: int, replicas: int, n_train: int, width: int, n_input: int, dtype=torch.float64,
                 seed: int = 0) -> tuple[TdlmState, torch.Tensor, torch.Tensor]:
    """A uniform random state in (-1, 1) with +/-1 images and one-hot +/-1 labels."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape):
        return torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1

    state = TdlmState(u(depth - 1, replicas, n_train, width), u(replicas, width, n_input),
                      u(depth - 2, replicas, width, width), u(replicas, 2, width))
    images = torch.where(u(n_train, n_input) > 0, 1.0, -1.0).to(dtype)
    labels = torch.eye(2, dtype=dtype)[torch.randint(0, 2, (n_train,), generator=g)] * 2 - 1
    return state, images, labels


@pytest.fixture
def make_state():
    return random_state

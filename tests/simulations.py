"""Small simulations for the tests, built as a user builds one (`Simulation` with its boundaries)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import torch

from tdlm_lightning.physics.state import DTYPES
from tdlm_lightning.simulation import Simulation


def random_boundaries(n_train: int, n_input: int, dtype: torch.dtype, seed: int = 1, n_test: int = 4) -> Any:
    """Seeded +/-1 images with one-hot +/-1 labels of two classes, as the data modules give them."""
    g = torch.Generator().manual_seed(seed)

    def split(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        images = (torch.randint(0, 2, (n, n_input), generator=g) * 2 - 1).to(dtype)
        return images, torch.eye(2, dtype=dtype)[torch.arange(n) % 2] * 2 - 1

    (train_images, train_labels), (test_images, test_labels) = split(n_train), split(n_test)
    return SimpleNamespace(train_images=train_images, train_labels=train_labels, test_images=test_images,
                           test_labels=test_labels)


def small_simulation(n_train: int = 30, width: int = 4, depth: int = 4, n_samples: int = 2, n_input: int = 784,
                     device: str = "cpu", **settings: Any) -> Simulation:
    """A simulation on ``device`` with random boundaries; ``settings`` go to `Simulation`."""
    simulation = Simulation(width=width, depth=depth, n_train=n_train, n_input=n_input, n_samples=n_samples,
                            **settings).to(device)
    dtype = DTYPES[settings.get("dtype", "float32")]
    simulation.set_boundaries(random_boundaries(n_train, n_input, dtype))
    return simulation

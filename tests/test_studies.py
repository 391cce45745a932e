"""The study scripts' own computations, on small random states."""

from __future__ import annotations

import torch
from sign_network import hybrid_activations, label_correlation, local_fields

from tdlm_lightning.physics.feedforward import forward
from tdlm_lightning.physics.state import uniform_state


def _state_and_images(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    state = uniform_state(depth=5, width=4, n_train=7, n_input=12, n_output=2, n_replicas=3,
                          generator=generator, dtype=torch.float64)
    images = torch.randint(0, 2, (9, 12), generator=generator).double()
    return state, images


def test_hybrid_network_ends_are_the_two_test_networks():
    assert hybrid_activations(5, sign_from=1) == ["sign"] * 4
    assert hybrid_activations(5, sign_from=5) == ["tanh"] * 4
    assert hybrid_activations(5, sign_from=3) == ["tanh", "tanh", "sign", "sign"]


def test_local_fields_are_the_inputs_of_each_activation():
    state, images = _state_and_images(1)
    hidden, output_field = forward(state, images, hybrid_activations(5, sign_from=3))
    fields = local_fields(state, images, hidden)
    assert len(fields) == 5
    torch.testing.assert_close(hidden[1], torch.tanh(fields[1]), rtol=0, atol=0)
    torch.testing.assert_close(hidden[2], torch.where(fields[2] >= 0, 1.0, -1.0).double(), rtol=0, atol=0)
    torch.testing.assert_close(fields[-1], output_field, rtol=0, atol=0)


def test_label_correlation_sees_a_copy_and_a_flip():
    sigma = torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
    x = torch.stack([sigma, -0.3 * sigma, torch.tensor([0.2, 0.1, -0.4, 0.3, 0.0, 0.5])], dim=-1)[None]
    r = label_correlation(x, sigma)[0]
    torch.testing.assert_close(r[:2], torch.tensor([1.0, -1.0]))
    assert abs(r[2]) < 1

"""The study scripts' own computations, on small random states."""

from __future__ import annotations

import torch
from sign_network import hybrid_forward, label_correlation

from tdlm_lightning.physics.feedforward import forward
from tdlm_lightning.physics.state import uniform_state


def _state_and_images(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    state = uniform_state(depth=5, width=4, n_train=7, n_input=12, n_output=2, n_replicas=3,
                          generator=generator, dtype=torch.float64)
    images = torch.randint(0, 2, (9, 12), generator=generator).double()
    return state, images


def test_hybrid_network_ends_are_the_two_test_networks():
    state, images = _state_and_images()
    L = len(state.weight_layers())
    for sign_from, activation in ((1, "sign"), (L + 1, "tanh")):
        hidden, fields = hybrid_forward(state.weight_layers(), images, sign_from)
        expected_hidden, expected_field = forward(state, images, activation)
        torch.testing.assert_close(fields[-1], expected_field, rtol=0, atol=0)
        for got, want in zip(hidden, expected_hidden):
            torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_hybrid_network_switches_activation_at_the_given_layer():
    state, images = _state_and_images(1)
    hidden, fields = hybrid_forward(state.weight_layers(), images, sign_from=3)
    torch.testing.assert_close(hidden[1], torch.tanh(fields[1]), rtol=0, atol=0)
    assert set(hidden[2].unique().tolist()) <= {-1.0, 1.0}


def test_label_correlation_sees_a_copy_and_a_flip():
    sigma = torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
    x = torch.stack([sigma, -0.3 * sigma, torch.tensor([0.2, 0.1, -0.4, 0.3, 0.0, 0.5])], dim=-1)[None]
    r = label_correlation(x, sigma)[0]
    torch.testing.assert_close(r[:2], torch.tensor([1.0, -1.0]))
    assert abs(r[2]) < 1

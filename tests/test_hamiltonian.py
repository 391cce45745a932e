"""The Hamiltonian of Appendix B and its two force paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdlm_lightning import hamiltonian
from tdlm_lightning.hamiltonian import (
    ForceBuffers,
    TdlmState,
    add_batched_products_,
    analytic_forces,
    autograd_forces,
    layer_energies,
)


def numpy_energies(state: TdlmState, images, labels) -> np.ndarray:
    """E_l written as the explicit sums over mu and i of Appendix B, one replica at a time."""
    S, J_in, J_mid, J_out = (t.numpy() for t in state)
    R, L = J_in.shape[0], S.shape[0] + 1
    out = np.zeros((R, L))
    for a in range(R):
        spins = [images.numpy()] + [S[l, a] for l in range(L - 1)] + [labels.numpy()]
        weights = [J_in[a]] + [J_mid[l, a] for l in range(L - 2)] + [J_out[a]]
        for l in range(1, L + 1):
            total = 0.0
            for mu in range(spins[l].shape[0]):
                for i in range(spins[l].shape[1]):
                    field = sum(weights[l - 1][i, j] * spins[l - 1][mu, j] for j in range(spins[l - 1].shape[1]))
                    total += (spins[l][mu, i] - np.tanh(field)) ** 2
            out[a, l - 1] = np.sqrt(total)
    return out


def test_energy_matches_the_explicit_sums(make_state):
    state, images, labels = make_state(depth=4, replicas=2, n_train=5, width=3, n_input=6)
    np.testing.assert_allclose(layer_energies(state, images, labels).numpy(), numpy_energies(state, images, labels),
                               rtol=1e-12)


@pytest.mark.parametrize("products_min_layer", [1 << 62, 1])
@pytest.mark.parametrize("depth", [2, 3, 6])
def test_analytic_forces_agree_with_autograd_to_round_off(make_state, depth, products_min_layer, monkeypatch):
    """With the down-terms added by baddbmm_, and formed one layer at a time in the first layer's
    spent tanh buffer (as for large layers on CPU)."""
    monkeypatch.setattr(hamiltonian, "PRODUCTS_MIN_LAYER", products_min_layer)
    state, images, labels = make_state(depth=depth, replicas=3, n_train=9, width=5, n_input=13, seed=depth)
    e_analytic, g_analytic = analytic_forces(state, images, labels)
    e_auto, g_auto = autograd_forces(state, images, labels)
    torch.testing.assert_close(e_analytic, e_auto, rtol=1e-13, atol=1e-13)
    for name, a, b in zip(TdlmState._fields, g_analytic, g_auto):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13, msg=name)


def _with_constant_pixels(images: torch.Tensor, kind: str) -> torch.Tensor:
    """Images whose pixels 0..5 are the same in every image (as MNIST's border is)."""
    images = images.clone()
    if kind == "0/1 pixels":
        images = (images + 1) / 2
    images[:, :3] = images.min()
    images[:, 3:6] = images.max()
    return images


@pytest.mark.parametrize("kind", ["+/-1 pixels", "0/1 pixels"])
def test_constant_pixels_are_split_off_with_the_same_forces(make_state, kind):
    state, images, labels = make_state(depth=4, replicas=3, n_train=9, width=5, n_input=13, seed=4)
    images = _with_constant_pixels(images, kind)
    buffers = ForceBuffers(state, images, labels)
    assert buffers.varying is not None and buffers.varying.tolist() == list(range(6, 13))
    e_analytic, g_analytic = analytic_forces(state, images, labels, out=buffers)
    e_auto, g_auto = autograd_forces(state, images, labels)
    torch.testing.assert_close(e_analytic, e_auto, rtol=1e-13, atol=1e-13)
    for name, a, b in zip(TdlmState._fields, g_analytic, g_auto):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13, msg=name)


def test_force_buffers_do_not_fit_other_images_of_the_same_shape(make_state):
    # The split depends on the pixel values, so new images (or the same ones changed in
    # place) must not reuse buffers made for the old ones.
    state, images, labels = make_state(depth=3, replicas=2, n_train=6, width=3, n_input=10, seed=5)
    constant = _with_constant_pixels(images, "+/-1 pixels")
    buffers = ForceBuffers(state, constant, labels)
    assert buffers.fits(state, constant, labels) and not buffers.fits(state, images, labels)
    constant[0, 0] = -constant[0, 0]
    assert not buffers.fits(state, constant, labels)


def test_zero_residual_layer_gives_zero_force_and_no_nan(make_state):
    state, images, labels = make_state(depth=3, replicas=2, n_train=4, width=3, n_input=20)
    # Saturate layer 1: images all +1 and J_1 = 0.99 give fields of 19.8, tanh = 1 exactly in
    # float64, and S_1 = 1 makes its residual exactly zero.
    images = torch.ones_like(images)
    state = state._replace(J_in=torch.full_like(state.J_in, 0.99))
    S = state.S.clone()
    S[0] = 1.0
    state = state._replace(S=S)
    for path in (analytic_forces, autograd_forces):
        energies, grads = path(state, images, labels)
        assert torch.all(energies[:, 0] == 0)
        assert all(torch.isfinite(g).all() for g in grads)
    e_a, g_a = analytic_forces(state, images, labels)
    e_b, g_b = autograd_forces(state, images, labels)
    for a, b in zip(g_a, g_b):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


def test_forces_point_downhill(make_state):
    """A small step against the analytic gradient lowers the total energy at first order."""
    state, images, labels = make_state(depth=4, replicas=2, n_train=8, width=4, n_input=10, seed=3)
    energies, grads = analytic_forces(state, images, labels)
    eps = 1e-6
    moved = TdlmState(*(x - eps * g for x, g in zip(state, grads)))
    drop = energies.sum(1) - layer_energies(moved, images, labels).sum(1)
    expected = eps * sum((g.flatten(1) if g.dim() == 3 else g.transpose(0, 1).flatten(1)).square().sum(1)
                         for g in grads)
    torch.testing.assert_close(drop, expected, rtol=1e-4, atol=0)


@pytest.mark.parametrize("scratch_batches", [None, 1, 3, 8])
def test_batched_products_are_added_chunk_by_chunk_as_baddbmm_does(scratch_batches):
    """No scratch (baddbmm_), chunks of 1, 3 (ragged: 8 = 3 + 3 + 2) and all 8 batches give
    baddbmm_'s sums; float64, so a skipped or doubled chunk shows as 1e-1, not 1e-15."""
    g = torch.Generator().manual_seed(4)
    target = torch.randn(8, 37, 5, generator=g, dtype=torch.float64)
    a = torch.randn(8, 37, 3, generator=g, dtype=torch.float64)
    b = torch.randn(8, 3, 5, generator=g, dtype=torch.float64)
    expected = target.clone().baddbmm_(a, b)
    scratch = None if scratch_batches is None else torch.full((scratch_batches, 37, 5), float("nan"),
                                                              dtype=torch.float64)
    add_batched_products_(target, a, b, scratch)
    torch.testing.assert_close(target, expected, rtol=1e-13, atol=1e-13)


def test_batched_products_refuse_a_scratch_of_another_shape():
    target = torch.zeros(2, 4, 4)
    with pytest.raises(ValueError, match="cannot hold \\[4, 4\\] products"):
        add_batched_products_(target, torch.ones(2, 4, 1), torch.ones(2, 1, 4), torch.empty(2, 4, 3))
    assert torch.equal(target, torch.zeros(2, 4, 4))

"""The Hamiltonian of Appendix B and its force implementations: torch, native kernels, autograd."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import needs_native
from tdlm_lightning.physics.native_forces import NativeForces, marked_images
from tdlm_lightning.physics.hamiltonian import AutogradForces, TorchForces, reference_layer_energies
from tdlm_lightning.physics.state import TdlmState

ANALYTIC = [TorchForces, pytest.param(NativeForces, marks=needs_native)]
# (depth, width, n_train, replicas): depth 2 (no J_mid), widths that do and do not fill the
# kernels' blocks of 10 neurons and 8 images, and L=10, N=10, M=10, R=7 (many replicas, few images).
SHAPES = [(2, 3, 5, 1), (3, 1, 17, 2), (4, 7, 33, 3), (5, 10, 8, 2), (10, 10, 10, 7), (3, 12, 40, 2)]


def numpy_energies(state: TdlmState, images, labels) -> np.ndarray:
    """E_l written as the explicit sums over mu and i of Appendix B, one replica at a time."""
    S, J_in, J_mid, J_out = (t.numpy() for t in state)
    R, L = J_in.shape[0], S.shape[0] + 1
    out = np.zeros((R, L))
    for a in range(R):
        spins = [images.numpy().T] + [S[l, a] for l in range(L - 1)] + [labels.numpy().T]  # [N_l, M]
        weights = [J_in[a]] + [J_mid[l, a] for l in range(L - 2)] + [J_out[a]]
        for l in range(1, L + 1):
            total = 0.0
            for i in range(spins[l].shape[0]):
                for mu in range(spins[l].shape[1]):
                    field = sum(weights[l - 1][i, j] * spins[l - 1][j, mu] for j in range(spins[l - 1].shape[0]))
                    total += (spins[l][i, mu] - np.tanh(field)) ** 2
            out[a, l - 1] = np.sqrt(total)
    return out


def sparse_images(n_train: int, n_input: int, dtype, seed: int = 0) -> torch.Tensor:
    """Two-valued images with ~13% marked pixels and a constant border (as binarised MNIST)."""
    g = torch.Generator().manual_seed(seed)
    images = torch.where(torch.rand(n_train, n_input, generator=g) < 0.13, 1.0, -1.0).to(dtype)
    images[:, : n_input // 4] = -1.0
    images[:, n_input // 4: n_input // 4 + 2] = 1.0  # constant and marked-valued
    return images


def test_energy_matches_the_explicit_sums(make_state):
    state, images, labels = make_state(depth=4, replicas=2, n_train=5, width=3, n_input=6)
    np.testing.assert_allclose(reference_layer_energies(state, images, labels).numpy(),
                               numpy_energies(state, images, labels), rtol=1e-12)


@pytest.mark.parametrize("kind", ANALYTIC)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("images_kind", ["dense", "sparse"])
def test_forces_agree_with_autograd_in_float64(make_state, kind, shape, images_kind):
    """Round-off only: float64 closed forms against autograd, dense and two-valued sparse images
    (the native kernels sum over marked pixels for the latter)."""
    depth, width, n_train, replicas = shape
    state, images, labels = make_state(depth=depth, replicas=replicas, n_train=n_train, width=width, n_input=40,
                                       seed=depth + width)
    if images_kind == "sparse":
        images = sparse_images(n_train, 40, torch.float64, seed=width)
    e_ref, g_ref = AutogradForces(state, images, labels)(state)
    energies, grads = kind(state, images, labels)(state)
    torch.testing.assert_close(energies, e_ref, rtol=1e-12, atol=1e-12)
    for name, a, b in zip(TdlmState._fields, grads, g_ref):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12, msg=name)


@pytest.mark.parametrize("kind", ANALYTIC)
def test_forces_agree_with_autograd_in_float32(make_state, kind):
    """float32 against a float64 reference: relative 1e-4 of each gradient's scale covers the
    accumulated rounding of sums over ~1e3 terms (eps 6e-8 times sqrt(1e3) times a margin)."""
    state64, images64, labels64 = make_state(depth=6, replicas=3, n_train=300, width=10, n_input=64, seed=3)
    images64 = sparse_images(300, 64, torch.float64)
    e_ref, g_ref = AutogradForces(state64, images64, labels64)(state64)
    state = TdlmState(*(t.float() for t in state64))
    energies, grads = kind(state, images64.float(), labels64.float())(state)
    torch.testing.assert_close(energies.double(), e_ref, rtol=1e-5, atol=0)
    for name, a, b in zip(TdlmState._fields, grads, g_ref):
        torch.testing.assert_close(a.double(), b, rtol=0, atol=1e-4 * b.abs().max().item(), msg=name)


@pytest.mark.parametrize("kind", [*ANALYTIC, AutogradForces])
def test_a_satisfied_layer_exerts_no_force_and_makes_no_nan(make_state, kind):
    """J_2 = 0 and S_2 = 0 make layer 2's residual exactly zero: E_2 = 0 with g = 0 there."""
    state, images, labels = make_state(depth=4, replicas=2, n_train=9, width=5, n_input=12)
    state.J_mid[0].zero_()
    state.S[1].zero_()
    energies, grads = kind(state, images, labels)(state)
    assert torch.all(energies[:, 1] == 0)
    e_ref, g_ref = AutogradForces(state, images, labels)(state)
    for name, a, b in zip(TdlmState._fields, grads, g_ref):
        assert torch.isfinite(a).all(), name
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12, msg=name)


@pytest.mark.parametrize("kind", ANALYTIC)
def test_energies_alone_match_the_energies_with_forces(make_state, kind):
    state, images, labels = make_state(depth=5, replicas=2, n_train=21, width=6, n_input=30)
    forces = kind(state, images, labels)
    energies_only, none = forces(state, need_forces=False)
    assert none is None
    torch.testing.assert_close(energies_only, forces(state)[0], rtol=0, atol=0)


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_forces_do_not_depend_on_the_thread_count(make_state, dtype):
    """Every sum runs in a fixed order, so 1 and 2 threads give the same bits."""
    state, _, labels = make_state(depth=6, replicas=5, n_train=203, width=9, n_input=50, dtype=dtype)
    images = sparse_images(203, 50, dtype)
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            energies, grads = NativeForces(state, images, labels)(state)
            results.append((energies.clone(), [g.clone() for g in grads]))
    finally:
        torch.set_num_threads(threads)
    (e1, g1), (e2, g2) = results
    assert torch.equal(e1, e2)
    assert all(torch.equal(a, b) for a, b in zip(g1, g2))


@needs_native
def test_native_forces_use_the_marked_pixels_only_for_sparse_two_valued_images(make_state):
    state, images, labels = make_state(depth=3, replicas=1, n_train=30, width=4, n_input=40)
    assert NativeForces(state, images, labels).first_layer_path == "GEMMs"  # +/-1 at random: half marked
    sparse = sparse_images(30, 40, torch.float64)
    assert NativeForces(state, sparse, labels).first_layer_path == "marked-pixel sums"
    marks = marked_images(sparse)
    rebuilt = marks.pixel_base.expand(30, -1).clone()
    for mu in range(30):
        pixels = marks.image_pixels[marks.image_offsets[mu]:marks.image_offsets[mu + 1]].long()
        rebuilt[mu, pixels] += marks.scale
    assert torch.equal(rebuilt, sparse)


@needs_native
def test_the_layer_kernel_names_a_bad_argument(make_state):
    state, images, labels = make_state(depth=3, replicas=2, n_train=10, width=4, n_input=12)
    forces = NativeForces(state, images, labels)
    with pytest.raises(RuntimeError, match="fields"):
        torch.ops.tdlm.layer_forces(state.S, state.J_mid, state.J_out, forces.labels_t, forces.fields[:-1],
                                    *forces.grads[0::2], forces.grads.J_out, forces.scratch, forces.norms, True)
    with pytest.raises(RuntimeError, match="J_out has dtype"):
        torch.ops.tdlm.layer_forces(state.S, state.J_mid, state.J_out.float(), forces.labels_t, forces.fields,
                                    forces.grads.S, forces.grads.J_mid, forces.grads.J_out, forces.scratch,
                                    forces.norms, True)

"""Observables of Appendix E against direct loop evaluations of the paper's sums."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdlm_lightning.physics import observables as obs
from tdlm_lightning.physics.feedforward import accuracy, forward
from tdlm_lightning.physics.hamiltonian import TdlmState

N_S, N_R, M, N = 3, 4, 5, 6
R = N_S * N_R
TOL = {torch.float64: 1e-12, torch.float32: 1e-5}


def _uniform(*shape: int, dtype: torch.dtype = torch.float64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(*shape, generator=g, dtype=torch.float64) - 1).to(dtype)


def _loop_auto(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(1/(N_l M)) sum_i sum_mu x^mu_i y^mu_i per replica (or sum_i sum_j for weights)."""
    R_, A, B = x.shape
    out = np.zeros(R_)
    for a in range(R_):
        for mu in range(A):
            for i in range(B):
                out[a] += x[a, mu, i] * y[a, mu, i]
    return out / (A * B)


def _loop_overlap(x: np.ndarray) -> np.ndarray:
    R_, A, B = x.shape
    out = np.zeros((R_, R_))
    for a in range(R_):
        for b in range(R_):
            for mu in range(A):
                for i in range(B):
                    out[a, b] += x[a, mu, i] * x[b, mu, i]
    return out / (A * B)


def _loop_within_pair_means(q: np.ndarray, n_s: int, n_r: int) -> np.ndarray:
    means = []
    for s in range(n_s):
        vals = [q[s * n_r + i, s * n_r + j] for i in range(n_r) for j in range(i + 1, n_r)]
        means.append(sum(vals) / len(vals))
    return np.array(means)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", [(R, M, N), (R, N, 2 * N)], ids=["spins", "weights"])
def test_auto_correlation_matches_loop(dtype, shape):
    x, x_ref = _uniform(*shape, dtype=dtype, seed=1), _uniform(*shape, dtype=dtype, seed=2)
    c = obs.auto_correlation(x, x_ref)
    assert c.dtype == dtype and c.shape == (R,)
    expected = _loop_auto(x.double().numpy(), x_ref.double().numpy())
    np.testing.assert_allclose(c.double().numpy(), expected, rtol=0, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", [(R, M, N), (R, N, 2 * N)], ids=["spins", "weights"])
def test_overlap_matrix_matches_loop(dtype, shape):
    x = _uniform(*shape, dtype=dtype, seed=3)
    q = obs.overlap_matrix(x)
    assert q.dtype == dtype and q.shape == (R, R)
    np.testing.assert_allclose(q.double().numpy(), _loop_overlap(x.double().numpy()), rtol=0, atol=TOL[dtype])


def test_overlap_matrix_blocked_path_matches_loop():
    # D spans several blocks plus a ragged tail, so the float64 block accumulation is exercised.
    D = 2 * obs._OVERLAP_BLOCK + 37
    x = _uniform(3, 1, D, seed=4)
    np.testing.assert_allclose(obs.overlap_matrix(x).numpy(), _loop_overlap(x.numpy()), rtol=0, atol=1e-12)


def test_overlap_matrix_float32_does_not_drift_with_D():
    # D = 2^20 positive terms (the worst case: no cancellation). A single float32 GEMM drifts by
    # ~1e-5 relative here; with blocks of 4096 summed in float64 the error is the final float32
    # rounding (<= 6e-8) plus the block sums' own error (~eps*sqrt(4096)/sqrt(256) ~ 1.4e-7),
    # so 1e-6 has a ~5x margin and still catches an unblocked float32 sum.
    x = torch.rand(2, 2**20, generator=torch.Generator().manual_seed(5))
    exact = (x.double() @ x.double().T) / x.shape[1]
    rel = ((obs.overlap_matrix(x).double() - exact) / exact).abs().max().item()
    assert rel < 1e-6


def test_identical_replicas_give_mean_square_everywhere():
    one = _uniform(1, M, N, seed=6)
    x = one.repeat_interleave(R, dim=0)
    mean_square = (one**2).mean().item()
    np.testing.assert_allclose(obs.overlap_matrix(x).numpy(), mean_square, rtol=0, atol=1e-12)
    np.testing.assert_allclose(obs.auto_correlation(x, x).numpy(), mean_square, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_mean_square_is_the_overlap_diagonal(dtype):
    x = _uniform(R, N, M, dtype=dtype, seed=16)
    s2 = obs.mean_square(x)
    assert s2.dtype == dtype and s2.shape == (R,)
    np.testing.assert_allclose(s2.double().numpy(), np.diag(_loop_overlap(x.double().numpy())), rtol=0,
                               atol=TOL[dtype])


def test_normalised_overlap_is_one_for_identical_replicas_of_any_size():
    one = _uniform(1, M, N, seed=17)
    scale = torch.linspace(0.1, 1.0, R, dtype=torch.float64)[:, None, None]  # shrunk copies of one state
    for x in (one.repeat_interleave(R, dim=0), scale * one):
        q = obs.normalised_overlap(obs.overlap_matrix(x))
        np.testing.assert_allclose(q.numpy(), 1.0, rtol=0, atol=1e-12)
        mean, _, per_sample = obs.within_sample_pair_mean(q, N_S, N_R)
        assert mean.item() == pytest.approx(1.0, abs=1e-12) and per_sample.shape == (N_S,)


def test_normalised_overlap_matches_hand_computation():
    # Three replicas of D = 2 elements: x_a = (0.8, 0), x_b = (0.4, 0.4), x_c = (0, -0.6).
    # q_ab = 0.32/2, q_aa = 0.64/2, q_bb = 0.32/2: q_ab / sqrt(q_aa q_bb) = 0.32 / sqrt(0.64 * 0.32)
    # = 1/sqrt(2) (the cosine of 45 degrees); q_bc = -0.24/2, q_cc = 0.36/2: -1/sqrt(2); q_ac = 0.
    x = torch.tensor([[0.8, 0.0], [0.4, 0.4], [0.0, -0.6]], dtype=torch.float64)
    h = 1 / math.sqrt(2)
    expected = np.array([[1, h, 0], [h, 1, -h], [0, -h, 1]])
    np.testing.assert_allclose(obs.normalised_overlap(obs.overlap_matrix(x)).numpy(), expected, rtol=0, atol=1e-12)
    # The pair mean within one sample of three replicas: (h + 0 - h) / 3.
    mean = obs.within_sample_pair_mean(obs.normalised_overlap(obs.overlap_matrix(x)), 1, 3)[0]
    assert mean.item() == pytest.approx(0.0, abs=1e-12)
    # A stack of layers [2, R, R], float32 in and out, bounded by 1 (Cauchy-Schwarz).
    layers = torch.stack([obs.overlap_matrix(_uniform(R, M, N, dtype=torch.float32, seed=s)) for s in (18, 19)])
    q = obs.normalised_overlap(layers)
    assert q.dtype == torch.float32 and q.shape == (2, R, R)
    assert q.abs().max().item() <= 1 + 1e-6
    zero = obs.normalised_overlap(obs.overlap_matrix(torch.zeros(2, 3, dtype=torch.float64)))
    assert torch.isnan(zero).all()  # no direction for an all-zero replica
    with pytest.raises(ValueError, match="overlap"):
        obs.normalised_overlap(torch.zeros(3, 2))


def test_independent_uniform_replicas_have_zero_overlap():
    # q^{ab} for independent U(-1,1) replicas is a mean of D products with mean 0 and variance
    # E[x^2]^2 = 1/9, so its std is 1/(3 sqrt(D)). The 190 pairs are pairwise uncorrelated
    # (Cov(q_ab, q_ac) = E[x_a^2 x_b x_c]/D = 0): none should exceed 5 std (P ~ 1e-4 for all
    # 190 together), and their empirical std should match 1/(3 sqrt(D)) within 20% (4 sigma of
    # a sample std from 190 values, relative error 1/sqrt(2*190) = 5%).
    n_rep, D1, D2 = 20, 50, 40
    q = obs.overlap_matrix(_uniform(n_rep, D1, D2, seed=7)).numpy()
    off = q[np.triu_indices(n_rep, k=1)]
    sigma = 1 / (3 * math.sqrt(D1 * D2))
    assert np.abs(off).max() < 5 * sigma
    assert abs(off.std() / sigma - 1) < 0.2
    # The diagonal is <x^2> = 1/3 with std sqrt((1/5 - 1/9)/D): all within 5 std.
    assert np.abs(np.diag(q) - 1 / 3).max() < 5 * math.sqrt((1 / 5 - 1 / 9) / (D1 * D2))


def test_sample_of_replica_is_replica_major():
    samples = _uniform(N_S, M, N, seed=8)
    replicas = samples.repeat_interleave(N_R, dim=0)
    index = obs.sample_of_replica(N_S, N_R)
    assert index.dtype == torch.int64 and index.shape == (R,)
    assert torch.equal(replicas, samples[index])


def test_within_and_cross_pairs_split_the_upper_triangle():
    # Entry (a, b) encodes its own indices, so every returned value names its pair.
    code = torch.arange(R * R, dtype=torch.float64).reshape(R, R)
    within = obs.within_sample_pairs(code, N_S, N_R).long().tolist()
    cross = obs.cross_sample_pairs(code, N_S, N_R).long().tolist()
    assert len(within) == N_S * N_R * (N_R - 1) // 2
    assert len(cross) == N_R**2 * N_S * (N_S - 1) // 2
    pairs_within = {(v // R, v % R) for v in within}
    pairs_cross = {(v // R, v % R) for v in cross}
    upper = {(a, b) for a in range(R) for b in range(a + 1, R)}
    assert pairs_within == {(a, b) for a, b in upper if a // N_R == b // N_R}
    assert pairs_cross == {(a, b) for a, b in upper if a // N_R != b // N_R}
    assert len(within) == len(pairs_within) and len(cross) == len(pairs_cross)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_within_sample_pair_mean_matches_loop(dtype):
    q = obs.overlap_matrix(_uniform(R, M, N, dtype=dtype, seed=9))
    mean, sem, per_sample = obs.within_sample_pair_mean(q, N_S, N_R)
    expected = _loop_within_pair_means(q.double().numpy(), N_S, N_R)
    np.testing.assert_allclose(per_sample.double().numpy(), expected, rtol=0, atol=TOL[dtype])
    assert mean.item() == pytest.approx(expected.mean(), abs=TOL[dtype])
    assert sem.item() == pytest.approx(expected.std(ddof=1) / math.sqrt(N_S), abs=TOL[dtype])


def test_sem_is_nan_for_one_sample():
    q = obs.overlap_matrix(_uniform(N_R, M, N, seed=10))
    mean, sem, per_sample = obs.within_sample_pair_mean(q, 1, N_R)
    assert per_sample.shape == (1,) and mean.item() == per_sample.item()
    assert math.isnan(sem.item())
    assert math.isnan(obs.mean_and_sem(torch.tensor([0.3]))[1].item())


def test_sample_means_then_mean_and_sem():
    per_replica = torch.arange(R, dtype=torch.float64)
    means = obs.sample_means(per_replica, N_S, N_R)
    np.testing.assert_array_equal(means.numpy(), [s * N_R + (N_R - 1) / 2 for s in range(N_S)])
    mean, sem = obs.mean_and_sem(means)
    assert mean.item() == pytest.approx(means.numpy().mean())
    assert sem.item() == pytest.approx(means.numpy().std(ddof=1) / math.sqrt(N_S))


def test_global_average_is_plain_mean_over_layers():
    layers = [_uniform(R, seed=s) for s in range(4)]
    expected = [sum(layer[a].item() for layer in layers) / 4 for a in range(R)]
    np.testing.assert_allclose(obs.global_average(layers).numpy(), expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(obs.global_average(torch.stack(layers, -1)).numpy(), obs.global_average(layers).numpy())


def _loop_sign_network(images: np.ndarray, J: list[np.ndarray]) -> list[np.ndarray]:
    out = []
    for a in range(J[0].shape[0]):
        prev, reps = images, []
        for Jl in J[:-1]:
            n_out, n_in = Jl.shape[1:]
            S = np.empty((images.shape[0], n_out))
            for mu in range(images.shape[0]):
                for i in range(n_out):
                    h = sum(Jl[a, i, j] * prev[mu, j] for j in range(n_in)) / math.sqrt(n_in)
                    S[mu, i] = 1.0 if h >= 0 else -1.0
            reps.append(S)
            prev = S
        out.append(reps)
    return [np.stack([out[a][l] for a in range(len(out))]) for l in range(len(J) - 1)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sign_network_representations_match_loop(dtype):
    n0, m_test, n_rep = 7, 5, 3
    images = torch.where(_uniform(m_test, n0, seed=11) >= 0, 1.0, -1.0).to(torch.float64)
    J = [_uniform(n_rep, N, n0, dtype=dtype, seed=12), _uniform(n_rep, N, N, dtype=dtype, seed=13),
         _uniform(n_rep, 2, N, dtype=dtype, seed=14)]
    J[0][0, 0] = 0.0  # a zero local field: sgn(0) must give +1
    state = TdlmState(torch.zeros(2, n_rep, 1, N, dtype=dtype), J[0], J[1].unsqueeze(0), J[2])
    reps, field = forward(state, images.to(dtype), "sign")
    expected = _loop_sign_network(images.numpy(), [w.double().numpy() for w in J])
    assert len(reps) == 2
    assert reps[0][0, :, 0].eq(1).all()
    for got, want in zip(reps, expected):
        assert got.dtype == dtype and got.shape == want.shape
        assert set(got.unique().tolist()) <= {-1.0, 1.0}
        np.testing.assert_array_equal(got.double().numpy(), want)
    # The prediction uses the output field of the last hidden representation.
    torch.testing.assert_close(field, reps[-1] @ J[2].transpose(1, 2))


def test_per_layer_activations_switch_at_the_given_layer():
    images = torch.where(_uniform(6, 7, seed=31) >= 0, 1.0, -1.0).double()
    J = [_uniform(2, 3, 7, seed=32), _uniform(2, 2, 3, 3, seed=33), _uniform(2, 2, 3, seed=34)]
    state = TdlmState(torch.zeros(3, 2, 6, 3, dtype=torch.float64), J[0], J[1], J[2])
    hidden, field = forward(state, images, ["tanh", "tanh", "sign"])
    tanh_hidden, _ = forward(state, images, "tanh")
    for got, want in zip(hidden[:2], tanh_hidden[:2]):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    expected_sign = torch.where(hidden[1] @ J[1][1].transpose(1, 2) >= 0, 1.0, -1.0).double()
    torch.testing.assert_close(hidden[2], expected_sign, rtol=0, atol=0)
    torch.testing.assert_close(field, hidden[2] @ J[2].transpose(1, 2), rtol=0, atol=0)
    with pytest.raises(ValueError, match="one name per hidden layer"):
        forward(state, images, ["tanh", "sign"])
    with pytest.raises(ValueError, match="activation must be one of"):
        forward(state, images, ["tanh", "relu", "sign"])


def test_accuracy_counts_argmax_of_the_output_field():
    images = torch.where(_uniform(6, 7, seed=21) >= 0, 1.0, -1.0).double()
    labels = torch.tensor([[1.0, -1.0], [-1.0, 1.0]] * 3, dtype=torch.float64)
    state = TdlmState(torch.zeros(1, 2, 6, 3), _uniform(2, 3, 7, seed=22), torch.zeros(0, 2, 3, 3, dtype=torch.float64),
                      _uniform(2, 2, 3, seed=23))
    for activation in ("sign", "tanh"):
        _, field = forward(state, images, activation)
        expected = (field.argmax(-1) == labels.argmax(-1)).float().mean(-1)
        torch.testing.assert_close(accuracy(state, images, labels, activation), expected)


def test_bad_input_raises_naming_argument():
    q = torch.zeros(R, R)
    with pytest.raises(ValueError, match="n_replicas"):
        obs.within_sample_pair_mean(torch.zeros(N_S, N_S), N_S, 1)
    with pytest.raises(ValueError, match="overlap"):
        obs.within_sample_pairs(q, N_S, N_R + 1)
    with pytest.raises(ValueError, match="n_samples"):
        obs.cross_sample_pairs(q, 0, N_R)
    with pytest.raises(ValueError, match="x_ref"):
        obs.auto_correlation(torch.zeros(R, 2), torch.zeros(R, 3))
    with pytest.raises(ValueError, match="per_sample"):
        obs.mean_and_sem(torch.zeros(0))
    with pytest.raises(ValueError, match="per_replica"):
        obs.sample_means(torch.zeros(R + 1), N_S, N_R)
    with pytest.raises(ValueError, match="per_layer"):
        obs.global_average(torch.zeros(R, 0))


def test_local_fields_match_loop():
    """h_l = J_l S_{l-1} on the training images, S_0 = images, for the hidden layers 1..L-1."""
    depth, n_input, n_out = 4, 7, 2
    state = TdlmState(_uniform(depth - 1, R, N, M, seed=20), _uniform(R, N, n_input, seed=21),
                      _uniform(depth - 2, R, N, N, seed=22), _uniform(R, n_out, N, seed=23))
    images = torch.where(_uniform(M, n_input, seed=24) > 0, 1.0, -1.0).double()
    fields = obs.local_fields(state, images)
    assert len(fields) == depth - 1
    J = [state.J_in.numpy(), *state.J_mid.numpy(), state.J_out.numpy()]
    for r in range(R):
        x = images.numpy().T  # [N_0, M]
        for l, h in enumerate(fields, start=1):
            expected = np.array([[sum(J[l - 1][r, i, k] * x[k, mu] for k in range(x.shape[0])) for mu in range(M)]
                                 for i in range(N)])
            np.testing.assert_allclose(h[r].numpy(), expected, rtol=1e-12, atol=1e-12)
            x = state.S[l - 1, r].numpy()


def test_small_share_counts_strictly_below_the_cut():
    x = torch.tensor([[-0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.3, 0.9], [0.01] * 8], dtype=torch.float64)
    np.testing.assert_array_equal(obs.small_share(x, 0.1).numpy(), [3 / 8, 1.0])
    with pytest.raises(ValueError, match="cut"):
        obs.small_share(x, 0.0)
    with pytest.raises(ValueError, match="x must be"):
        obs.small_share(torch.zeros(3), 0.1)


def test_value_histogram_of_uniform_spins_is_flat():
    """U(-1, 1) values: P(S) = 1/2 on [-1, 1]. 10 bins of ~1e4 counts each: every bin within 5 std
    (sqrt(1e4) = 100 counts, 5%) of the flat value."""
    x = _uniform(R, 100, 100, seed=25)
    counts = obs.value_histogram(x, 10)
    assert counts.dtype == torch.float64 and counts.sum() == x.numel()
    density = counts / (counts.sum() * 0.2)
    np.testing.assert_allclose(density.numpy(), 0.5, rtol=0.05)
    assert obs.value_histogram(torch.tensor([1.5, -2.0, 0.0]), 4).sum() == 1  # outside [-1, 1]: not counted
    with pytest.raises(ValueError, match="bins"):
        obs.value_histogram(x, 0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    x = _uniform(R, M, N, dtype=torch.float32, seed=15)
    xc = x.cuda()
    torch.testing.assert_close(obs.overlap_matrix(xc).cpu(), obs.overlap_matrix(x), rtol=0, atol=1e-6)
    torch.testing.assert_close(obs.auto_correlation(xc, xc.flip(0)).cpu(), obs.auto_correlation(x, x.flip(0)))
    within = obs.within_sample_pairs(obs.overlap_matrix(xc), N_S, N_R)
    assert within.is_cuda and within.shape == (N_S * N_R * (N_R - 1) // 2,)

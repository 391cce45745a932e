"""Correlation functions of Appendix E as plain functions on torch tensors.

Layout: R = N_s * N_r replicas, replica-major by sample (replica a belongs to sample
a // N_r, see `sample_of_replica`). A layer's spins are [R, N, M], its weights [R, N_l, N_{l-1}];
every function below takes one layer (any trailing shape) unless it says otherwise. Next to the
correlations: the machine's local fields (`local_fields`), the share of small values
(`small_share`) and a histogram of values (`value_histogram`, P(S_l)).

The definitions are the paper's, without self-normalisation: every correlation is a plain
mean of products over the D non-replica elements, (1/D) sum_k x_k y_k, so c_l(0, t_w) is the
mean square <S^2> of the t_w snapshot, not 1. `mean_square` and `normalised_overlap` give the
size of the spins and the size-free overlap, which tell a collapsed layer from a liquid one. Global quantities (c, C, q, Q) are the plain mean
over layers (`global_average`): hidden layers 1..L-1 for spins, layers 1..L for weights.

Sums over D are accumulated in float64 whatever the input dtype (D = M*N reaches ~1e5, where
a float32 running sum would lose ~sqrt(D) ulps), and results come back in the input dtype.
No function synchronises with the host.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from tdlm_lightning.physics.state import TdlmState

# Elements per partial matrix product in `overlap_matrix`: each block is summed in the input
# dtype by the BLAS (relative rounding ~ eps * sqrt(block) ~ 4e-6 in float32), and the blocks
# are added in float64, so the error does not grow with D.
_OVERLAP_BLOCK = 4096


def _check_layout(n_samples: int, n_replicas: int) -> None:
    for name, value in (("n_samples", n_samples), ("n_replicas", n_replicas)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")


def _check_overlap(overlap: Tensor, n_samples: int, n_replicas: int) -> None:
    _check_layout(n_samples, n_replicas)
    R = n_samples * n_replicas
    if overlap.shape != (R, R):
        raise ValueError(
            f"overlap must have shape [R, R] with R = n_samples * n_replicas = {R}, "
            f"got {tuple(overlap.shape)}"
        )


def sample_of_replica(n_samples: int, n_replicas: int, device: torch.device | str | None = None) -> Tensor:
    """Sample index of every replica, [R] int64: replica a = sample * n_replicas + r."""
    _check_layout(n_samples, n_replicas)
    return torch.arange(n_samples, device=device).repeat_interleave(n_replicas)


def auto_correlation(x: Tensor, x_ref: Tensor) -> Tensor:
    """Per-replica auto-correlation (1/D) sum_k x_k x_ref_k over the non-replica elements, [R].

    With x = S_l(t + t_w) and x_ref = S_l(t_w) this is c_l(t, t_w); with weights it is C_l.
    """
    if x.shape != x_ref.shape:
        raise ValueError(f"x and x_ref must have the same shape, got {tuple(x.shape)} and {tuple(x_ref.shape)}")
    if x.dim() < 2:
        raise ValueError(f"x must be [R, ...] with at least one non-replica dimension, got {tuple(x.shape)}")
    products = (x * x_ref).reshape(x.shape[0], -1)
    return products.sum(dim=1, dtype=torch.float64).div_(products.shape[1]).to(x.dtype)


def teacher_student_overlap(student: Tensor, teacher: Tensor) -> Tensor:
    """Per-replica teacher-student overlap R_l = (1/D) sum_k x_k x_teacher_k, [R].

    With the weights J_l [R, N_l, N_{l-1}] of a student and its teacher's J_l (one system, any
    shape that broadcasts to the student's) this is R_l = (1/(N_l N_{l-1})) sum J^student J^teacher;
    with the hidden spins S_l and the teacher's internal representations of the same inputs it is
    R_l's S counterpart. A student equal to its teacher has R_l = <J_l^2> of the teacher.
    """
    return auto_correlation(student, teacher.expand_as(student))


def mean_square(x: Tensor) -> Tensor:
    """Per-replica mean square (1/D) sum_k x_k^2, [R]: <S_l^2>, the diagonal q_l^{aa} of the overlaps.

    A layer whose mean square is small has small overlaps whatever its dynamics, since
    |q_l^{ab}| <= sqrt(q_l^{aa} q_l^{bb}); this is what tells a collapsed layer from a liquid one.
    """
    return auto_correlation(x, x)


def local_fields(state: TdlmState, images: Tensor) -> list[Tensor]:
    """The machine's local fields h_l = J_l S_{l-1} of the hidden layers l = 1..L-1 on the training
    images (S_0 = images [M, N_0]), each [R, N, M]: the argument of tanh that S_l is asked to follow.

    Where |h_l| is small, tanh is linear and S_l ~ h_l: a layer with many small fields is one whose
    spins are small because their inputs are, and one a sign network cannot binarise.
    """
    spins = [images.T.expand(state.J_in.shape[0], -1, -1), *state.spin_layers()]
    return [torch.bmm(J, x) for J, x in zip(state.weight_layers()[:-1], spins[:-1])]


def small_share(x: Tensor, cut: float) -> Tensor:
    """Per-replica share of the non-replica elements with |x| < cut, [R] (in x's dtype)."""
    if x.dim() < 2:
        raise ValueError(f"x must be [R, ...] with at least one non-replica dimension, got {tuple(x.shape)}")
    if not cut > 0:
        raise ValueError(f"cut must be > 0, got {cut}")
    return (x.abs() < cut).reshape(x.shape[0], -1).to(x.dtype).mean(dim=1)


def value_histogram(x: Tensor, bins: int, low: float = -1.0, high: float = 1.0) -> Tensor:
    """Counts of every element of x in `bins` equal bins over [low, high], [bins] float64 (P(S_l)
    once divided by the total and the bin width); values outside are not counted."""
    if bins < 1 or not high > low:
        raise ValueError(f"need bins >= 1 and high > low, got bins={bins}, [{low}, {high}]")
    return torch.histc(x.detach().double().flatten(), bins=bins, min=low, max=high)


def overlap_matrix(x: Tensor) -> Tensor:
    """Replica overlaps (1/D) x_a . x_b for all pairs, [R, R]: q_l^{ab} for spins, Q_l^{ab} for weights.

    One matrix product per block of `_OVERLAP_BLOCK` elements in the input dtype, blocks summed
    in float64 (see the module docstring); the diagonal is the mean square of each replica.
    Under torch.set_float32_matmul_precision("high") CUDA rounds float32 blocks to TF32; that
    rounding is unbiased, so overlaps move only by a random ~1e-4 / sqrt(D).
    """
    if x.dim() < 2:
        raise ValueError(f"x must be [R, ...] with at least one non-replica dimension, got {tuple(x.shape)}")
    flat = x.reshape(x.shape[0], -1)
    total = torch.zeros(flat.shape[0], flat.shape[0], dtype=torch.float64, device=x.device)
    for block in flat.split(_OVERLAP_BLOCK, dim=1):
        total += block @ block.T
    return total.div_(flat.shape[1]).to(x.dtype)


def normalised_overlap(overlap: Tensor) -> Tensor:
    """The self-normalised overlaps q^{ab} / sqrt(q^{aa} q^{bb}) of an [..., R, R] overlap matrix.

    The cosine of the angle between replicas a and b: 1 for identical replicas, |value| <= 1,
    and blind to the size of the spins (NaN where a replica is exactly zero). Computed in
    float64, returned in the input dtype.
    """
    if overlap.dim() < 2 or overlap.shape[-1] != overlap.shape[-2]:
        raise ValueError(f"overlap must be a square [..., R, R] matrix, got shape {tuple(overlap.shape)}")
    q = overlap.double()
    norm = q.diagonal(dim1=-2, dim2=-1).sqrt()
    scale = norm.unsqueeze(-1) * norm.unsqueeze(-2)
    return torch.where(scale > 0, q / scale, torch.full_like(q, float("nan"))).to(overlap.dtype)


def within_sample_pairs(overlap: Tensor, n_samples: int, n_replicas: int) -> Tensor:
    """The a < b overlaps of replicas of the same sample, [N_s * N_r (N_r - 1) / 2].

    Ordered sample by sample, then (a, b) row-major inside the sample's block.
    """
    _check_overlap(overlap, n_samples, n_replicas)
    a, b = torch.triu_indices(n_replicas, n_replicas, offset=1, device=overlap.device)
    offset = (torch.arange(n_samples, device=overlap.device) * n_replicas)[:, None]
    return overlap[(offset + a).flatten(), (offset + b).flatten()]


def cross_sample_pairs(overlap: Tensor, n_samples: int, n_replicas: int) -> Tensor:
    """The a < b overlaps of replicas of different samples, [N_r^2 N_s (N_s - 1) / 2].

    These make the left (different-solid) peak of P(Q_l^{ab}); ordered by sample pair s < s',
    then (a, b) row-major inside the block of that pair.
    """
    _check_overlap(overlap, n_samples, n_replicas)
    s, s_prime = torch.triu_indices(n_samples, n_samples, offset=1, device=overlap.device)
    r = torch.arange(n_replicas, device=overlap.device)
    a = s[:, None, None] * n_replicas + r[None, :, None]
    b = s_prime[:, None, None] * n_replicas + r[None, None, :]
    a, b = torch.broadcast_tensors(a, b)
    return overlap[a.flatten(), b.flatten()]


def mean_and_sem(per_sample: Tensor) -> tuple[Tensor, Tensor]:
    """Mean over independent samples (dim 0) and its standard error std(ddof=1) / sqrt(N_s).

    Samples are the independent units: average replicas within a sample first
    (`sample_means`, `within_sample_pair_mean`), then call this. Trailing dimensions (e.g.
    layers) are kept. With N_s == 1 the standard error is undefined and returned as NaN.
    """
    if per_sample.dim() == 0 or per_sample.shape[0] == 0:
        raise ValueError(f"per_sample must be a non-empty [N_s, ...] tensor, got shape {tuple(per_sample.shape)}")
    mean = per_sample.mean(dim=0)
    n = per_sample.shape[0]
    if n == 1:
        return mean, torch.full_like(mean, float("nan"))
    return mean, per_sample.std(dim=0, correction=1) / n**0.5


def sample_means(per_replica: Tensor, n_samples: int, n_replicas: int) -> Tensor:
    """Mean of a per-replica quantity [R, ...] over the replicas of each sample, [N_s, ...].

    For c_l, C_l after the spawn: all N_r replicas of a sample (each correlated with the shared
    t_w snapshot), then `mean_and_sem` over samples. Before the spawn pass n_replicas = 1.
    """
    _check_layout(n_samples, n_replicas)
    if per_replica.dim() == 0 or per_replica.shape[0] != n_samples * n_replicas:
        raise ValueError(
            f"per_replica must have shape [{n_samples * n_replicas}, ...] (n_samples * n_replicas), "
            f"got {tuple(per_replica.shape)}"
        )
    return per_replica.reshape(n_samples, n_replicas, *per_replica.shape[1:]).mean(dim=1)


def within_sample_pair_mean(overlap: Tensor, n_samples: int, n_replicas: int) -> tuple[Tensor, Tensor, Tensor]:
    """q_l (or Q_l): the a < b overlap averaged within each sample, then over samples.

    Returns (mean, sem, per_sample [N_s]); sem is NaN when N_s == 1 (see `mean_and_sem`).
    Needs n_replicas >= 2, since a sample with one replica has no pair.
    """
    _check_layout(n_samples, n_replicas)
    if n_replicas < 2:
        raise ValueError(f"n_replicas must be >= 2 to form replica pairs, got {n_replicas}")
    per_sample = within_sample_pairs(overlap, n_samples, n_replicas).reshape(n_samples, -1).mean(dim=1)
    mean, sem = mean_and_sem(per_sample)
    return mean, sem, per_sample


def global_average(per_layer: Tensor | Sequence[Tensor]) -> Tensor:
    """Plain mean over layers: the last dimension of a tensor, or across equal-shape tensors.

    This is how c, C, q, Q follow from c_l, C_l, q_l, Q_l (and q^{ab} from q_l^{ab}); pass
    hidden layers 1..L-1 for spins and layers 1..L for weights.
    """
    stacked = per_layer if isinstance(per_layer, Tensor) else torch.stack(list(per_layer), dim=-1)
    if stacked.dim() == 0 or stacked.shape[-1] == 0:
        raise ValueError(f"per_layer must have a non-empty layer dimension, got shape {tuple(stacked.shape)}")
    return stacked.mean(dim=-1)

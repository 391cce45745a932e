"""Structure of the design space from replica overlaps Q_l^{ab} (Appendix F, Fig. 4, Figs. S7-S9).

- `cluster_overlap_matrix`: complete-linkage clustering on d_ab = 1 - Q_ab, the matrix sorted
  by the dendrogram's leaf order (Fig. 4b,c,e,f).
- `pq_split`, `overlap_histogram`: P(Q_l^{ab}) split into same-sample pairs (the right peak of a
  solid layer: one solid) and different-sample pairs (the left peak: different solids).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.cluster import hierarchy
from scipy.spatial.distance import squareform

from tdlm_lightning.physics.observables import cross_sample_pairs, within_sample_pairs

# Q_ab <= sqrt(Q_aa Q_bb) < 1 for variables in (-1, 1), so d_ab = 1 - Q_ab >= 0 exactly; only
# rounding (Q computed in float32 for two replicas that are still identical, e.g. right after the
# spawn) can push Q_ab above 1, by a few ulps. Larger excesses mean the input is not an overlap.
_ROUNDING_TOLERANCE = 1e-5


def _check_square(Q: np.ndarray) -> np.ndarray:
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[0] != Q.shape[1] or Q.shape[0] < 2:
        raise ValueError(f"Q must be a square [R, R] matrix with R >= 2, got shape {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise ValueError("Q must be finite")
    return Q


def cluster_overlap_matrix(Q: np.ndarray) -> dict[str, np.ndarray]:
    """Complete-linkage clustering of replicas with distance d_ab = 1 - Q_ab (Appendix F).

    Returns order [R] (leaf order, left to right, as scipy's dendrogram draws it), linkage
    (scipy's [R-1, 4] matrix; column 2 holds the merge heights D^{AB} = max d_ab) and
    sorted_matrix = Q[order][:, order]. The diagonal distance is set to 0 and rounding-level
    negative distances are clipped to 0 (see `_ROUNDING_TOLERANCE`); Q must be symmetric.
    """
    Q = _check_square(Q)
    if not np.allclose(Q, Q.T, rtol=0, atol=_ROUNDING_TOLERANCE):
        raise ValueError("Q must be symmetric (an overlap matrix)")
    off_diagonal = ~np.eye(Q.shape[0], dtype=bool)
    if np.any(Q[off_diagonal] > 1 + _ROUNDING_TOLERANCE):
        raise ValueError(f"Q has off-diagonal entries above 1 (max {Q[off_diagonal].max()}): not an overlap of (-1, 1) variables")
    distance = np.clip(1 - Q, 0, None)
    np.fill_diagonal(distance, 0)
    linkage = hierarchy.linkage(squareform(distance, checks=False), method="complete")
    order = hierarchy.leaves_list(linkage)
    return {"order": order, "linkage": linkage, "sorted_matrix": Q[np.ix_(order, order)]}


def pq_split(Q: np.ndarray, n_samples: int, n_replicas: int) -> tuple[np.ndarray, np.ndarray]:
    """(within, cross): the a < b overlaps of same-sample and of different-sample replica pairs."""
    Q_t = torch.as_tensor(_check_square(Q))
    within = within_sample_pairs(Q_t, n_samples, n_replicas).numpy()
    cross = cross_sample_pairs(Q_t, n_samples, n_replicas).numpy()
    return within, cross


def overlap_histogram(
    values: np.ndarray, bins: int | np.ndarray = 50, value_range: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(density, edges) of P(Q): a histogram normalised to unit area (numpy's density=True).

    bins and value_range are numpy's bins and range; pass edges to compare distributions.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"values must be a non-empty 1-D array, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError("values must be finite")
    return np.histogram(values, bins=bins, range=value_range, density=True)

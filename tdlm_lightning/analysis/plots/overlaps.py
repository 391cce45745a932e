"""The overlap structure drawn on given axes in the style of Fig. 4: the clustered Q_l^{ab}
matrix with its tree, and P(Q_l^{ab}) split by sample pairs (`analysis.overlap_structure`)."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.image import AxesImage
from scipy.cluster import hierarchy

from tdlm_lightning.analysis.overlap_structure import cluster_overlap_matrix, overlap_histogram


def plot_clustered_overlap(Q: np.ndarray, ax_matrix: Axes, ax_dendrogram: Axes, title: str = "") -> AxesImage:
    """Draw the clustered overlap matrix with its complete-linkage tree to its left (Fig. 4b,e).

    Row k of the image and leaf k of the tree are the same replica (order[k]), from the top.
    Returns the image, for a colour bar.
    """
    clustered = cluster_overlap_matrix(Q)
    R = clustered["order"].size
    hierarchy.dendrogram(
        clustered["linkage"], orientation="left", no_labels=True, color_threshold=0, ax=ax_dendrogram,
        above_threshold_color="k",
    )
    # scipy puts leaf k at y = 10 k + 5 from the bottom; flip so that leaf 0 is on top, like row 0.
    ax_dendrogram.set_ylim(10 * R, 0)
    ax_dendrogram.set_axis_off()
    image = ax_matrix.imshow(clustered["sorted_matrix"], cmap="viridis", interpolation="nearest")
    ax_matrix.set_xticks([])
    ax_matrix.set_yticks([])
    ax_matrix.set_title(title)
    return image


def plot_pq(within: np.ndarray, cross: np.ndarray, ax: Axes, bins: int = 50) -> Axes:
    """P(Q_l^{ab}) over all a < b pairs, and its same-sample and different-sample parts (Fig. 4a,d).

    The parts are weighted by their share of the pairs, so they add up to the total; the
    self-overlaps Q_aa are left out (they are mean squares, not overlaps between machines).
    """
    parts = {"same sample": np.asarray(within, dtype=float), "different samples": np.asarray(cross, dtype=float)}
    total = np.concatenate(list(parts.values()))
    density, edges = overlap_histogram(total, bins=bins)
    ax.stairs(density, edges, color="k", label=f"all pairs ({total.size})")
    for label, values in parts.items():
        if values.size:
            part, _ = overlap_histogram(values, bins=edges)
            ax.stairs(part * values.size / total.size, edges, label=f"{label} ({values.size})")
    ax.set_xlabel(r"$Q_l^{ab}$")
    ax.set_ylabel(r"$P(Q_l^{ab})$")
    ax.legend()
    return ax

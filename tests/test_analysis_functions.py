"""Relaxation times, the xi_s fit and complete-linkage clustering."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from scipy import stats
from scipy.cluster import hierarchy

from tdlm_lightning.analysis.overlap_structure import cluster_overlap_matrix, overlap_histogram, pq_split
from tdlm_lightning.analysis.phases import fit_xi_vs_ln_alpha
from tdlm_lightning.analysis.plots.overlaps import plot_clustered_overlap, plot_pq
from tdlm_lightning.analysis.relaxation import relaxation_time, relaxation_times

PPD = 10  # measurement points per decade
H = math.log(10) / PPD  # grid spacing in ln t
T_GRID = 10 ** np.arange(-2, 6 + 1e-9, 1 / PPD)


# --- relaxation times -------------------------------------------------------------------------


def test_relaxation_time_recovers_tau_of_exponential_to_third_order():
    # At threshold 1/e the crossing of exp(-t/tau) is the inflection point of c(ln t): the
    # secant's error is a b (b - a) / 6 for distances a, b to the bracketing points, at most
    # h^3 / (36 sqrt 3) = 2.0e-4 here. Higher orders add ~h relative (5%), hence the 1.1; the
    # worst case over 50 grid offsets must also reach half the bound (it is tight, and linear
    # interpolation in t instead of ln t would be 30x worse).
    bound = H**3 / (36 * math.sqrt(3))
    errors = []
    for offset in np.linspace(0, 1, 50, endpoint=False):
        tau = 37.0 * 10 ** (offset / PPD)
        errors.append(abs(relaxation_time(T_GRID, np.exp(-T_GRID / tau)) / tau - 1))
    assert max(errors) <= 1.1 * bound
    assert max(errors) >= 0.5 * bound


def test_relaxation_time_other_threshold_second_order():
    # At c = 1/2 (t = tau ln 2) c(ln t) is curved: error <= |c''/(2c')| h^2/4 = (1 - ln 2)/2 h^2/4.
    bound = (1 - math.log(2)) / 2 * H**2 / 4
    errors = []
    for offset in np.linspace(0, 1, 50, endpoint=False):
        tau = 37.0 * 10 ** (offset / PPD)
        errors.append(abs(relaxation_time(T_GRID, np.exp(-T_GRID / tau), 0.5) / (tau * math.log(2)) - 1))
    assert 0.5 * bound <= max(errors) <= 1.1 * bound


def test_relaxation_time_is_nan_without_a_bracketed_crossing():
    t = np.array([1.0, 10.0, 100.0])
    assert math.isnan(relaxation_time(t, np.exp(-t / 1e4)))  # relaxes after t[-1]: no extrapolation
    assert math.isnan(relaxation_time(t, np.exp(-t / 0.1)))  # crossed before t[0]
    assert math.isnan(relaxation_time(t, np.full(3, np.nan)))
    assert relaxation_time(t, np.array([1 / math.e, 0.1, 0.0])) == 1.0  # exactly at threshold at t[0]


def test_relaxation_time_skips_nan_and_keeps_first_crossing():
    t = np.array([1.0, 10.0, 100.0, 1000.0])
    # c[1] missing: the crossing is bracketed by t = 1 (c = 0.6) and t = 100 (c = 0.2).
    expected = math.exp(math.log(100) * (0.6 - 1 / math.e) / (0.6 - 0.2))
    assert relaxation_time(t, np.array([0.6, np.nan, 0.2, 0.1])) == pytest.approx(expected, rel=1e-12)
    # Noise recrossing upwards after the first crossing does not move tau.
    assert relaxation_time(t, np.array([0.6, 0.2, 0.9, 0.1])) == pytest.approx(
        math.exp(math.log(10) * (0.6 - 1 / math.e) / 0.4), rel=1e-12
    )


@pytest.mark.parametrize(
    "t, c, match",
    [([1.0, 1.0, 2.0], [1, 0.5, 0.1], "increasing"), ([0.0, 1.0], [1, 0.1], "> 0"), ([1.0, 2.0], [1.0], "same shape")],
)
def test_relaxation_time_rejects_bad_t(t, c, match):
    with pytest.raises(ValueError, match=match):
        relaxation_time(np.array(t), np.array(c))


def test_relaxation_times_over_tidy_table():
    taus = {(1, 10.0): 5.0, (1, 100.0): 40.0, (2, 10.0): 1e9}  # the last never relaxes
    rows = []
    for (layer, t_w), tau in taus.items():
        for t in np.concatenate([[0.0], T_GRID[::-1]]):  # unsorted on purpose; t = 0 is the snapshot
            for quantity, value in (("c", math.exp(-t / tau)), ("q", 0.0)):
                rows.append(dict(quantity=quantity, layer=layer, t_w=t_w, t=t, step=int((t + t_w) * 100),
                                 mean=value, sem=0.0, n=4))
    out = relaxation_times(pd.DataFrame(rows), "c")
    assert list(out.columns) == ["quantity", "layer", "t_w", "tau"]
    assert list(zip(out["layer"], out["t_w"])) == list(taus)
    bound = 1.1 * H**3 / (36 * math.sqrt(3))
    np.testing.assert_allclose(out["tau"].iloc[:2], [5.0, 40.0], rtol=bound)
    assert math.isnan(out["tau"].iloc[2])
    with pytest.raises(ValueError, match="'C'"):
        relaxation_times(pd.DataFrame(rows), "C")


# --- the xi_s fit (the phases themselves: tests/test_phases.py) -------------------------------


def test_fit_recovers_exact_line():
    ln_alpha = np.array([0.0, 0.7, 1.4, 2.1, 2.8, 3.2])
    fit = fit_xi_vs_ln_alpha(ln_alpha, 1.5 + 0.8 * ln_alpha)
    assert fit["slope"] == pytest.approx(0.8, abs=1e-12)
    assert fit["intercept"] == pytest.approx(1.5, abs=1e-12)
    assert fit["slope_stderr"] < 1e-12 and fit["intercept_stderr"] < 1e-12
    assert fit["r2"] == pytest.approx(1.0, abs=1e-12)
    two = fit_xi_vs_ln_alpha([1.0, 2.0], [3.0, 5.0])
    assert two["slope"] == pytest.approx(2.0) and math.isnan(two["slope_stderr"])
    with pytest.raises(ValueError, match="ln_alpha"):
        fit_xi_vs_ln_alpha([1.0, 1.0, 1.0], [1.0, 2.0, 3.0])


def test_fit_stderr_is_calibrated_on_noisy_data():
    # 400 noisy data sets of the paper's 7 fixed-M/fixed-N ln alpha values with sigma = 0.5:
    # the t-interval slope +/- t_{0.975, 5} * stderr must cover the true slope 95% of the time
    # (binomial std sqrt(.95*.05/400) = 1.1%, tolerance 4 std), and mean(stderr^2) must equal the
    # exact sigma^2 / Sxx within 13% (4 std of a mean of 400 scaled chi2_5/5 values: sqrt(2/5)/20).
    rng = np.random.default_rng(0)
    ln_alpha = np.array([0.0, 0.7, 1.4, 2.1, 2.8, 3.2, 3.9])
    sigma, slope, intercept = 0.5, 1.2, 0.3
    t_crit = stats.t.ppf(0.975, df=ln_alpha.size - 2)
    fits = [fit_xi_vs_ln_alpha(ln_alpha, intercept + slope * ln_alpha + rng.normal(0, sigma, ln_alpha.size))
            for _ in range(400)]
    covered = np.mean([abs(f["slope"] - slope) <= t_crit * f["slope_stderr"] for f in fits])
    assert abs(covered - 0.95) < 0.044
    exact_var = sigma**2 / np.sum((ln_alpha - ln_alpha.mean()) ** 2)
    assert np.mean([f["slope_stderr"] ** 2 for f in fits]) / exact_var == pytest.approx(1, abs=0.13)
    slopes = np.array([f["slope"] for f in fits])
    assert abs(slopes.mean() - slope) < 4 * math.sqrt(exact_var / 400)


# --- overlap structure ------------------------------------------------------------------------


def _two_block_overlap(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric Q on 12 replicas in two shuffled blocks: Q in [0.7, 0.9] inside, [0, 0.2] across."""
    rng = np.random.default_rng(seed)
    R = 12
    block = rng.permutation(np.r_[np.zeros(5, int), np.ones(7, int)])
    same = block[:, None] == block[None, :]
    noise = rng.uniform(0, 0.2, (R, R))
    Q = np.where(same, 0.7, 0.0) + np.triu(noise, 1) + np.triu(noise, 1).T
    np.fill_diagonal(Q, 0.95)
    return Q, block


def test_clustering_two_blocks():
    Q, block = _two_block_overlap()
    result = cluster_overlap_matrix(Q)
    order, linkage = result["order"], result["linkage"]
    assert sorted(order.tolist()) == list(range(12))
    # Each block is contiguous in the leaf order: the label changes exactly once along it.
    assert np.count_nonzero(np.diff(block[order])) == 1
    # Every intra-block distance (<= 0.3) is below every cross distance (>= 0.8), so the last
    # merge joins the two blocks at the complete-linkage height max d_ab = 1 - min cross Q
    # (single linkage would give 1 - max cross Q, average linkage the mean).
    cross = Q[block[:, None] != block[None, :]]
    assert linkage[-1, 2] == pytest.approx(1 - cross.min(), abs=1e-12)
    assert 1 - cross.max() < linkage[-1, 2] - 0.05
    np.testing.assert_array_equal(result["sorted_matrix"], Q[order][:, order])
    assert hierarchy.dendrogram(linkage, no_plot=True)["leaves"] == order.tolist()


def test_clustering_clips_rounding_and_rejects_non_overlaps():
    Q, _ = _two_block_overlap()
    Q[0, 1] = Q[1, 0] = 1 + 1e-7  # identical replicas whose float32 overlap rounded above 1
    linkage = cluster_overlap_matrix(Q)["linkage"]
    assert linkage[0, 2] == 0.0 and np.all(linkage[:, 2] >= 0)
    Q[0, 1] = Q[1, 0] = 1.5
    with pytest.raises(ValueError, match="above 1"):
        cluster_overlap_matrix(Q)
    Q[0, 1] = 0.0
    with pytest.raises(ValueError, match="symmetric"):
        cluster_overlap_matrix(Q)
    with pytest.raises(ValueError, match="square"):
        cluster_overlap_matrix(np.zeros((3, 4)))


def test_pq_split_and_histogram():
    n_s, n_r = 3, 4
    R = n_s * n_r
    sample = np.repeat(np.arange(n_s), n_r)
    Q = np.where(sample[:, None] == sample[None, :], 0.8, 0.1)  # same-sample pairs high
    within, cross = pq_split(Q, n_s, n_r)
    assert within.shape == (n_s * n_r * (n_r - 1) // 2,) and np.all(within == 0.8)
    assert cross.shape == (n_r**2 * n_s * (n_s - 1) // 2,) and np.all(cross == 0.1)
    assert within.size + cross.size == R * (R - 1) // 2
    density, edges = overlap_histogram(np.random.default_rng(1).normal(size=500), bins=20)
    assert np.sum(density * np.diff(edges)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="values"):
        overlap_histogram(np.array([]))


def test_plot_helpers():
    Q, _ = _two_block_overlap()
    ax_tree, ax_matrix, ax_pq = Figure().subplots(1, 3)  # no pyplot: no backend or global state
    image = plot_clustered_overlap(Q, ax_matrix, ax_tree, title="l = 9")
    np.testing.assert_array_equal(image.get_array(), cluster_overlap_matrix(Q)["sorted_matrix"])
    assert ax_tree.get_ylim() == (120.0, 0.0)  # leaf k at y = 10k + 5, leaf 0 on top like row 0
    rng = np.random.default_rng(2)
    within, cross = rng.normal(0.8, 0.05, 30), rng.normal(0.1, 0.05, 90)
    plot_pq(within, cross, ax_pq, bins=15)
    total, same, different = (patch.get_data().values for patch in ax_pq.patches)
    np.testing.assert_allclose(same + different, total, rtol=1e-12)  # the parts add up to P(Q)


def test_the_figures_pick_no_backend_at_import_and_draw_where_saved(tmp_path):
    """No pyplot (no backend, no global figures) comes with the figure modules or their users; a
    figure gets the canvas of the format it is saved in."""
    import subprocess
    import sys

    modules = ["tdlm_lightning.analysis.plots.run", "tdlm_lightning.analysis.plots.sweep", "tdlm_lightning.analysis.cli"]
    code = f"import sys; import {', '.join(modules)}; print('matplotlib.pyplot' in sys.modules)"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "False"
    from tdlm_lightning.analysis.plots.run import plot_aging

    frame = pd.DataFrame({"quantity": "c", "layer": 0, "t_w": [1.0, 1.0, 10.0, 10.0], "t": [1.0, 10.0, 1.0, 10.0],
                          "step": 0, "mean": [0.3, 0.2, 0.3, 0.25], "sem": 0.01, "n": 2})
    figure = plot_aging(frame, "c")
    assert len(figure.axes[0].lines) >= 2  # one curve per t_w
    figure.savefig(tmp_path / "aging.png")
    figure.savefig(tmp_path / "aging.pdf")
    assert (tmp_path / "aging.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "aging.pdf").read_bytes()[:5] == b"%PDF-"


def test_normalised_relaxation_time_exists_where_the_paper_threshold_is_never_crossed():
    """c = A exp(-t/tau) with A = <S^2> = 0.2 < 1/e: the paper's tau is undefined (NaN), the
    normalised one recovers tau to the ln t interpolation error (< 1e-3 at 10 points/decade)."""
    import pandas as pd

    from tdlm_lightning.analysis.relaxation import normalised, relaxation_times

    t = np.concatenate([[0.0], 10 ** np.arange(-2, 3.01, 0.1)])
    rows = [("c", layer, 5.0, ti, 0, amplitude * np.exp(-ti / tau), 0.0, 2)
            for layer, amplitude, tau in ((1, 0.2, 3.0), (2, 0.9, 30.0)) for ti in t]
    df = pd.DataFrame(rows, columns=["quantity", "layer", "t_w", "t", "step", "mean", "sem", "n"])
    paper = relaxation_times(df, "c").set_index("layer").tau
    assert np.isnan(paper[1]) and abs(paper[2] - 30.0 * np.log(0.9 * np.e)) < 1e-2 * 30
    scaled = relaxation_times(normalised(df, "c"), "c").set_index("layer").tau
    np.testing.assert_allclose(scaled.to_numpy(), [3.0, 30.0], rtol=1e-3)

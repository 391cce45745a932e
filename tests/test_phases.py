"""The phase of a hidden layer from its size and its self-normalised overlap (`analysis.phases`).

The layers here are spins built to be one thing, measured the way a run measures them (overlap
matrices, pair means within samples, the mean square), then classified.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from tdlm_lightning.analysis.phases import (
    COLLAPSE_THRESHOLD,
    LIQUID_THRESHOLD,
    RANDOM_MEAN_SQUARE,
    classify_layers,
    solid_depth,
)
from tdlm_lightning.physics.observables import (
    mean_and_sem,
    mean_square,
    normalised_overlap,
    overlap_matrix,
    sample_means,
    within_sample_pair_mean,
)

N_S, N_R, N, M = 3, 4, 10, 200  # D = 2000 spins per replica: an independent pair's overlap is ~ 0 +- 0.01


def _uniform(*shape: int, seed: int) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1


def _copied(sample_spins: torch.Tensor) -> torch.Tensor:
    """Every sample's spins [N_s, N, M] copied into its N_r replicas, [N_s N_r, N, M]."""
    return sample_spins.repeat_interleave(N_R, dim=0)


def _measured(layers: list[torch.Tensor]) -> pd.DataFrame:
    """q_l*, its self-normalised form and <S_l^2> of each layer [R, N, M], as a run measures them, classified."""
    raw, normalised, squares = [], [], []
    for spins in layers:
        q = overlap_matrix(spins)
        raw.append(float(within_sample_pair_mean(q, N_S, N_R)[0]))
        normalised.append(float(within_sample_pair_mean(normalised_overlap(q), N_S, N_R)[0]))
        squares.append(float(mean_and_sem(sample_means(mean_square(spins), N_S, N_R))[0]))
    return classify_layers(raw, s2_star=squares, q_normalised=normalised)


def test_uniform_spins_are_labelled_by_their_overlap_not_collapsed():
    """U(-1, 1) spins, <S^2> = 1/3: independent replicas are liquid, copied ones solid. Their raw
    q_l* is below 1/e either way (q^ab <= 1/3), so the raw test alone would call both liquid."""
    independent = _uniform(N_S * N_R, N, M, seed=0)
    copied = _copied(_uniform(N_S, N, M, seed=1))
    table = _measured([independent, copied])
    assert table.phase.tolist() == ["liquid", "solid"]
    assert table.s2_star.to_numpy() == pytest.approx(RANDOM_MEAN_SQUARE, abs=0.02)  # 1/3 +- 4 std / sqrt(D)
    assert (table.q_star < LIQUID_THRESHOLD).all()
    assert classify_layers(table.q_star.to_numpy()).phase.tolist() == ["liquid", "liquid"]  # the raw reading


def test_a_decorrelated_layer_of_normal_size_is_liquid():
    """Spins near +/-0.8 with independent signs in every replica: large, and no memory between replicas."""
    signs = torch.where(_uniform(N_S * N_R, N, M, seed=2) > 0, 1.0, -1.0).double()
    spins = signs * (0.8 + 0.1 * _uniform(N_S * N_R, N, M, seed=3))
    table = _measured([spins])
    assert table.phase.item() == "liquid"
    assert table.s2_star.item() > 0.6 and abs(table.q_star_normalised.item()) < 0.05


def test_a_layer_scaled_down_tenfold_is_collapsed_and_a_copied_one_solid():
    """The same copied U(-1, 1) layer at full size is solid; divided by 10 (<S^2> = 1/300, the late
    collapse's size) it is collapsed, although its replicas are still identical (normalised overlap 1)."""
    copied = _copied(_uniform(N_S, N, M, seed=4))
    table = _measured([copied, copied / 10])
    assert table.phase.tolist() == ["solid", "collapsed"]
    np.testing.assert_allclose(table.q_star_normalised, 1.0, atol=1e-12)
    assert table.s2_star[1] == pytest.approx(table.s2_star[0] / 100, rel=1e-12)


def test_the_collapse_line_is_a_factor_e_below_uniform_spins():
    assert COLLAPSE_THRESHOLD == pytest.approx(1 / (3 * math.e))
    assert LIQUID_THRESHOLD == pytest.approx(1 / math.e)
    # A layer recovering towards the U(-1, 1) size (0.29 to 0.35) is not collapsed; one at 0.01 to 0.1 is.
    table = classify_layers([0.0] * 4, s2_star=[0.29, 0.35, 0.01, 0.1], q_normalised=[0.0] * 4)
    assert table.phase.tolist() == ["liquid", "liquid", "collapsed", "collapsed"]


def test_the_self_normalised_overlap_decides_where_the_raw_one_is_bounded_by_the_size():
    """A layer with raw q_l* = 0.30 and <S^2> = 0.41 (self-normalised 0.73) is solid; the raw test
    calls it liquid. Thresholds are strict: exactly at a line is above it."""
    q_star = [0.30, 0.05, 0.0, 0.02]
    table = classify_layers(q_star, s2_star=[0.41, 0.6, COLLAPSE_THRESHOLD, 0.05],
                            q_normalised=[0.73, 0.08, LIQUID_THRESHOLD, 0.4])
    assert table.columns.tolist() == ["layer", "q_star", "q_star_normalised", "s2_star", "phase"]
    assert table.phase.tolist() == ["solid", "liquid", "solid", "collapsed"]
    assert classify_layers(q_star).phase.tolist() == ["liquid"] * 4
    # Mappings in any order give the same table; the thresholds move the labels.
    mapping = {l: v for l, v in reversed(list(enumerate([0.73, 0.08, LIQUID_THRESHOLD, 0.4], start=1)))}
    pd.testing.assert_frame_equal(classify_layers(q_star, s2_star=[0.41, 0.6, COLLAPSE_THRESHOLD, 0.05],
                                                  q_normalised=mapping), table)
    assert classify_layers(q_star, s2_star=[0.41, 0.6, COLLAPSE_THRESHOLD, 0.05], q_normalised=mapping,
                           threshold=0.9, collapse_threshold=0.5).phase.tolist() == ["collapsed", "liquid", "collapsed",
                                                                                 "collapsed"]


def test_solid_depth_counts_solid_liquid_and_collapsed_layers():
    """L = 10: xi_s = 1 + the solid hidden layers (the paper's count), xi_l liquid, xi_c collapsed."""
    phases = ["solid", "liquid", "collapsed", "collapsed", "liquid", "liquid", "liquid", "liquid", "solid"]
    assert solid_depth(phases) == (3, 5, 2)
    assert sum(solid_depth(phases)) == len(phases) + 1
    assert solid_depth(classify_layers([0.9, 0.1, 0.5]).phase) == (3, 1, 0)
    with pytest.raises(ValueError, match="phase"):
        solid_depth(["solid", "frozen"])
    with pytest.raises(ValueError, match="phase"):
        solid_depth([])


@pytest.mark.parametrize("q_star", [{1: 0.5, 3: 0.5}, [0.5, np.nan], [], [[0.5]]])
def test_profile_rejects_bad_q_star(q_star):
    with pytest.raises(ValueError, match="q_star"):
        classify_layers(q_star)


@pytest.mark.parametrize("key, values", [("s2_star", [0.5]), ("s2_star", [0.5, np.nan]),
                                         ("q_normalised", [0.5, 0.5, 0.5])])
def test_second_profiles_must_match_q_star(key, values):
    with pytest.raises(ValueError, match=key):
        classify_layers([0.1, 0.2], **{key: values})

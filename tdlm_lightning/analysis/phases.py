"""Liquid, solid and collapsed layers at t*, and the xi_s ~ ln alpha law (Eq. 1, Fig. 1b, 3d).

A hidden layer's phase has two axes, and one number cannot name it:

* **size**: a layer is *collapsed* where its spins are small against the scale of spins that
  carry no structure. Spins drawn from U(-1, 1), the initial state, have <S^2> = 1/3
  (`RANDOM_MEAN_SQUARE`); a layer is collapsed where <S_l^2>(t*) has fallen more than a factor e
  below that, <S_l^2>(t*) < `COLLAPSE_THRESHOLD` = 1/(3e) ~ 0.12. A decorrelated layer of
  U(-1, 1)-sized spins is not collapsed.
* **order**: among the layers that are not collapsed, a layer is *liquid* where its overlap at
  t* is below 1/e and *solid* otherwise (main text, "Layer-dependent training dynamics"). The
  overlap is the self-normalised one, q_l^{ab} / sqrt(q_l^{aa} q_l^{bb}) averaged over the pairs,
  which the size of the spins cannot fake: the raw q_l^{ab} is bounded by the mean square, so
  raw q_l* < 1/e follows from <S_l^2> < 1/e whatever the dynamics. Without the self-normalised
  overlap the raw q_l* is used, the paper's own test (the two agree for spins near +/-1).

The paper writes xi_s = L - xi_l with xi_l the number of liquid layers; q_l* exists only for the
L - 1 hidden layers, so xi_s counts the solid hidden layers plus one. We keep the paper's count,
so that xi_s is comparable with Fig. 1b (the +1 shifts the intercept of the xi_s(ln alpha) fit,
not its slope), and count the collapsed layers apart: xi_s + xi_l + xi_c = L.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

QStar = Mapping[int, float] | Sequence[float] | np.ndarray
PHASES = ("liquid", "solid", "collapsed")

LIQUID_THRESHOLD = 1 / math.e
"""The overlap at t* below which a layer that is not collapsed is liquid (the paper's 1/e line)."""
RANDOM_MEAN_SQUARE = 1 / 3
"""<S^2> of spins drawn from U(-1, 1): the size of spins that carry no structure."""
COLLAPSE_THRESHOLD = RANDOM_MEAN_SQUARE / math.e
"""<S_l^2>(t*) below it, 1/e of the U(-1, 1) value: collapsed."""
SIZE_LINES = ((RANDOM_MEAN_SQUARE, "U(-1, 1): 1/3"), (COLLAPSE_THRESHOLD, "collapsed below 1/(3e)"))
"""The rule's lines on a figure of <S_l^2>."""


def _profile(q_star: QStar, name: str = "q_star") -> tuple[np.ndarray, np.ndarray]:
    """(layers, values) for hidden layers 1..L-1; an array's entry k is layer k + 1."""
    if isinstance(q_star, Mapping):
        layers = np.array(sorted(q_star), dtype=int)
        values = np.array([q_star[l] for l in layers], dtype=float)
    else:
        values = np.asarray(q_star, dtype=float)
        if values.ndim != 1:
            raise ValueError(f"{name} must be 1-D (index k = layer k + 1), got shape {values.shape}")
        layers = np.arange(1, values.size + 1)
    if values.size == 0:
        raise ValueError(f"{name} is empty: give one value per hidden layer 1..L-1")
    if not np.array_equal(layers, np.arange(1, values.size + 1)):
        raise ValueError(f"{name} must cover the hidden layers 1..{values.size} exactly, got layers {layers.tolist()}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite, got {values.tolist()}")
    return layers, values


def _matching(values: QStar | None, name: str, n_layers: int) -> np.ndarray | None:
    """A second per-layer profile, checked to cover the same hidden layers as q_star."""
    if values is None:
        return None
    layers, profile = _profile(values, name)
    if layers.size != n_layers:
        raise ValueError(f"{name} covers layers 1..{layers.size}, q_star covers 1..{n_layers}")
    return profile


def classify_layers(q_star: QStar, threshold: float = LIQUID_THRESHOLD, s2_star: QStar | None = None,
                    collapse_threshold: float = COLLAPSE_THRESHOLD,
                    q_normalised: QStar | None = None) -> pd.DataFrame:
    """One row per hidden layer: layer, q_star, [q_star_normalised], [s2_star], phase.

    phase is "collapsed" where s2_star (<S_l^2>(t*)) < collapse_threshold; else "liquid" where the
    overlap is below threshold and "solid" otherwise, the overlap being q_normalised (the
    self-normalised q_l*) where given, else q_star. Without s2_star no layer is called collapsed.
    """
    layers, values = _profile(q_star)
    normalised = _matching(q_normalised, "q_normalised", layers.size)
    squares = _matching(s2_star, "s2_star", layers.size)
    overlap = values if normalised is None else normalised
    phase = np.where(overlap < threshold, "liquid", "solid")
    if squares is not None:
        phase = np.where(squares < collapse_threshold, "collapsed", phase)
    table = pd.DataFrame({"layer": layers, "q_star": values})
    if normalised is not None:
        table["q_star_normalised"] = normalised
    if squares is not None:
        table["s2_star"] = squares
    table["phase"] = phase
    return table


def solid_depth(phase: Sequence[str]) -> tuple[int, int, int]:
    """(xi_s, xi_l, xi_c) of the hidden layers' phases (1..L-1, as `classify_layers` gives them):
    xi_l liquid and xi_c collapsed layers, xi_s = L - xi_l - xi_c with L = number of hidden layers + 1.

    These are counts, not contiguous penetration depths from each boundary; for the paper's
    U-shaped profiles the two agree.
    """
    phase = list(phase)
    if not phase:
        raise ValueError("phase is empty: give one phase per hidden layer 1..L-1")
    unknown = sorted(set(phase) - set(PHASES))
    if unknown:
        raise ValueError(f"phase must be one of {list(PHASES)}, got {unknown}")
    xi_l, xi_c = phase.count("liquid"), phase.count("collapsed")
    return len(phase) + 1 - xi_l - xi_c, xi_l, xi_c


def fit_xi_vs_ln_alpha(ln_alpha: Sequence[float] | np.ndarray, xi_s: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Ordinary least-squares line xi_s = slope * ln_alpha + intercept (the theory's xi_s ~ ln alpha).

    Returns slope, intercept, their standard errors (from the residual variance with n - 2
    degrees of freedom, as scipy.stats.linregress) and r2. The line needs >= 2 distinct ln_alpha
    values (ValueError otherwise); the standard errors need n >= 3 and are NaN for n == 2.
    r2 is NaN when xi_s is constant (no variance to explain); the standard errors are then 0.
    """
    x = np.asarray(ln_alpha, dtype=float)
    y = np.asarray(xi_s, dtype=float)
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"ln_alpha and xi_s must be 1-D of equal length, got shapes {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("ln_alpha and xi_s must be finite")
    if np.unique(x).size < 2:
        raise ValueError(f"ln_alpha needs at least 2 distinct values for a line, got {np.unique(x).tolist()}")
    n = x.size
    dx, dy = x - x.mean(), y - y.mean()
    sxx = float(dx @ dx)
    slope = float(dx @ dy) / sxx
    intercept = float(y.mean() - slope * x.mean())
    ss_res = float(np.sum((y - intercept - slope * x) ** 2))
    ss_tot = float(dy @ dy)
    slope_stderr = math.sqrt(ss_res / (n - 2) / sxx) if n > 2 else math.nan
    return {
        "slope": slope,
        "intercept": intercept,
        "slope_stderr": slope_stderr,
        "intercept_stderr": slope_stderr * math.sqrt(float(x @ x) / n),
        "r2": 1 - ss_res / ss_tot if ss_tot > 0 else math.nan,
    }

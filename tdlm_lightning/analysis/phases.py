"""Liquid, solid and collapsed layers from the q_l* profile, and the xi_s ~ ln alpha law (Eq. 1, Fig. 1b, 3d).

A hidden layer l is liquid when q_l* = q_l(t*, t_w) < 1/e and solid otherwise (main text,
"Layer-dependent training dynamics"). The paper then writes xi_s = L - xi_l with xi_l the number
of liquid layers; q_l* exists only for the L - 1 hidden layers, so xi_s counts the solid hidden
layers plus one. We keep the paper's count, so that xi_s is comparable with Fig. 1b; the +1 only
shifts the intercept of the xi_s(ln alpha) fit, not its slope.

Since q_l^{ab} <= sqrt(q_l^{aa} q_l^{bb}), a layer whose spins have shrunk, <S_l^2>(t*) below
`COLLAPSE_THRESHOLD`, has q_l* below 1/e whatever its dynamics. Given <S_l^2>(t*), such a layer
is labelled "collapsed" instead of liquid; it still counts as not solid, so xi_s is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

QStar = Mapping[int, float] | Sequence[float] | np.ndarray

LIQUID_THRESHOLD = 1 / math.e
"""q_l* below it: not solid (the paper's liquid/solid line)."""
COLLAPSE_THRESHOLD = 1 / math.e
"""<S_l^2>(t*) below it: collapsed. At this size the bound sqrt(q^aa q^bb) is itself below the
liquid line, so q_l* < 1/e says nothing about the layer's dynamics."""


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


def classify_layers(q_star: QStar, threshold: float = LIQUID_THRESHOLD, s2_star: QStar | None = None,
                    collapse_threshold: float = COLLAPSE_THRESHOLD) -> pd.DataFrame:
    """One row per hidden layer: layer, q_star, phase; with s2_star (<S_l^2>(t*)) also an s2_star column.

    phase is "collapsed" where s2_star < collapse_threshold, else "liquid" where q_star < threshold,
    else "solid". Without s2_star no layer is called collapsed.
    """
    layers, values = _profile(q_star)
    phase = np.where(values < threshold, "liquid", "solid")
    if s2_star is None:
        return pd.DataFrame({"layer": layers, "q_star": values, "phase": phase})
    s2_layers, squares = _profile(s2_star, "s2_star")
    if s2_layers.size != layers.size:
        raise ValueError(f"s2_star covers layers 1..{s2_layers.size}, q_star covers 1..{layers.size}")
    phase = np.where(squares < collapse_threshold, "collapsed", phase)
    return pd.DataFrame({"layer": layers, "q_star": values, "s2_star": squares, "phase": phase})


def solid_depth(q_star: QStar, threshold: float = LIQUID_THRESHOLD) -> tuple[int, int]:
    """(xi_s, xi_l): xi_l hidden layers with q_l* < threshold (liquid or collapsed), xi_s = L - xi_l
    with L = number of hidden layers + 1.

    These are counts, not contiguous penetration depths from each boundary; for the paper's
    U-shaped profiles the two agree.
    """
    layers, values = _profile(q_star)
    xi_l = int(np.count_nonzero(values < threshold))
    return layers.size + 1 - xi_l, xi_l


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

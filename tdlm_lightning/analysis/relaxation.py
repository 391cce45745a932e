"""Relaxation times tau defined by c(tau, t_w) = threshold (Fig. 3b, Fig. S4: tau_l^c, tau_l^C).

Correlations are measured on log-spaced times, so the crossing is interpolated linearly in
ln t. For c = exp(-t/tau) and the paper's threshold 1/e the crossing sits at the inflection
point of c(ln t), so the interpolation error is third order in the grid spacing h = Delta ln t:
|Delta tau / tau| <= h^3 / (36 sqrt 3) (2e-4 at 10 points per decade). For another threshold it
is second order, |Delta tau / tau| <= |c''/(2 c')| h^2 / 4 evaluated at the crossing.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

def relaxation_time(t: np.ndarray, c: np.ndarray, threshold: float = 1 / math.e) -> float:
    """First time at which c falls to `threshold`, interpolated linearly in ln t.

    The crossing must be bracketed by measurements: the first point with c <= threshold and
    the point before it (c > threshold). NaN is returned, never an extrapolation, when
    - c never reaches the threshold within the measured times (relaxation slower than t[-1]);
    - the first measured c is already below it (the crossing happened before t[0]).
    NaN entries of c are missing measurements and are skipped, so a crossing can be bracketed
    across them; all-NaN gives NaN. A noisy c that recrosses upwards keeps its first crossing.
    t must be 1-D, strictly increasing and > 0 (ln t is used).
    """
    t = np.asarray(t, dtype=float)
    c = np.asarray(c, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t must be a non-empty 1-D array, got shape {t.shape}")
    if c.shape != t.shape:
        raise ValueError(f"c must have the same shape as t {t.shape}, got {c.shape}")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError("t must be finite and > 0 (the crossing is interpolated in ln t)")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t must be strictly increasing")
    if not math.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold}")
    measured = ~np.isnan(c)
    t, c = t[measured], c[measured]
    below = np.flatnonzero(c <= threshold)
    if below.size == 0:
        return math.nan
    k = below[0]
    if k == 0:
        return float(t[0]) if c[0] == threshold else math.nan
    fraction = (c[k - 1] - threshold) / (c[k - 1] - c[k])
    log_t = math.log(t[k - 1]) + fraction * (math.log(t[k]) - math.log(t[k - 1]))
    return math.exp(log_t)


def normalised(df: pd.DataFrame, quantity: str) -> pd.DataFrame:
    """The curves of `quantity` divided by their t = 0 value, c(t, t_w) / c(0, t_w).

    The paper's tau_l^c is where the un-normalised c_l crosses 1/e, which presupposes
    c_l(0, t_w) = <S_l^2> ~ 1 (saturated spins). Where <S_l^2> < 1/e already at t_w the crossing
    does not exist; the normalised curve still has a 1/e time, reported beside the paper's.
    """
    rows = df[df["quantity"] == quantity]
    start = rows[rows["t"] == 0].set_index(["layer", "t_w"])["mean"]
    keys = pd.MultiIndex.from_frame(rows[["layer", "t_w"]])
    return rows.assign(mean=rows["mean"].to_numpy() / start.reindex(keys).to_numpy())


def relaxation_times(df: pd.DataFrame, quantity: str, threshold: float = 1 / math.e) -> pd.DataFrame:
    """tau for every (layer, t_w) curve of `quantity` in a tidy correlation table.

    The table is the project's tidy format (columns quantity, layer, t_w, t, step, mean, sem,
    n; layer 0 = global average); the curve is `mean` against `t` (MD time since t_w). Rows with t <= 0 (the t_w snapshot itself) are dropped because ln t is undefined
    there, so a crossing between t = 0 and the first positive time gives NaN.
    Returns columns quantity, layer, t_w, tau (NaN where no bracketed crossing, see
    `relaxation_time`), sorted by layer and t_w.
    """
    missing = [col for col in ("quantity", "layer", "t_w", "t", "mean") if col not in df.columns]
    if missing:
        raise ValueError(f"df lacks the tidy columns {missing}")
    rows = df[(df["quantity"] == quantity) & (df["t"] > 0)]
    if rows.empty:
        raise ValueError(f"quantity {quantity!r} has no rows with t > 0; present: {sorted(df['quantity'].unique())}")
    records = []
    for (layer, t_w), group in rows.groupby(["layer", "t_w"], sort=True):
        curve = group.sort_values("t")
        tau = relaxation_time(curve["t"].to_numpy(), curve["mean"].to_numpy(), threshold)
        records.append({"quantity": quantity, "layer": layer, "t_w": t_w, "tau": tau})
    return pd.DataFrame.from_records(records, columns=["quantity", "layer", "t_w", "tau"])

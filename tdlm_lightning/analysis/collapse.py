"""The alpha-collapse test: do the q_l* profiles at one alpha = M/N agree across sizes (M, N)?

For random data the replica theory has q_l* depend on M and N only through alpha; the paper's
SI S3 finds that MNIST breaks this. A sweep at one alpha over several (M, N) pairs, for each data
kind, answers it: per data kind and hidden layer, the spread of q_l* between the sizes (their
standard deviation, ddof = 1) is set against the error bars (the root mean square of the sizes'
standard errors over samples). Where the profiles collapse, each size estimates the same q_l*,
so the spread is of the size of the error bars (ratio ~ 1); a ratio well above 1 means the
sizes differ by more than noise. The chi-square of the sizes about their weighted mean, summed
over layers, with its p-value, says the same in one number per data kind.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import stats

PROFILE_COLUMNS = ["data", "M", "N", "run", "layer", "q_star", "q_star_sem"]


def is_collapse_sweep(runs: pd.DataFrame) -> bool:
    """True when the finished runs share one alpha (to 1e-6 in ln alpha) and one depth, at >= 2 sizes (M, N)."""
    return (runs.ln_alpha.round(6).nunique() == 1 and runs.L.nunique() == 1
            and runs[["M", "N"]].drop_duplicates().shape[0] >= 2)


def collapse_profiles(layers: pd.DataFrame) -> pd.DataFrame:
    """The q_l* rows of a sweep's stacked layers.csv (with `sweep.gather`'s data, M, N, run columns)."""
    return layers[PROFILE_COLUMNS].sort_values(["data", "N", "M", "layer"]).reset_index(drop=True)


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values else math.nan


def collapse_statistics(profiles: pd.DataFrame) -> pd.DataFrame:
    """Per data kind and hidden layer: the sizes' mean q_l*, their spread (std, ddof = 1), the rms of
    their error bars, spread / error, and the chi-square about the weighted mean (K sizes: K - 1 dof).

    Layer 0 rows hold the data kind's totals: chi2 summed over layers, its dof, p-value and the
    rms of the per-layer spread / error ratios. Error bars that are NaN (one sample) or 0 make the
    chi-square NaN.
    """
    rows = []
    for data, runs in profiles.groupby("data", sort=True):
        chi2_total, dof_total, ratios = 0.0, 0, []
        for layer, sizes in runs.groupby("layer", sort=True):
            q, sem = sizes.q_star.to_numpy(float), sizes.q_star_sem.to_numpy(float)
            spread = float(np.std(q, ddof=1)) if q.size > 1 else math.nan
            error = _rms(list(sem))
            usable = bool(np.all(np.isfinite(sem)) and np.all(sem > 0)) and q.size > 1
            chi2 = math.nan
            if usable:
                weights = sem**-2.0
                chi2 = float(np.sum(weights * (q - np.sum(weights * q) / np.sum(weights)) ** 2))
            chi2_total += chi2
            dof_total += q.size - 1
            ratios.append(spread / error if error > 0 else math.nan)
            rows.append({"data": data, "layer": int(layer), "n_sizes": q.size, "q_star_mean": float(q.mean()),
                         "spread": spread, "error": error, "spread_over_error": ratios[-1], "chi2": chi2,
                         "dof": q.size - 1, "p_value": float(stats.chi2.sf(chi2, q.size - 1)) if usable else math.nan})
        rows.append({"data": data, "layer": 0, "n_sizes": runs[["M", "N"]].drop_duplicates().shape[0],
                     "q_star_mean": math.nan, "spread": math.nan, "error": math.nan,
                     "spread_over_error": _rms([r for r in ratios if math.isfinite(r)]),
                     "chi2": chi2_total, "dof": dof_total,
                     "p_value": float(stats.chi2.sf(chi2_total, dof_total)) if math.isfinite(chi2_total) else math.nan})
    return pd.DataFrame(rows).sort_values(["data", "layer"]).reset_index(drop=True)

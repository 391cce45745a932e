"""Per-run physics from a run's tidy table: E*, A*, tau_l^c, tau_l^C, q_l*, liquid/solid/collapsed layers,
the quench depth at the spawn.

Written next to the run's metrics.csv as `relaxation.csv` (quantity, layer, t_w, tau: the paper's
un-normalised 1/e crossing; tau_normalised: the 1/e crossing of c(t, t_w) / c(0, t_w)) and
`layers.csv` (`LAYER_COLUMNS`), and summarised in run.json. It reads only the tidy table, so it
works the same on a finished run directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from tdlm_lightning.analysis.phases import classify_layers, solid_depth
from tdlm_lightning.analysis.relaxation import normalised, relaxation_times
from tdlm_lightning.io.atomic import atomic_write_csv
from tdlm_lightning.io.run_dir import RunDir


def final_values(frame: pd.DataFrame, quantity: str, t_w: float | None = None) -> pd.DataFrame:
    """Rows of `quantity` at its last measured time (for t_w, or for t_w = 0 quantities)."""
    rows = frame[frame.quantity == quantity]
    if t_w is not None:
        rows = rows[rows.t_w == t_w]
    if rows.empty:
        return rows
    return rows[rows.step == rows.step.max()].sort_values("layer")


# layers.csv, one row per hidden layer at t*: q_l* (raw, as the paper), the self-normalised
# q_l^{ab} / sqrt(q_l^{aa} q_l^{bb}) (pair mean), the mean square <S_l^2>, the test-time overlap,
# the share of local fields |h_l| < 0.1, the phase (liquid, solid or collapsed: `analysis.phases`),
# and the quench depth T_kin / kT of the layer's spins just before the spawn at t_w.
LAYER_COLUMNS = ["layer", "q_star", "q_star_sem", "q_star_normalised", "q_star_normalised_sem", "s2_star",
                 "s2_star_sem", "q_test_star", "q_test_star_sem", "small_fields_star", "small_fields_star_sem",
                 "phase", "quench_depth", "quench_depth_sem"]


def _at_step(frame: pd.DataFrame, quantity: str, step: int, t_w: float | None = None) -> pd.DataFrame:
    """Per-layer (mean, sem) of `quantity` measured at `step`, indexed by layer (empty if none)."""
    rows = frame[(frame.quantity == quantity) & (frame.step == step)]
    if t_w is not None:
        rows = rows[rows.t_w == t_w]
    return rows.set_index("layer")[["mean", "sem"]]


def _complete(profile: pd.DataFrame, column: str) -> dict[int, float] | None:
    """A profile column as {layer: value}, or None where a layer lacks it."""
    return dict(zip(profile.layer, profile[column])) if profile[column].notna().all() else None


def layer_profile(frame: pd.DataFrame, t_w: float) -> pd.DataFrame:
    """q_l* = q_l(t*, t_w) of the hidden layers, its self-normalised form, <S_l^2>(t*), the
    test-time overlaps and the phase; columns `LAYER_COLUMNS` (NaN where a quantity is missing)."""
    q = final_values(frame, "q", t_w)
    q = q[q.layer > 0]
    if q.empty:
        return pd.DataFrame(columns=LAYER_COLUMNS)
    step = int(q.step.iloc[0])
    layers = q.layer.astype(int).to_numpy()
    profile = pd.DataFrame({"layer": layers, "q_star": q["mean"].to_numpy(), "q_star_sem": q["sem"].to_numpy()})
    for column, quantity, when in (("q_star_normalised", "q_normalised", t_w), ("s2_star", "S2", None),
                                   ("q_test_star", "q_test", t_w), ("small_fields_star", "small_fields", None)):
        values = _at_step(frame, quantity, step, when)
        profile[column] = profile.layer.map(values["mean"]).astype(float)
        profile[f"{column}_sem"] = profile.layer.map(values["sem"]).astype(float)
    quench = frame[frame.quantity == "quench_depth"].drop_duplicates("layer", keep="last").set_index("layer")
    profile["quench_depth"] = profile.layer.map(quench["mean"]).astype(float)
    profile["quench_depth_sem"] = profile.layer.map(quench["sem"]).astype(float)
    # A table without S2 gets no collapse test, one without q_normalised the raw overlap's test.
    profile["phase"] = classify_layers(dict(zip(layers, profile.q_star)), s2_star=_complete(profile, "s2_star"),
                                       q_normalised=_complete(profile, "q_star_normalised")).phase.to_numpy()
    return profile[LAYER_COLUMNS]


def summarize_run(frame: pd.DataFrame, depth: int, spawn_t_w: float | None, run_dir: str | Path | None = None
                  ) -> dict[str, Any]:
    """E*, A* of both networks, relaxation times, q_l* and xi_s; writes the CSVs into run_dir."""
    summary: dict[str, Any] = {}
    for name in ("energy_ratio", "energy", "test_accuracy_sign", "test_accuracy_tanh",
                 "train_accuracy_sign", "train_accuracy_tanh"):
        last = final_values(frame, name)
        last = last[last.layer == 0]
        if not last.empty:
            summary[f"{name}_final"] = float(last["mean"].iloc[0])
            summary[f"{name}_final_sem"] = float(last["sem"].iloc[0])
    taus = pd.concat([relaxation_times(frame, q).assign(tau_normalised=relaxation_times(normalised(frame, q), q).tau)
                      for q in ("c", "C") if (frame.quantity == q).any()]
                     or [pd.DataFrame(columns=["quantity", "layer", "t_w", "tau", "tau_normalised"])],
                     ignore_index=True)
    profile = layer_profile(frame, spawn_t_w) if spawn_t_w is not None else pd.DataFrame()
    if not profile.empty:
        if len(profile) != depth - 1:
            raise ValueError(f"q_l* covers layers {list(profile.layer)}, expected 1..{depth - 1}")
        xi_s, xi_l, xi_c = solid_depth(profile.phase)
        per_layer = {name: dict(zip(map(int, profile.layer), profile[name].tolist()))
                     for name in ("q_star", "q_star_normalised", "s2_star", "small_fields_star", "phase",
                                  "quench_depth")}
        summary.update(xi_s=xi_s, xi_l=xi_l, xi_c=xi_c, **per_layer)
    quench = frame[(frame.quantity == "quench_depth") & (frame.layer == 0)]
    if not quench.empty:  # T_kin(t_w) / kT of all degrees of freedom, just before the spawn
        summary.update(quench_depth=float(quench["mean"].iloc[0]), quench_depth_sem=float(quench["sem"].iloc[0]))
    if run_dir is not None:
        files = RunDir(run_dir)
        atomic_write_csv(files.relaxation, taus)
        if not profile.empty:
            atomic_write_csv(files.layers, profile)
    summary["relaxation"] = taus.to_dict(orient="records")
    return summary

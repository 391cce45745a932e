"""Time-step convergence of a sweep over ``dynamics.dt``, in MD time.

    python train.py -m dynamics.friction=1e-3 dynamics.dt=0.05,0.02,0.01,0.005 t_max=4000 \\
        replicas.n_samples=4 replicas.n_replicas=2 replicas.t_w=1000 hydra.sweep.dir=SWEEP
    python studies/dt_convergence.py SWEEP [--out DIR]

Prints, per dt, E/E0 at t = 100, 500, 2000 and t_max, both test accuracies at t_max and the q_l*
profile, each with its standard error over the samples, and writes two figures to DIR: E/E0
and the accuracies against t for every dt, and the q_l* profiles. A dt is converged where its
numbers agree with the smallest dt's within their error bars.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from tdlm_lightning.analysis.plots import subplots
from tdlm_lightning.analysis.plots.sweep import value_at
from tdlm_lightning.analysis.sweep import FINISHED, load_sweep
from tdlm_lightning.io.run_dir import RunDir

TIMES = (100.0, 500.0, 2000.0)  # before t_w, and after it (a spawn resets the velocities)


def runs_by_dt(sweep_dir: Path) -> dict[float, Path]:
    """The finished runs of the sweep, keyed by their dt (one run per dt)."""
    runs = load_sweep(sweep_dir)
    out: dict[float, Path] = {}
    for row in runs[runs.status == FINISHED].itertuples(index=False):
        path = sweep_dir / row.run
        dt = float(json.loads(RunDir(path).run_info.read_text())["config"]["dynamics"]["dt"])
        if dt in out:
            raise ValueError(f"two finished runs with dynamics.dt={dt}: {out[dt]} and {path}")
        out[dt] = path
    if not out:
        raise ValueError(f"{sweep_dir} holds no finished run")
    return dict(sorted(out.items()))


def series(metrics: pd.DataFrame, quantity: str) -> pd.DataFrame:
    """A quantity's layer-0 rows measured from t = 0 (t_w = 0), by time, t > 0 (a log axis)."""
    rows = metrics[(metrics.quantity == quantity) & (metrics.layer == 0) & (metrics.t_w == 0) & (metrics.t > 0)]
    return rows.sort_values("t")


def summary_row(dt: float, run: Path) -> dict[str, float]:
    metrics = pd.read_csv(RunDir(run).metrics)
    energy = series(metrics, "energy_ratio")
    t, t_max = energy.t.to_numpy(), float(energy.t.max())
    row: dict[str, float] = {"dt": dt}
    for when in (*TIMES, t_max):
        row[f"E/E0 at t={when:g}"] = value_at(t, energy["mean"].to_numpy(), when)
        row[f"sem at t={when:g}"] = value_at(t, energy["sem"].to_numpy(), when)
    for network in ("sign", "tanh"):
        accuracy = series(metrics, f"test_accuracy_{network}").iloc[-1]
        row[f"A_{network}"], row[f"A_{network} sem"] = accuracy["mean"], accuracy["sem"]
    layers = RunDir(run).layers
    if layers.is_file():
        profile = pd.read_csv(layers)
        row.update({f"q_{int(r.layer)}*": r.q_star for r in profile.itertuples(index=False)})
    return row


def plot(by_dt: dict[float, Path], out: Path) -> list[Path]:
    """E/E0 and A against t for every dt; the q_l* profiles."""
    fig, (ax_e, ax_a) = subplots(1, 2, figsize=(11, 4))
    fig_q, ax_q = subplots(figsize=(5.5, 4))
    for dt, run in by_dt.items():
        metrics = pd.read_csv(RunDir(run).metrics)
        energy = series(metrics, "energy_ratio")
        line, = ax_e.plot(energy.t, energy["mean"], label=f"dt = {dt:g}")
        for network, style in (("sign", "-"), ("tanh", "--")):
            accuracy = series(metrics, f"test_accuracy_{network}")
            ax_a.plot(accuracy.t, accuracy["mean"], style, color=line.get_color())
        if RunDir(run).layers.is_file():
            profile = pd.read_csv(RunDir(run).layers)
            ax_q.errorbar(profile.layer, profile.q_star, profile.q_star_sem, marker="o", capsize=2,
                          color=line.get_color(), label=f"dt = {dt:g}")
    ax_e.set(xscale="log", yscale="log", xlabel="t (MD time)", ylabel="E/E0")
    ax_a.set(xscale="log", xlabel="t (MD time)", ylabel="test accuracy (solid: sign, dashed: tanh)")
    ax_q.axhline(1 / math.e, color="grey", ls=":")
    ax_q.set(xlabel="layer l", ylabel="q_l*")
    ax_e.legend()
    ax_q.legend()
    paths = [out / "dt_study__training_vs_t.png", out / "dt_study__q_profiles.png"]
    for figure, path in zip((fig, fig_q), paths):
        figure.tight_layout()
        figure.savefig(path, dpi=110)
    return paths


def main(argv: list[str] | None = None) -> pd.DataFrame:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="folder for the figures (default: SWEEP/analysis)")
    args = parser.parse_args(argv)
    by_dt = runs_by_dt(args.sweep_dir)
    out = args.out or args.sweep_dir / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame([summary_row(dt, run) for dt, run in by_dt.items()])
    with pd.option_context("display.width", 200, "display.max_columns", 40):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.4g}" if np.isfinite(x) else "nan"))
    for path in plot(by_dt, out):
        print(f"wrote {path}")
    return table


if __name__ == "__main__":
    main()

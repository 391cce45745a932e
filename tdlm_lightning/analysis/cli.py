"""`tdlm-analyze SWEEP_DIR [--out DIR]`: the paper's sweep-level figures from finished run outputs.

Reads only what the runs wrote (run.json, metrics.csv, layers.csv, relaxation.csv, overlaps.npz,
.hydra/overrides.yaml) and never re-runs anything. Every figure is saved as PNG and PDF with the
CSV table behind it, and `index.md` lists what was made from which runs and what was skipped
and why. A run with a damaged or truncated file (`analysis.inputs`) is skipped, the file named
in one line, and the others are analysed. Which figures the data supports follows from the one
config value the sweep varies among ln alpha, L, T and t_w (a grid over two of them gets the
per-run figures only).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure

from tdlm_lightning.analysis import collapse
from tdlm_lightning.analysis.plots import sweep as sp
from tdlm_lightning.analysis.plots.collapse import plot_collapse
from tdlm_lightning.analysis.plots.protocols import plot_protocols
from tdlm_lightning.analysis.protocols import protocol_table
from tdlm_lightning.analysis.run_summary import LAYER_COLUMNS
from tdlm_lightning.analysis.sweep import DAMAGED, FINISHED, gather, load_overlaps, load_sweep
from tdlm_lightning.io.run_dir import LAYERS, METRICS, RELAXATION

SERIES_KEYS = ("ln_alpha", "L", "T", "t_w")
KEY_NAMES = {"ln_alpha": "ln alpha", "L": "depth L", "T": "temperature T", "t_w": "waiting time t_w"}


@dataclass
class Report:
    """Saves figures and tables into `out` and remembers them for index.md."""

    out: Path
    made: list[tuple[str, str, str, list[str]]] = field(default_factory=list)  # name, title, paper, runs
    skipped: list[tuple[str, str]] = field(default_factory=list)  # title, reason

    def save(self, name: str, title: str, paper: str, fig: Figure, table: pd.DataFrame, runs: list[str]) -> None:
        for ext in ("png", "pdf"):
            fig.savefig(self.out / f"{name}.{ext}", dpi=120)
        table.to_csv(self.out / f"{name}.csv", index=False)
        self.made.append((name, title, paper, runs))
        print(f"[tdlm-analyze] made {name}.png/.pdf/.csv ({title})", flush=True)

    def skip(self, title: str, reason: str) -> None:
        self.skipped.append((title, reason))
        print(f"[tdlm-analyze] skipped {title}: {reason}", flush=True)


def varied_keys(finished: pd.DataFrame) -> list[str]:
    """The keys of SERIES_KEYS that take more than one value among the finished runs."""
    return [k for k in SERIES_KEYS if finished[k].dropna().round(9).nunique() > 1]


def analyze(sweep_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write every figure the sweep supports, their CSVs and index.md into out; returns out."""
    sweep_dir = Path(sweep_dir)
    runs = load_sweep(sweep_dir)
    out = Path(out) if out is not None else sweep_dir / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    runs.insert(0, "id", [f"run{i:02d}" for i in range(len(runs))])
    ids = dict(zip(runs.run, runs.id))
    counts = runs.status.value_counts().to_dict()
    print(f"[tdlm-analyze] {sweep_dir}: {len(runs)} runs {counts}", flush=True)
    runs.to_csv(out / "runs.csv", index=False)
    report = Report(out)
    for row in runs[runs.status == DAMAGED].itertuples(index=False):
        report.skip(f"{row.id} (`{row.run}`)", f"damaged input, {row.damage}")
    finished = runs[runs.status == FINISHED]
    if finished.empty:
        report.skip("all figures", "no finished run")
    else:
        _sweep_figures(report, sweep_dir, finished, ids)
        _overlap_figures(report, sweep_dir, finished)
    (out / "index.md").write_text(_index(sweep_dir, runs, report))
    print(f"[tdlm-analyze] wrote {out / 'index.md'}", flush=True)
    return out


def _sweep_figures(report: Report, sweep_dir: Path, finished: pd.DataFrame, ids: dict[str, str]) -> None:
    varied = varied_keys(finished)
    key = varied[0] if len(varied) == 1 else None
    grid_reason = f"the sweep varies {len(varied)} of {', '.join(SERIES_KEYS)} ({', '.join(varied)}); " \
                  "these figures need exactly one" if len(varied) > 1 else None
    metrics = gather(sweep_dir, finished, METRICS)
    layers = gather(sweep_dir, finished, LAYERS)
    taus = gather(sweep_dir, finished, RELAXATION)

    def used(frame: pd.DataFrame) -> list[str]:
        return [ids[r] for r in dict.fromkeys(frame.run)]

    if key == "ln_alpha":
        table = sp.final_table(finished)
        report.save("final_vs_alpha", "E* and A* (sign, tanh) vs ln alpha", "Fig. 2e-f", sp.plot_final_vs_alpha(table),
                    table, used(table))
    else:
        report.skip("E* and A* vs ln alpha", grid_reason or "ln alpha takes a single value")

    if key in ("ln_alpha", "L", "T"):
        table = sp.training_series(metrics, key)
        paper = {"ln_alpha": "Fig. 2a-d", "L": "Fig. S6a-b", "T": "Fig. S1"}[key]
        report.save(f"training_vs_{key}", f"E(t)/E(0) and A(t) per {KEY_NAMES[key]}", paper,
                    sp.plot_training_series(table, key), table, used(table))
    else:
        report.skip("training curves per ln alpha / L / T", grid_reason or "none of ln alpha, L, T is swept")

    if finished.schedule.nunique() > 1:
        table = protocol_table(metrics, finished)
        report.save("training_vs_schedule", "kT(t), E(t)/E(0) and A(t) per temperature protocol",
                    "temperature protocols", plot_protocols(table), table, used(table))
    else:
        report.skip("training curves per temperature protocol", "one dynamics.schedule.kind")

    if layers.empty:
        report.skip("q_l* profiles and phase diagram", "no run spawned replicas (no layers.csv)")
    elif grid_reason:
        report.skip("q_l* profiles and phase diagram", grid_reason)
    else:
        label = key or "ln_alpha"
        column = "spawn_t_w" if label == "t_w" else label  # gather's name for the run's t_w
        layers = layers.reindex(columns=[*layers.columns.drop(LAYER_COLUMNS, errors="ignore"), *LAYER_COLUMNS])
        profile = layers[["run", column, *LAYER_COLUMNS]]  # a column a layers.csv lacks is NaN
        report.save(f"q_profiles_vs_{label}", f"q_l* (raw and self-normalised) vs l per {KEY_NAMES[label]}",
                    "Figs. 3d, S5, S6c", sp.plot_q_profiles(profile, column), profile, used(profile))
        _phase_diagram(report, finished, layers, key, used)
    _alpha_collapse(report, finished, layers, used)

    if key not in (None, "t_w") or grid_reason:
        reason = grid_reason or f"the sweep varies {KEY_NAMES[key]}, not t_w"
        report.skip("tau_l(t_w) and c*, C*, q*, Q* vs t_w", reason)
    elif taus.empty or taus.t_w.nunique() < 2:
        report.skip("tau_l(t_w) and c*, C*, q*, Q* vs t_w", "fewer than 2 waiting times measured")
    else:
        report.save("relaxation_vs_tw", "tau_l^c(t_w) and tau_l^C(t_w)", "Figs. 3b, S3",
                    sp.plot_relaxation_vs_tw(taus), taus, used(taus))
        if "tau_normalised" in taus:
            report.save("relaxation_normalised_vs_tw", "tau_l^c(t_w), tau_l^C(t_w) of the normalised c(t,t_w)/c(0,t_w)",
                        "Figs. 3b, S3 (normalised variant)", sp.plot_relaxation_vs_tw(taus, "tau_normalised"), taus,
                        used(taus))
        table = sp.starred_vs_tw(metrics)
        report.save("starred_vs_tw", "c*, C*, q*, Q* vs t_w", "Fig. 2h", sp.plot_starred_vs_tw(table), table,
                    used(table))


def _phase_diagram(report: Report, finished: pd.DataFrame, layers: pd.DataFrame, key: str | None,
                   used: Callable[[pd.DataFrame], list[str]]) -> None:
    title = "phase diagram and xi_s(ln alpha) fit"
    if key != "ln_alpha":
        report.skip(title, "ln alpha takes a single value")
        return
    xi = finished.loc[finished.xi_s.notna(), ["run", "ln_alpha", "xi_s", "xi_l"]]
    if xi.ln_alpha.round(9).nunique() < 2:
        report.skip(title, "fewer than 2 ln alpha values with q_l*")
        return
    fit = sp.xi_fit_table(xi)
    grid = layers[["run", "ln_alpha", "layer", "q_star", "q_star_normalised", "s2_star", "phase"]]
    report.save("phase_diagram", "ln alpha vs l coloured by q_l* (raw and self-normalised), 1/e boundary, "
                "collapsed layers, xi_s fit", "Figs. 1b, S5",
                sp.plot_phase_diagram(grid, xi, fit), grid, used(grid))
    xi.to_csv(report.out / "xi_s.csv", index=False)
    fit.to_csv(report.out / "xi_fit.csv", index=False)
    print("[tdlm-analyze] wrote xi_s.csv and xi_fit.csv "
          f"(slope {fit.slope.iloc[0]:.3g} +- {fit.slope_stderr.iloc[0]:.3g})", flush=True)


def _alpha_collapse(report: Report, finished: pd.DataFrame, layers: pd.DataFrame,
                    used: Callable[[pd.DataFrame], list[str]]) -> None:
    title = "alpha collapse: q_l* at one alpha and several (M, N) per data kind"
    if not collapse.is_collapse_sweep(finished):
        report.skip(title, "needs one alpha and one depth at >= 2 sizes (M, N)")
    elif layers.empty:
        report.skip(title, "no run spawned replicas (no layers.csv)")
    else:
        profiles = collapse.collapse_profiles(layers)
        statistics = collapse.collapse_statistics(profiles)
        report.save("alpha_collapse", title, "SI S3", plot_collapse(profiles, statistics), profiles,
                    used(profiles))
        statistics.to_csv(report.out / "alpha_collapse_statistics.csv", index=False)
        print("[tdlm-analyze] wrote alpha_collapse_statistics.csv", flush=True)


def _overlap_figures(report: Report, sweep_dir: Path, finished: pd.DataFrame) -> None:
    found = False
    for row in finished.itertuples(index=False):
        overlaps = load_overlaps(sweep_dir / row.run)
        if overlaps is None or overlaps["Q"].shape[0] == 0:
            continue
        found = True
        report.save(f"pq_{row.id}", f"P(Q_l^ab) per layer, {row.id}", "Figs. 4a,d, S7-S9",
                    sp.plot_pq_layers(overlaps), sp.pq_table(overlaps), [row.id])
        report.save(f"clustered_{row.id}", f"clustered Q_l^ab with dendrograms, {row.id}", "Fig. 4b,c,e,f",
                    sp.plot_clustered_layers(overlaps), sp.clustered_table(overlaps), [row.id])
    if not found:
        report.skip("P(Q_l^ab) and clustered overlap matrices", "no finished run saved overlaps.npz (needs replicas)")


def _index(sweep_dir: Path, runs: pd.DataFrame, report: Report) -> str:
    cols = ["id", "status", "data", "ln_alpha", "M", "N", "L", "T", "t_w", "test_accuracy_sign_final", "xi_s", "run"]
    lines = [f"# Analysis of `{sweep_dir}`", "", f"{len(runs)} runs; table: [runs.csv](runs.csv).", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in runs.reindex(columns=cols).itertuples(index=False):  # a damaged run has its name and status only
        cells = [f"{v:.4g}" if isinstance(v, float) else f"`{v}`" if c == "run" else str(v)
                 for c, v in zip(cols, row)]
        lines.append("| " + " | ".join(cells) + " |")
    not_done = runs[~runs.status.isin([FINISHED, DAMAGED])]
    if not not_done.empty:
        lines += ["", "Left out (not finished): " + ", ".join(f"{i} ({s})" for i, s in zip(not_done.id, not_done.status))]
    lines += ["", "## Made", ""]
    for name, title, paper, used in report.made:
        lines.append(f"- **{title}** ({paper}): [png]({name}.png), [pdf]({name}.pdf), [csv]({name}.csv); "
                     f"from {', '.join(used)}")
    lines += ["", "## Skipped", ""] + [f"- {title}: {reason}" for title, reason in report.skipped]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit status (0 on success)."""
    parser = argparse.ArgumentParser(prog="tdlm-analyze", description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", help="a multirun folder (or a single run folder)")
    parser.add_argument("--out", default=None, help="output folder (default: SWEEP_DIR/analysis)")
    args = parser.parse_args(argv)
    try:
        analyze(args.sweep_dir, args.out)
    except ValueError as err:
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

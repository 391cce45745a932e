"""tdlm-analyze on tiny real sweeps: the files it makes, and that its tables are the run outputs
(A*, xi_s, q_l*, tau, overlaps) and the xi_s fit is the least-squares line of the runs' own values."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tdlm_lightning.analysis.cli import main
from tdlm_lightning.analysis.phases import COLLAPSE_THRESHOLD

REPO = Path(__file__).resolve().parents[1]
SWEEPS = {"alpha": ["ln_alpha=1.0,1.5,2.0"], "t_w": ["replicas.t_w=0.2,0.5"]}


def make_tiny_sweeps(base: Path) -> dict[str, Path]:
    """Two smoke-preset sweeps under base (an ln alpha sweep and a t_w sweep), made once per test run.

    Shared with test_notebooks.py through pytest's base temp folder: a marker file says
    they are complete, so the second module reuses them instead of running them again.
    """
    dirs = {name: base / name for name in SWEEPS}
    if not (base / "complete").is_file():
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        procs = [subprocess.Popen([sys.executable, str(REPO / "train.py"), "-m", "experiment=smoke", *args,
                                   f"hydra.sweep.dir={dirs[name]}"], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for name, args in SWEEPS.items()]
        for p in procs:
            out = p.communicate(timeout=300)[0]
            assert p.returncode == 0, out[-3000:]
        (base / "complete").write_text("")
    return dirs


@pytest.fixture(scope="session")
def tiny_sweeps(tmp_path_factory) -> dict[str, Path]:
    return make_tiny_sweeps(tmp_path_factory.getbasetemp() / "tiny_sweeps")


@pytest.fixture(scope="module")
def analysed(tiny_sweeps, tmp_path_factory):
    out = tmp_path_factory.mktemp("analysis")
    for name, sweep in tiny_sweeps.items():
        assert main([str(sweep), "--out", str(out / name)]) == 0
    return {name: out / name for name in tiny_sweeps}


def _run_infos(sweep: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(sweep.glob("*/run.json"))]


def test_alpha_sweep_makes_the_figures_its_data_supports(analysed):
    out = analysed["alpha"]
    for name in ("final_vs_alpha", "training_vs_ln_alpha", "q_profiles_vs_ln_alpha", "phase_diagram",
                 "pq_run00", "clustered_run02"):
        for ext in ("png", "pdf", "csv"):
            assert (out / f"{name}.{ext}").stat().st_size > 0, f"{name}.{ext}"
    index = (out / "index.md").read_text()
    assert "[png](phase_diagram.png)" in index and "from run00, run01, run02" in index
    assert "tau_l(t_w) and c*, C*, q*, Q* vs t_w: the sweep varies ln alpha, not t_w" in index
    assert not (out / "relaxation_vs_tw.png").exists()


def test_final_table_and_xi_fit_are_the_runs_values(analysed, tiny_sweeps):
    infos = _run_infos(tiny_sweeps["alpha"])
    ln_alpha = [math.log(i["config"]["data"]["n_train"] / i["config"]["machine"]["width"]) for i in infos]
    xi_s = [i["summary"]["xi_s"] for i in infos]
    final = pd.read_csv(analysed["alpha"] / "final_vs_alpha.csv")
    np.testing.assert_allclose(final.ln_alpha, sorted(ln_alpha))
    by_alpha = sorted(zip(ln_alpha, infos))
    np.testing.assert_allclose(final.test_accuracy_sign_final, [i["summary"]["test_accuracy_sign_final"] for _, i in by_alpha])
    np.testing.assert_allclose(final.test_accuracy_tanh_final, [i["summary"]["test_accuracy_tanh_final"] for _, i in by_alpha])
    xi = pd.read_csv(analysed["alpha"] / "xi_s.csv")
    assert sorted(zip(xi.ln_alpha.round(9), xi.xi_s)) == sorted(zip(np.round(ln_alpha, 9), xi_s))
    fit = pd.read_csv(analysed["alpha"] / "xi_fit.csv").iloc[0]
    # The least-squares line by another implementation, its covariance scaled by the residuals / (n - 2).
    (slope, intercept), covariance = np.polyfit(ln_alpha, xi_s, 1, cov=True)
    for key, value in (("slope", slope), ("intercept", intercept), ("slope_stderr", math.sqrt(covariance[0, 0]))):
        assert fit[key] == pytest.approx(value, abs=1e-12), key


def test_phase_diagram_table_is_every_runs_layer_profile(analysed, tiny_sweeps):
    grid = pd.read_csv(analysed["alpha"] / "phase_diagram.csv")
    layers = pd.concat([pd.read_csv(p).assign(run=p.parent.name) for p in sorted(tiny_sweeps["alpha"].glob("*/layers.csv"))])
    merged = grid.assign(run=grid.run.map(lambda r: Path(r).name)).merge(layers, on=["run", "layer"])
    assert len(merged) == len(grid) == len(layers) == 3 * 3  # 3 runs x (L - 1 = 3) hidden layers
    np.testing.assert_array_equal(merged.q_star_x, merged.q_star_y)
    assert (merged.phase_x == merged.phase_y).all()
    # Both readings and the collapse test travel with the profile.
    for column in ("q_star_normalised", "s2_star"):
        np.testing.assert_array_equal(merged[f"{column}_x"], merged[f"{column}_y"])
    collapsed = grid.s2_star < COLLAPSE_THRESHOLD  # the phase rule: size first, then the self-normalised q*
    solid = ~collapsed & (grid.q_star_normalised >= 1 / math.e)
    assert (grid.phase == np.where(collapsed, "collapsed", np.where(solid, "solid", "liquid"))).all()
    profile = pd.read_csv(analysed["alpha"] / "q_profiles_vs_ln_alpha.csv")
    assert {"q_star", "q_star_normalised", "s2_star", "phase"} <= set(profile.columns)


def test_pq_histograms_are_normalised_and_split_by_pair_kind(analysed, tiny_sweeps):
    pq = pd.read_csv(analysed["alpha"] / "pq_run00.csv")
    n_s, n_r = 2, 3  # the smoke preset
    pairs = pq.groupby("pairs").n_pairs.first()
    assert pairs["all"] == n_s * n_r * (n_s * n_r - 1) // 2
    assert pairs["same sample"] == n_s * n_r * (n_r - 1) // 2
    for layer, rows in pq.groupby("layer"):
        total = rows[rows.pairs == "all"]
        assert ((total.bin_right - total.bin_left) * total.density).sum() == pytest.approx(1)
        parts = rows[rows.pairs != "all"].groupby("bin_left").density.sum()
        np.testing.assert_allclose(parts.to_numpy(), total.density.to_numpy(), rtol=1e-12, atol=1e-12)
    assert sorted(pq.layer.unique()) == [1, 2, 3, 4]  # Q_l for l = 1..L


def test_clustered_table_holds_the_saved_overlaps(analysed, tiny_sweeps):
    run = sorted(tiny_sweeps["alpha"].glob("0-*"))[0]
    with np.load(run / "overlaps.npz") as data:
        Q = data["Q"][-1]
    table = pd.read_csv(analysed["alpha"] / "clustered_run00.csv")
    np.testing.assert_allclose(table.Q, Q[table.layer - 1, table.replica_row, table.replica_col], rtol=1e-6)
    for _, rows in table.groupby("layer"):  # each layer's order is a permutation of the replicas
        assert sorted(rows[rows.row == 0].replica_col) == list(range(Q.shape[-1]))


def test_tw_sweep_gives_relaxation_and_starred_values_from_the_runs(analysed, tiny_sweeps):
    out = analysed["t_w"]
    taus = pd.read_csv(out / "relaxation_vs_tw.csv")
    stacked = pd.concat([pd.read_csv(p) for p in sorted(tiny_sweeps["t_w"].glob("*/relaxation.csv"))])
    np.testing.assert_array_equal(np.sort(taus.tau.fillna(-1)), np.sort(stacked.tau.fillna(-1)))
    assert sorted(taus.t_w.unique()) == [0.2, 0.5]
    starred = pd.read_csv(out / "starred_vs_tw.csv")
    assert set(starred.quantity) == {"c", "C", "q", "Q"} and sorted(starred.t_w.unique()) == [0.2, 0.5]
    # t* is the last time reached after the later t_w (t_max - 0.5), a measured point of that run's
    # curves, so the value there is the measured one exactly
    assert starred.t_star.iloc[0] == pytest.approx(0.5)
    late = sorted(tiny_sweeps["t_w"].glob("1-*"))[0]
    metrics = pd.read_csv(late / "metrics.csv")
    for quantity in ("c", "q"):
        curve = metrics[(metrics.quantity == quantity) & (metrics.layer == 0)].sort_values("t")
        got = starred[(starred.quantity == quantity) & (starred.t_w == 0.5)].value.iloc[0]
        assert got == pytest.approx(curve["mean"].iloc[-1], rel=1e-12)
    assert "E* and A* vs ln alpha: ln alpha takes a single value" in (out / "index.md").read_text()


def test_unfinished_and_not_started_runs_are_listed_not_fatal(tiny_sweeps, tmp_path):
    sweep = tmp_path / "sweep"
    shutil.copytree(tiny_sweeps["alpha"], sweep)
    info_path = next(sweep.glob("1-*/run.json"))
    info = json.loads(info_path.read_text())
    del info["summary"]
    info_path.write_text(json.dumps(info))  # as a run killed during training leaves it
    next(sweep.glob("2-*/run.json")).unlink()  # as a job rejected before training leaves it
    assert main([str(sweep), "--out", str(tmp_path / "out")]) == 0
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert list(runs.status) == ["finished", "unfinished", "not_started"]
    index = (tmp_path / "out" / "index.md").read_text()
    assert "run01 (unfinished), run02 (not_started)" in index
    # One finished run left: nothing varies, so the ln alpha figures have a single value to draw.
    assert "phase diagram and xi_s(ln alpha) fit: ln alpha takes a single value" in index


def test_missing_sweep_dir_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "nowhere")])
    assert exc.value.code == 2 and "sweep_dir" in capsys.readouterr().err


def test_starred_values_interpolate_linearly_in_ln_t():
    """A curve linear in ln t (the aging form c ~ a - b ln t) is read exactly between its points;
    outside the measured range there is no value (no extrapolation)."""
    from tdlm_lightning.analysis.plots.sweep import value_at

    t = np.array([1.0, 10.0, 100.0])
    y = 0.9 - 0.1 * np.log(t)
    assert value_at(t, y, 30.0) == pytest.approx(0.9 - 0.1 * math.log(30.0), rel=1e-12)
    assert math.isnan(value_at(t, y, 200.0)) and math.isnan(value_at(t, y, 0.5))

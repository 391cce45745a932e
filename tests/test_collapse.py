"""The alpha-collapse test: its statistics on a case with a known answer, and tdlm-analyze's figure
on a sweep folder of one alpha at two sizes and two data kinds."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
from scipy import stats

from tdlm_lightning.analysis.cli import main
from tdlm_lightning.analysis.collapse import collapse_statistics
from tdlm_lightning.analysis.run_summary import LAYER_COLUMNS

# q_l* +- sem of layers 1, 2 at two sizes: layer 1 differs by 0.2 between sizes with sems 0.1, layer 2 agrees.
PROFILES = {(40, 4): ([0.2, 0.5], [0.1, 0.05]), (80, 8): ([0.4, 0.5], [0.1, 0.05])}


def _profiles(data: str) -> pd.DataFrame:
    rows = [{"data": data, "M": m, "N": n, "run": f"{data}{n}", "layer": layer + 1, "q_star": q[layer],
             "q_star_sem": sem[layer]} for (m, n), (q, sem) in PROFILES.items() for layer in range(2)]
    return pd.DataFrame(rows)


def test_the_spread_between_sizes_is_set_against_their_error_bars():
    table = collapse_statistics(_profiles("random")).set_index("layer")
    # Layer 1: weighted mean 0.3, chi2 = 2 (0.1 / 0.1)^2 = 2 on 1 dof; std of (0.2, 0.4) = 0.1 sqrt(2); rms sem 0.1.
    assert table.loc[1, "chi2"] == pytest.approx(2.0)
    assert table.loc[1, "spread"] == pytest.approx(0.1 * math.sqrt(2)) and table.loc[1, "error"] == pytest.approx(0.1)
    assert table.loc[1, "spread_over_error"] == pytest.approx(math.sqrt(2))
    assert table.loc[1, "p_value"] == pytest.approx(stats.chi2.sf(2.0, 1))
    assert table.loc[2, "chi2"] == 0 and table.loc[2, "spread"] == 0  # equal profiles collapse exactly
    assert table.loc[0, "chi2"] == pytest.approx(2.0) and table.loc[0, "dof"] == 2
    assert table.loc[0, "p_value"] == pytest.approx(stats.chi2.sf(2.0, 2))


def test_one_sample_error_bars_give_no_chi_square():
    profiles = _profiles("mnist").assign(q_star_sem=float("nan"))
    table = collapse_statistics(profiles)
    assert table.chi2.isna().all() and table.p_value.isna().all()


def _fake_run(folder, data: str, m: int, n: int) -> None:
    """A finished run's run.json and layers.csv, as a run writes them (no trajectory needed here)."""
    folder.mkdir(parents=True)
    config = {"data": {"kind": data, "n_train": m}, "machine": {"width": n, "depth": 3},
              "dynamics": {"temperature": 1e-5}, "replicas": {"n_samples": 2, "n_replicas": 4, "t_w": 1.0},
              "t_max": 2.0, "seed": 0}
    (folder / "run.json").write_text(json.dumps({"config": config, "summary": {"xi_s": 2, "xi_l": 1}}))
    q, sem = PROFILES[(m, n)]
    layers = pd.DataFrame({"layer": [1, 2], "q_star": q, "q_star_sem": sem})
    layers.reindex(columns=LAYER_COLUMNS).assign(phase="solid").to_csv(folder / "layers.csv", index=False)


def test_tdlm_analyze_draws_the_collapse_of_a_one_alpha_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    for job, (data, (m, n)) in enumerate((d, size) for d in ("random", "mnist") for size in PROFILES):
        _fake_run(sweep / f"{job}-data={data},machine.width={n}", data, m, n)
    assert main([str(sweep), "--out", str(tmp_path / "out")]) == 0
    out = tmp_path / "out"
    assert (out / "alpha_collapse.png").is_file() and "alpha collapse" in (out / "index.md").read_text()
    drawn = pd.read_csv(out / "alpha_collapse.csv")
    assert sorted(drawn.data.unique()) == ["mnist", "random"] and len(drawn) == 8
    statistics = pd.read_csv(out / "alpha_collapse_statistics.csv")
    for data in ("mnist", "random"):  # the same profiles for both kinds: the chi2 worked out above
        chi2 = statistics[statistics.data == data].set_index("layer").chi2
        assert chi2.to_dict() == pytest.approx({0: 2.0, 1: 2.0, 2: 0.0})

"""TensorBoard's HParams tab: after a 2-run sweep, every run's event files hold the hparams plugin's
experiment and session with its key config, and the summary metrics as scalars."""

from __future__ import annotations

import math

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from tdlm_lightning.lightning.hparams import METRICS
from tdlm_lightning.run import build_run, execute


def _hparams_data(folder) -> tuple[dict[str, plugin_data_pb2.HParamsPluginData], EventAccumulator]:
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    content = events.PluginTagToContent("hparams")
    return {tag: plugin_data_pb2.HParamsPluginData.FromString(raw) for tag, raw in content.items()}, events


def test_a_sweep_shows_its_config_and_summary_in_the_hparams_tab(tiny_config, tmp_path):
    summaries = {}
    for job, alpha in enumerate((5, 10)):  # the two points of `-m alpha=5,10`, each in its own folder
        run = build_run(tiny_config(f"alpha={alpha}", "data=random", "logger.tensorboard=true", "t_max=0.3"),
                        tmp_path / f"{job}-alpha={alpha}")
        summaries[alpha] = (run.run_dir, execute(run))
    for alpha, (run_dir, summary) in summaries.items():
        data, events = _hparams_data(run_dir / "tensorboard")
        assert set(data) == {"_hparams_/experiment", "_hparams_/session_start_info", "_hparams_/session_end_info"}
        experiment = data["_hparams_/experiment"].experiment
        assert [m.name.tag for m in experiment.metric_infos] == list(METRICS.values())
        assert {"alpha", "L", "T", "N", "M", "friction", "seed", "data"} <= {h.name for h in experiment.hparam_infos}
        hparams = data["_hparams_/session_start_info"].session_start_info.hparams
        assert hparams["alpha"].number_value == alpha and hparams["M"].number_value == 20
        assert hparams["N"].number_value == 20 // alpha and hparams["L"].number_value == 4
        assert hparams["data"].string_value == "random" and hparams["T"].number_value == 1e-5
        assert math.isnan(hparams["t_w"].number_value)  # no replicas: no t_w, and no xi_s
        # The metrics the session was registered with are logged, at the final MD step, with the summary's
        # values (NaN for xi_s, xi_l, which need replicas).
        for key, tag in METRICS.items():
            (scalar,) = events.Scalars(tag)
            assert scalar.step == summary["md_steps"]
            assert scalar.value == pytest.approx(summary.get(key, math.nan), rel=1e-6, nan_ok=True), tag
        assert not math.isnan(events.Scalars("hparams/A_star_sign")[0].value)

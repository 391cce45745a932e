"""The Custom Scalars layout a run writes: one chart a quantity and layer with the curves of every t_w."""

from __future__ import annotations

import re

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2, metadata

from tdlm_lightning.io.tensorboard_layout import AGING_QUANTITIES
from tdlm_lightning.run import build_run, execute

DEPTH = 4
WAITING_TIMES = ("0.1", "0.2")  # observe.t_w_auto and the replica spawn's t_w


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A tiny run with two waiting times: its layout and the scalar tags it logged."""
    from conftest import TINY, compose

    cfg = compose(TINY + [f"machine.depth={DEPTH}", "replicas.n_replicas=2", "replicas.t_w=0.2",
                          "observe.t_w_auto=[0.1]", "logger.tensorboard=true"])
    run_dir = tmp_path_factory.mktemp("layout")
    execute(build_run(cfg, run_dir))
    events = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"tensors": 0, "scalars": 0})
    events.Reload()
    (config,) = events.Tensors(metadata.CONFIG_SUMMARY_TAG)
    layout = layout_pb2.Layout.FromString(config.tensor_proto.string_val[0])
    charts = {chart.title: list(chart.multiline.tag) for category in layout.category for chart in category.chart}
    return charts, events.Tags()["scalars"]


def matches(regexes: list[str], tags: list[str]) -> list[str]:
    return sorted(tag for tag in tags if any(re.search(r, tag) for r in regexes))


def test_every_aging_curve_is_on_exactly_one_chart(logged):
    charts, tags = logged
    aging = [tag for tag in tags if tag.startswith("aging_")]
    assert aging
    for tag in aging:
        assert len([title for title, regexes in charts.items() if matches(regexes, [tag])]) == 1, tag
    assert matches(sum(charts.values(), []), tags) == sorted(aging)  # the MD-step curves stay off them


def test_a_chart_holds_every_waiting_time_of_its_quantity_and_layer(logged):
    charts, tags = logged
    assert charts["c global"] and matches(charts["c global"], tags) == [f"aging_c/tw={t_w}/global"
                                                                        for t_w in WAITING_TIMES]
    assert matches(charts["C l04"], tags) == [f"aging_C/tw={t_w}/l04" for t_w in WAITING_TIMES]
    assert matches(charts["q_normalised l03"], tags) == ["aging_q_normalised/tw=0.2/l03"]  # not q's chart
    assert matches(charts["q l03"], tags) == ["aging_q/tw=0.2/l03"]
    for quantity, (_, per_weight_layer) in AGING_QUANTITIES.items():
        layers = DEPTH + 1 if per_weight_layer else DEPTH  # with the global average
        assert len([title for title in charts if title.split()[0] == quantity]) == layers, quantity

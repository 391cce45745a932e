"""TensorBoard's Custom Scalars tab of a run: the aging curves of every t_w on one chart.

The correlation monitor logs each aging curve as its own scalar, `aging_<quantity>/tw=<t_w>/<layer>`
(layer `global` or `l01`, `l02`, ...), against the step round(100 log10 t) (`md.clock.log_time_index`:
100 steps a decade of t = time since t_w), so the Scalars tab shows one card per waiting time. The
layout written here gathers them: one chart a quantity and layer whose regex matches the tag of
every t_w, in this run and in every other run TensorBoard reads with it (a sweep over t_w), as in
the paper's aging plots of c, C (Fig. 2g-h) and q, Q (Fig. 3).
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

AGING_QUANTITIES = {  # quantity -> (what it correlates, whether it has a value per weight layer l = 1..L)
    "c": ("spin auto-correlation c_l(t_w + t, t_w)", False),
    "C": ("weight auto-correlation C_l(t_w + t, t_w)", True),
    "q": ("replica spin overlap q_l(t_w + t)", False),
    "q_normalised": ("self-normalised replica spin overlap", False),
    "Q": ("replica weight overlap Q_l(t_w + t)", True),
    "q_test": ("overlap of the test-time representations", False),
}
"""The quantities logged on the log-t axis; spin quantities have the hidden layers l = 1..L-1."""


def layer_label(layer: int) -> str:
    """The tags' layer part: `global` for the average over layers (0), else `l01`, `l02`, ..."""
    return "global" if layer == 0 else f"l{layer:02d}"


def aging_layout(depth: int) -> dict[str, dict[str, list]]:
    """The Custom Scalars layout of a machine of `depth` layers: a category a quantity, a multiline
    chart a layer (global first) whose one regex takes every t_w."""
    layout = {}
    for quantity, (meaning, per_weight_layer) in AGING_QUANTITIES.items():
        layers = range(depth + 1 if per_weight_layer else depth)
        layout[f"aging {quantity}: {meaning} against 100 log10 t"] = {
            f"{quantity} {layer_label(layer)}": ["Multiline", [rf"^aging_{quantity}/tw=[^/]+/{layer_label(layer)}$"]]
            for layer in layers}
    return layout


def write_aging_layout(log_dir: str | Path, depth: int) -> None:
    """Write `aging_layout(depth)` as an event file of its own into the run's TensorBoard folder."""
    with SummaryWriter(str(log_dir), filename_suffix=".layout") as writer:
        writer.add_custom_scalars(aging_layout(depth))

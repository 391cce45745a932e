"""What a run prints: the third-party lines it keeps off the console, and the table it ends with.

run.json keeps the full summary; the console gets E/E0 and both test accuracies, the layer
profile at t* (q_l*, its self-normalised value, <S_l^2> and the phase of `analysis.phases`) and
where the outputs are.
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any


@functools.cache
def quiet_third_party() -> None:
    """Drop two lines a run would otherwise print on every start, each matched narrowly:

    * Lightning's info line advertising its cloud logger, printed for every Trainer without one
      (a run logs into its own directory);
    * the FutureWarning torch raises when Lightning's `utilities._pytree` builds a `LeafSpec`,
      which Lightning does for every training loader (its code, not a call of ours).
    """
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(
        lambda record: not record.getMessage().startswith("💡 Tip:"))
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                            category=FutureWarning, module=r"lightning\.pytorch\.utilities\._pytree")


def _number(value: Any, sem: Any = None, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec) if sem is None else f"{value:{spec}} ± {sem:.2g}"


def summary_table(summary: Mapping[str, Any], run_dir: str | Path) -> str:
    """The end of a run's console: the final E/E0 and test accuracies, the layer profile at t*
    (where replicas were spawned) and the run directory."""
    lines = [f"finished {summary['md_steps']} MD steps (t = {summary['time']:g}) in {summary['wall_seconds']:.1f} s, "
             f"{summary['steps_per_second']:.3g} steps/s"]
    for label, key in (("E/E0", "energy_ratio_final"), ("A_sign", "test_accuracy_sign_final"),
                       ("A_tanh", "test_accuracy_tanh_final")):
        lines.append(f"  {label:<7}{_number(summary.get(key), summary.get(f'{key}_sem'))}")
    if "q_star" in summary:
        lines.append(f"  {'layer':<7}{'q*':>8}{'q*/sqrt(q^aa q^bb)':>20}{'<S^2>':>8}  phase")
        for layer, q in summary["q_star"].items():
            numbers = (q, summary["q_star_normalised"][layer], summary["s2_star"][layer])
            q, normalised, s2 = (_number(x, spec=".4f") for x in numbers)
            lines.append(f"  {layer:<7}{q:>8}{normalised:>20}{s2:>8}  {summary['phase'][layer]}")
    lines.append(f"outputs in {run_dir} (run.json holds the full summary)")
    return "\n".join(lines)

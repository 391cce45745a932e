"""Every matplotlib figure of the package: a run's (`run`), a sweep's (`sweep`), the overlap
structure (`overlaps`), the alpha-collapse test (`collapse`) and the temperature protocols
(`protocols`).

Figures are `matplotlib.figure.Figure` objects made without pyplot (`subplots`), so importing
these modules picks no backend and keeps no global figure state (nothing to close): where a
figure is saved, `Figure.savefig` picks the canvas of the file's format (Agg for PNG).
"""

from __future__ import annotations

import math
from typing import Any

from matplotlib.figure import Figure

INV_E = 1 / math.e
"""The 1/e line of the relaxation times and of the liquid-solid rule."""


def subplots(*grid: int, figsize: tuple[float, float], **kwargs: Any) -> tuple[Figure, Any]:
    """`pyplot.subplots` without pyplot: a figure of `figsize` inches and its axes (`Figure.subplots`)."""
    figure = Figure(figsize=figsize)
    return figure, figure.subplots(*grid, **kwargs)

"""Elastic hard walls: specular reflection of positions into an open box (low, high).

A particle that leaves the box during a drift is folded back with period 2w (w = high - low),
the exact trajectory of a free flight between two mirrors, and its velocity is flipped when it
hit the walls an odd number of times. Nothing is clamped onto a wall: that would pile
probability mass there. The fold is elementwise and branch-free (no host synchronisation), so
it can run inside a CUDA graph or a compiled region.
"""

from __future__ import annotations

from functools import lru_cache

import torch

__all__ = ["interior", "reflect_", "reflect_once_", "reflect_workspace"]

Workspace = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def reflect_workspace(x: torch.Tensor) -> Workspace:
    """Three scratch buffers shaped like ``x`` for :func:`reflect_`."""
    return torch.empty_like(x), torch.empty_like(x), torch.empty_like(x)


@lru_cache(maxsize=64)
def interior(low: float, high: float, dtype: torch.dtype) -> tuple[float, float]:
    """The representable values of ``dtype`` just inside (low, high)."""
    lo, hi = torch.tensor([low, high], dtype=dtype)
    return torch.nextafter(lo, hi).item(), torch.nextafter(hi, lo).item()


def reflect_(
    x: torch.Tensor,
    v: torch.Tensor,
    low: float,
    high: float,
    *,
    work: Workspace | None = None,
) -> None:
    """Reflect ``x`` specularly into the open interval (low, high) in place; flip ``v`` to match.

    Elements strictly inside are left bit-for-bit unchanged. ``work`` are preallocated buffers
    from :func:`reflect_workspace`; without them three temporaries are allocated. Only cheap
    float kernels are used (no comparisons, masks or remainder, which are several times slower
    on CPU).
    """
    if not low < high:
        raise ValueError(f"bounds: need low < high, got ({low!r}, {high!r})")
    if x.shape != v.shape or x.dtype != v.dtype:
        raise ValueError(f"v ({tuple(v.shape)}, {v.dtype}) must match x ({tuple(x.shape)}, {x.dtype})")
    wall, u, q = reflect_workspace(x) if work is None else work
    width = high - low
    # Overshoot e = x - clamp(x) is exactly 0 inside, > 0 beyond high, < 0 below low. With
    # u = e/(2w) and q = u - round(u) in [-1/2, 1/2] the folded position is
    # wall - sign(u) * 2w|q|, and the number of bounces is odd exactly when u*q > 0.
    torch.clamp(x, low, high, out=wall)
    torch.sub(x, wall, out=u).mul_(0.5 / width)
    torch.round(u, out=q)
    torch.sub(u, q, out=q)
    torch.copysign(q, u, out=u)  # u <- sign(u)|q|; +0 inside, so the next line returns x there
    torch.add(wall, u, alpha=-2.0 * width, out=x)
    q.mul_(u).sign_().clamp_min_(0.0)  # 1 on an odd number of bounces, else 0
    v.addcmul_(v, q, value=-2.0)
    # A fold that rounds exactly onto (or just beyond) a wall, or a particle that landed on it,
    # is moved to the nearest representable interior value, so positions stay in the OPEN
    # interval. This moves values by round-off only and leaves interior values alone.
    lo_in, hi_in = interior(low, high, x.dtype)
    x.clamp_(lo_in, hi_in)


def reflect_once_(x: torch.Tensor, v: torch.Tensor, low: float, high: float, wall: torch.Tensor,
                  flip: torch.Tensor) -> None:
    """`reflect_` for coordinates that overshoot a wall by less than the box width (one bounce).

    Five kernels instead of a dozen, with the same numbers: the mirror image 2 wall - x
    (`lerp_` with weight 2 rounds once, as `reflect_` does) and v flipped where x was outside.
    The caller guarantees the precondition (low - w < x < high + w); ``wall`` and ``flip`` are
    scratch buffers shaped like ``x``.
    """
    torch.clamp(x, low, high, out=wall)
    torch.ne(x, wall, out=flip)  # 1.0 outside the box, 0.0 inside (or on a wall)
    x.lerp_(wall, 2.0)           # x + 2 (wall - x): unchanged inside
    v.addcmul_(v, flip, value=-2.0)
    lo_in, hi_in = interior(low, high, x.dtype)
    x.clamp_(lo_in, hi_in)

"""Elastic hard walls: specular reflection of positions into an open box (low, high).

The physics (a fold with period 2w, w = high - low, the velocity flipped on an odd number of
bounces, nothing clamped onto a wall) is in docs/conventions.md, "Walls". The fold is
elementwise and branch-free (no host synchronisation), so it can run inside a CUDA graph or a
compiled region.
"""

from __future__ import annotations

from functools import lru_cache

import torch

__all__ = ["Scratch", "fold_", "interior", "reflect_", "reflect_workspace"]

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


class Scratch:
    """Flat scratch buffers for `reflect_` (one set per dtype and device), reused from step to step."""

    def __init__(self) -> None:
        self._work: dict[tuple[torch.dtype, torch.device], Workspace] = {}

    def workspace(self, like: torch.Tensor, numel: int) -> Workspace:
        """Three flat buffers of ``like``'s dtype and device, of at least ``numel`` elements."""
        key = (like.dtype, like.device)
        work = self._work.get(key)
        if work is None or work[0].numel() < numel:
            work = self._work[key] = reflect_workspace(like.new_empty(numel))
        return work


CPU_CHUNK = 1 << 16
"""Elements per pass of the fold on CPU: its scratch stays in cache."""
DEVICE_CHUNK = 1 << 22
"""Elements per pass elsewhere: large enough to be bandwidth-bound rather than launch-bound, while
the scratch stays 48 MB (float32) instead of three copies of the state."""
ROW = 128
"""Row length of the host-side box check of a large tensor: only rows holding a leaver are folded."""
MIN_ROWS = 512


def fold_(x: torch.Tensor, v: torch.Tensor, low: float, high: float, scratch: Scratch | None = None, *,
          sync: bool = False) -> None:
    """`reflect_` of x, v, with the numbers of `reflect_` on the whole tensors.

    Contiguous tensors are folded in passes of `CPU_CHUNK` (`DEVICE_CHUNK`) elements with ``scratch``'s buffers.
    ``sync=True`` (CPU, where a host sync is free and a full pass is not) first reads minima and
    maxima, per row of `ROW` elements on a large tensor, and folds nothing when every coordinate
    is inside, or only the rows holding a leaver when those are few. Without it no value is read
    on the host, so the fold can be captured in a CUDA graph.
    """
    if not (x.is_contiguous() and v.is_contiguous()):
        reflect_(x, v, low, high)
        return
    scratch = Scratch() if scratch is None else scratch
    flat_x, flat_v = x.view(-1), v.view(-1)
    n_rows = flat_x.numel() // ROW
    if not sync or n_rows < MIN_ROWS:
        if sync:
            x_min, x_max = (t.item() for t in torch.aminmax(flat_x))
            if low < x_min and x_max < high:  # a NaN fails both: folded (and stays NaN)
                return
        _fold_chunks(flat_x, flat_v, low, high, scratch)
        return
    body = n_rows * ROW
    rows_x, rows_v = flat_x[:body].view(n_rows, ROW), flat_v[:body].view(n_rows, ROW)
    inside = torch.logical_and(rows_x.amin(dim=1) > low, rows_x.amax(dim=1) < high)  # NaN rows: outside
    tail_x, tail_v = flat_x[body:], flat_v[body:]
    leavers = torch.logical_not(inside).nonzero().squeeze(1)
    if 4 * leavers.numel() > n_rows:
        _fold_chunks(flat_x, flat_v, low, high, scratch)
        return
    if leavers.numel():
        x_out, v_out = rows_x[leavers], rows_v[leavers]
        _fold_chunks(x_out.view(-1), v_out.view(-1), low, high, scratch)
        rows_x.index_copy_(0, leavers, x_out)
        rows_v.index_copy_(0, leavers, v_out)
    if tail_x.numel():
        _fold_chunks(tail_x, tail_v, low, high, scratch)


def _fold_chunks(x: torch.Tensor, v: torch.Tensor, low: float, high: float, scratch: Scratch) -> None:
    """`reflect_` over flat x, v in passes of at most `CPU_CHUNK` (`DEVICE_CHUNK`) elements."""
    chunk = min(x.numel(), CPU_CHUNK if x.device.type == "cpu" else DEVICE_CHUNK)
    if chunk == 0:
        return
    work = scratch.workspace(x, chunk)
    for start in range(0, x.numel(), chunk):
        xc = x[start : start + chunk]
        n = xc.numel()
        reflect_(xc, v[start : start + chunk], low, high, work=(work[0][:n], work[1][:n], work[2][:n]))

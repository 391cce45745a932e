"""Tensors packed back to back in one flat buffer, so an elementwise update is one kernel, not one per tensor.

A model whose parameters (and gradients) are views of one flat buffer, in order, lets
`LangevinOptimizer` run each operation of its step once over the whole span instead of once
per parameter: on CPU at small sizes the per-kernel cost, not the arithmetic, dominates.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["FlatSpans", "pack", "packed_empty_like", "span"]


def packed_empty_like(tensors: list[Tensor]) -> list[Tensor]:
    """Uninitialised contiguous tensors shaped like ``tensors``, views of one flat buffer in order."""
    flat = torch.empty(sum(t.numel() for t in tensors), dtype=tensors[0].dtype, device=tensors[0].device)
    return [chunk.view(t.shape) for chunk, t in zip(flat.split([t.numel() for t in tensors]), tensors)]


def pack(tensors: list[Tensor]) -> list[Tensor]:
    """Copies of ``tensors`` (one dtype and device) that are views of one flat buffer, in order."""
    views = packed_empty_like(tensors)
    for view, t in zip(views, tensors):
        view.copy_(t)
    return views


def span(tensors: list[Tensor]) -> Tensor | None:
    """The 1-D tensor covering ``tensors`` when they lie back to back in one storage, else None."""
    first = tensors[0]
    storage = first.untyped_storage()
    start = end = first.storage_offset()
    for t in tensors:
        if (t.dtype != first.dtype or not t.is_contiguous() or t.storage_offset() != end
                or t.untyped_storage().data_ptr() != storage.data_ptr()):
            return None
        end += t.numel()
    return torch.empty(0, dtype=first.dtype, device=first.device).set_(storage, start, (end - start,))


class FlatSpans:
    """A cache of `span` results keyed by the tensors' addresses.

    A cached span holds its storage alive, so an address in the cache cannot be reused by
    another allocation; the cache is emptied when it grows past a few layouts (after a reshape).
    """

    def __init__(self, max_layouts: int = 16) -> None:
        self._spans: dict[tuple, Tensor | None] = {}
        self._max_layouts = max_layouts

    def __call__(self, tensors: list[Tensor]) -> Tensor | None:
        """One flat tensor over ``tensors`` (same memory) if they are packed in order, else None."""
        key = tuple((t.data_ptr(), t.numel(), t.is_contiguous()) for t in tensors)
        if key not in self._spans:
            if len(self._spans) >= self._max_layouts:
                self._spans.clear()
            self._spans[key] = span(tensors)
        return self._spans[key]

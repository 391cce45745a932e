"""The first layer's two products for two-valued images, as sums over each image's marked pixels.

Binarised MNIST takes two values, u and m, and the rarer one (ink: ~13% of the pixels of 0s
and 1s) is "marked". With B the 0/1 marks and c_k the value of a pixel that is the same in every
image (u for the others), S_0 = base + (m - u) B, so

    h_mu,i     = sum_k base_k J_ik + (m - u) sum_{k marked in mu} J_ik
    dE/dJ_ik   = c_k sum_mu d_mu,i                                  (k constant)
               = u sum_mu d_mu,i + (m - u) sum_{mu: k marked} d_mu,i  (k varying).

The sums over marks are gathers of rows, a few times cheaper than the dense GEMMs at MNIST's
density (`marked_pixels.c`, compiled by `tdlm_lightning.native`). Each sum is taken in list
order with one rounding per addition, so, unlike a BLAS GEMM, the result is the same on every
CPU; it differs from the dense products by float round-off. The kernel is used only where a
probe shows it equal, bit for bit, to `ordered_sums`, the same sums written with torch
additions; elsewhere (no compiler, TDLM_NATIVE=0, CUDA) the dense products run.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from tdlm_lightning import native

__all__ = ["MAX_MARKED_SHARE", "MarkLists", "MarkedPixels", "MarkedSums", "group_lists", "marked_kernel_mismatch",
           "ordered_sums", "verified_marked_kernel"]

SOURCE = "marked_pixels.c"
DTYPES = {torch.float32: 0, torch.float64: 1}
MAX_MARKED_SHARE = 0.35
"""Above this share of marked pixels the GEMMs run instead. Both products, M = 2000, 784 random
pixels, 80 columns: the gathers 1.8x faster at 20%, 1.5-1.6x at 30-35%, 0.7x at 45%."""
MIN_ADDS_PER_THREAD = 1 << 21
"""Row additions per extra thread below which a call stays on one thread (~80 us of work here,
against ~50 us to start and join a thread): the issue's size (16M a call) splits, the default
run's (0.4M) does not."""


class MarkLists(NamedTuple):
    """Index lists grouped for the kernel: group g's lists are idx[start[g] * group : start[g + 1] * group],
    one index per list of the group at each position, padded at the end with `zero` (the index of
    the source's zero row, after its last); rows[g * group + r] is the output row of slot r (-1 for
    an empty slot)."""

    start: Tensor  # int64 [n_groups + 1]
    idx: Tensor    # int32, position-major within a group
    rows: Tensor   # int32 [n_groups * group]
    group: int
    zero: int
    n_out: int     # 1 + the largest output row

    def plain(self) -> list[tuple[int, np.ndarray]]:
        """(output row, list) for every list, the padding left out."""
        out = []
        for g in range(self.start.numel() - 1):
            block = self.idx[self.start[g] * self.group:self.start[g + 1] * self.group].view(-1, self.group).numpy()
            for slot in range(self.group):
                row = int(self.rows[g * self.group + slot])
                if row >= 0:
                    members = block[:, slot]
                    out.append((row, members[members != self.zero]))
        return out


def group_lists(lists: list[np.ndarray], zero: int, group: int, targets: list[int] | None = None) -> MarkLists:
    """Group the lists by `group`, longest first (so little padding), padding with `zero`; list o
    sums into output row targets[o] (default o). Every index must be a source row, in [0, zero)."""
    targets = list(range(len(lists))) if targets is None else targets
    if len(targets) != len(lists) or any(len(members) and not 0 <= min(members) <= max(members) < zero
                                         for members in lists):
        raise ValueError(f"lists must name source rows 0..{zero - 1}, one output row each")
    order = sorted(range(len(lists)), key=lambda o: -len(lists[o]))
    start, idx, rows = [0], [], []
    for first in range(0, len(order), group):
        members = order[first:first + group]
        length = max(len(lists[o]) for o in members)
        block = np.full((length, group), zero, dtype=np.int32)
        for slot, o in enumerate(members):
            block[:len(lists[o]), slot] = lists[o]
        idx.append(block.ravel())
        rows += [targets[o] for o in members] + [-1] * (group - len(members))
        start.append(start[-1] + length)
    idx_all = np.concatenate(idx) if idx else np.zeros(0, dtype=np.int32)
    return MarkLists(torch.tensor(start, dtype=torch.int64), torch.from_numpy(idx_all),
                     torch.tensor(rows, dtype=torch.int32), group, zero, max(targets, default=-1) + 1)


def ordered_sums(lists: MarkLists, src: Tensor, offset: Tensor, scale: float) -> Tensor:
    """What the kernel computes, list by list with torch additions and without the padding:
    offset + scale * the sum of src[list] in list order, in the list's output row (slow: for
    probes and tests; rows no list names are 0)."""
    out = torch.zeros(lists.n_out, src.shape[1], dtype=src.dtype)
    for row, members in lists.plain():
        acc = torch.zeros(src.shape[1], dtype=src.dtype)
        for k in members:
            acc = acc + src[int(k)]
        out[row] = torch.add(offset, acc, alpha=scale)
    return out


class MarkedSums:
    """The compiled kernel of `marked_pixels.c` (CPU float32/64)."""

    def __init__(self, library: native.Library) -> None:
        self.path = library.path
        handle = library.handle
        handle.tdlm_marked_group.restype = ctypes.c_int
        handle.tdlm_marked_lanes.restype = ctypes.c_long
        handle.tdlm_marked_lanes.argtypes = [ctypes.c_int]
        self.group = handle.tdlm_marked_group()
        self.lanes = {dtype: handle.tdlm_marked_lanes(code) for dtype, code in DTYPES.items()}
        self._sums = handle.tdlm_marked_sums
        self._sums.restype = None
        self._sums.argtypes = [ctypes.c_int, *(ctypes.c_void_p for _ in range(3)), ctypes.c_long, ctypes.c_void_p,
                               ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p,
                               ctypes.c_long, ctypes.c_long, ctypes.c_int]

    def room(self, dtype: torch.dtype) -> int:
        """Elements a source buffer needs past its zero row (the row after its last)."""
        return self.lanes[dtype]

    def __call__(self, lists: MarkLists, src: Tensor, offset: Tensor, scale: float, out: Tensor,
                 threads: int | None = None) -> None:
        """out[target of list o] = offset + scale * (the sum of the src rows list o names): src [n, W]
        contiguous, followed in its storage by a zero row and `room` more elements (`_with_room`);
        out [n_out, W] with any strides. On ``threads`` threads (default: `native.kernel_threads()`,
        one per MIN_ADDS_PER_THREAD additions); the result is the same on any number."""
        W = src.shape[1]
        if not (src.is_contiguous() and src.untyped_storage().nbytes() >= (src.storage_offset() + src.numel() + W
                + self.room(src.dtype)) * src.element_size() and offset.is_contiguous() and offset.numel() == W
                and out.shape[1] == W and src.dtype == offset.dtype == out.dtype and src.dtype in DTYPES
                and lists.zero == src.shape[0] and lists.n_out <= out.shape[0]):
            raise ValueError("marked sums need lists made for this source and output, a contiguous source with "
                             "its zero row and room after it, and one dtype")
        if threads is None:
            threads = max(1, min(native.kernel_threads(), lists.idx.numel() * W // MIN_ADDS_PER_THREAD))
        self._sums(DTYPES[src.dtype], lists.start.data_ptr(), lists.idx.data_ptr(), lists.rows.data_ptr(),
                   lists.start.numel() - 1, src.data_ptr(), W, W, offset.data_ptr(), scale, out.data_ptr(),
                   out.stride(0), out.stride(1), threads)


def _with_room(rows: int, width: int, room: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """A zeroed buffer [rows + 1, width] (its last row the zero row) with `room` elements after it,
    and the view of its first `rows` rows."""
    storage = torch.zeros((rows + 1) * width + room, dtype=dtype)
    return storage, storage[: rows * width].view(rows, width)


class MarkedPixels:
    """The images' marks (see the module docstring) and the buffers the two products use.

    `of` gives None where the images are not two-valued or their rarer value is not rare enough.
    """

    def __init__(self, images: Tensor, constant: Tensor, marked_value: float, unmarked_value: float,
                 width: int, kernel: MarkedSums, free: Tensor | None = None) -> None:
        M, n_pixels = images.shape
        dtype = images.dtype
        marks = (images == marked_value) & ~constant
        marks_np = marks.numpy()
        self.kernel = kernel
        self.scale = float(marked_value - unmarked_value)
        self.unmarked = float(unmarked_value)
        self.varying = (~constant).nonzero().squeeze(1)
        self.base = torch.where(constant, images[0], unmarked_value).to(dtype)  # c_k, or u where varying
        self.by_image = group_lists([np.flatnonzero(row) for row in marks_np], n_pixels, kernel.group)
        pixels = self.varying.tolist()
        self.by_pixel = group_lists([np.flatnonzero(marks_np[:, k]) for k in pixels], M, kernel.group, pixels)
        self.weights_storage, self.weights_t = self._transposed_weights(n_pixels, width, dtype, free)  # J_1^T
        self._zero_row = self.weights_storage[n_pixels * width:(n_pixels + 1) * width]
        self.marks = int(marks.sum())
        self._d_shape = (M, width, dtype)

    def _transposed_weights(self, n_pixels: int, width: int, dtype: torch.dtype, free: Tensor | None
                            ) -> tuple[Tensor, Tensor]:
        """Where `fields` puts J^T, with the zero row and room the gathers need: the start of
        ``free`` where that holds them, else a buffer of its own."""
        need = (n_pixels + 1) * width + self.kernel.room(dtype)
        if free is None or not free.is_contiguous() or free.dtype != dtype or free.numel() < need:
            return _with_room(n_pixels, width, self.kernel.room(dtype), dtype)
        flat = free.view(-1)
        return flat[:need], flat[: n_pixels * width].view(n_pixels, width)

    @classmethod
    def of(cls, images: Tensor, constant: Tensor, width: int, kernel: MarkedSums | None,
           free: Tensor | None = None) -> MarkedPixels | None:
        """The marked-pixel products for these images, if they take two values with a rare one.
        ``free``: a CPU buffer the caller does not use while `fields` runs, which can then hold
        the transposed weights instead of a buffer of their own."""
        if kernel is None or images.device.type != "cpu" or images.dtype not in DTYPES or constant.all():
            return None
        varying = images[:, ~constant]
        values = torch.unique(varying)
        if values.numel() != 2:
            return None
        low, high = values.tolist()
        share_high = float((varying == high).double().mean())
        marked, unmarked = (high, low) if share_high <= 0.5 else (low, high)
        if min(share_high, 1 - share_high) > MAX_MARKED_SHARE:
            return None
        return cls(images, constant, marked, unmarked, width, kernel, free)

    def source_rows(self) -> tuple[Tensor, Tensor]:
        """A buffer [M, W] for the d of the weight gradient, with the zero row and room the kernel needs."""
        M, width, dtype = self._d_shape
        return _with_room(M, width, self.kernel.room(dtype), dtype)

    def fields(self, J: Tensor, bias: Tensor, out: Tensor) -> None:
        """out [M, W] = S_0 J^T for J [W, n_pixels]; `bias` [W] receives sum_k base_k J_ik."""
        torch.mv(J, self.base, out=bias)
        self.weights_t.copy_(J.T)
        self._zero_row.zero_()  # what padded list entries point at (a borrowed buffer holds other numbers)
        self.kernel(self.by_image, self.weights_t, bias, self.scale, out)

    def weight_gradient(self, d: Tensor, d_sum: Tensor, d_unmarked: Tensor, grad: Tensor) -> None:
        """grad [W, n_pixels] = d^T S_0 for d [M, W] (a `source_rows` buffer); d_sum [W] and
        d_unmarked [W] receive sum_mu d_mu,i and u times it."""
        torch.sum(d, dim=0, out=d_sum)
        torch.outer(d_sum, self.base, out=grad)  # the constant pixels' columns (the others are overwritten)
        torch.mul(d_sum, self.unmarked, out=d_unmarked)
        self.kernel(self.by_pixel, d, d_unmarked, self.scale, grad.T)

    def list_tensors(self) -> list[Tensor]:
        """The index lists: boundary data, like the images."""
        return [t for lists in (self.by_image, self.by_pixel) for t in (lists.start, lists.idx, lists.rows)]

    def scratch_tensors(self) -> list[Tensor]:
        """The buffer of the transposed first-layer weights (perhaps a view of the caller's `free`)."""
        return [self.weights_storage]


def marked_kernel_mismatch(kernel: MarkedSums) -> str | None:
    """The first probe on which the kernel and `ordered_sums` differ (None: bit-identical on all).

    Probes: widths around the vector length (tails), both dtypes, scales whose products round
    (the fma), a transposed output, rows with empty lists and ragged groups.
    """
    g = torch.Generator().manual_seed(0)
    for dtype in DTYPES:
        lanes = kernel.lanes[dtype]
        for width in (1, lanes // 2 + 1, lanes - 1, lanes, lanes + 3, 2 * lanes + 1):
            for scale, transposed in ((2.0, False), (0.3711, True), (-1.0, False)):
                n_src, n_out = 23, 13
                lists = group_lists([np.flatnonzero((torch.rand(n_src, generator=g) < 0.3).numpy()) if o % 5 else
                                     np.zeros(0, dtype=np.int64) for o in range(n_out)], n_src, kernel.group)
                storage, src = _with_room(n_src, width, kernel.room(dtype), dtype)
                src.copy_((torch.rand(n_src, width, generator=g, dtype=dtype) * 2 - 1)
                          * torch.logspace(-7, 0, width, dtype=dtype))
                offset = torch.randn(width, generator=g, dtype=dtype)
                out = torch.empty(width, n_out, dtype=dtype).T if transposed else torch.empty(n_out, width, dtype=dtype)
                kernel(lists, src, offset, scale, out)
                if not torch.equal(out, ordered_sums(lists, src, offset, scale)):
                    return f"{dtype}, width {width}, scale {scale}{', transposed output' if transposed else ''}"
    return None


def verified_marked_kernel() -> MarkedSums | None:
    """The compiled kernel if native kernels are on (read at each call), it builds, and it matches
    `ordered_sums` bit for bit."""
    return _checked_marked_kernel() if native.enabled() else None


@lru_cache(maxsize=1)
def _checked_marked_kernel() -> MarkedSums | None:
    """Built, loaded and checked once per process."""
    return native.load_checked(SOURCE, MarkedSums, marked_kernel_mismatch)

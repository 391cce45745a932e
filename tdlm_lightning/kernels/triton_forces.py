"""The TDLM forces' passes over the hidden spins as two Triton kernels, registered as torch ops.

Each program owns one replica and a block of images (columns of S) and walks up the layers
keeping the layer below in registers, so each pass reads every S_l once: the small products
(J_l S_{l-1}, J_l^T d_l, d_l S_{l-1}^T, N x N per layer) are ``tl.dot`` on the block, and the
elementwise work around them (tanh, the residual, its squared norm, g = r / E_l and
d = g (th^2 - 1)) never leaves the registers.

* ``torch.ops.tdlm_triton.layer_norms_`` writes each layer's partial sums of r^2 per block
  (pass 1); the caller sums them in a fixed order (no atomics: the same bits on every run);
* ``torch.ops.tdlm_triton.layer_forces_`` (pass 2, from 1/E_l) writes dE/dS of every hidden
  layer once, g_l plus the down-term J_{l+1}^T d_{l+1}, each block's share of dE/dJ of the
  upper layers, and d_1 for the first layer's weight gradient (a GEMM with the images).

The first layer's fields J_1 S_0^T come in from a GEMM with the images (``fields``). tanh is
1 - 2 / (exp(2h) + 1) (within a few float32 ulps of torch's, the same to 1e-16 in float64).
A program holds a few [NP, 128] tiles and the [NP, NP] weights (NP: the width padded to a
power of two >= 16), so it serves widths up to a few tens; wider machines keep the cuBLAS path.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

__all__ = ["BLOCK_IMAGES", "layer_forces_", "layer_norms_", "padded_width"]

BLOCK_IMAGES = 128
"""Images per program: each writes its share of dE/dJ, R L (NP^2) M / 128 numbers a step in all."""


def padded_width(width: int) -> int:
    """The tile's side: the next power of two >= width and >= 16 (``tl.dot``'s smallest)."""
    return max(16, triton.next_power_of_2(width))


@triton.jit
def _tanh(h):
    return 1.0 - 2.0 / (tl.exp(2.0 * h) + 1.0)


@triton.jit
def _tile(ptr, rows, row_stride, n_rows, cols, n_cols, col_stride):
    """A [rows, cols] tile, 0 outside (n_rows, n_cols)."""
    mask = (rows[:, None] < n_rows) & (cols[None, :] < n_cols)
    return tl.load(ptr + rows[:, None] * row_stride + cols[None, :] * col_stride, mask=mask, other=0.0)


@triton.jit
def _layer(j_ptr, x, y_ptr, y_stride, n_out, n_in, rows, cols, n_cols):
    """J, th = tanh(J x) and the target y of one layer (J [n_out, n_in] row-major; y's rows at y_stride)."""
    J = _tile(j_ptr, rows, n_in, n_out, rows, n_in, 1)
    th = _tanh(tl.dot(J, x, input_precision="ieee"))
    return J, th, _tile(y_ptr, rows, y_stride, n_out, cols, n_cols, 1)


@triton.jit
def _norms_kernel(fields_ptr, s_ptr, j_mid_ptr, j_out_ptr, labels_ptr, partial_ptr, R, N, M, NL,
                  HIDDEN: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr):
    r, blk = tl.program_id(0), tl.program_id(1)
    rows, cols = tl.arange(0, NP), blk * BM + tl.arange(0, BM)
    layers = HIDDEN + 1
    out = partial_ptr + (r * layers) * tl.num_programs(1) + blk
    th = _tanh(_tile(fields_ptr + r * N * M, rows, M, N, cols, M, 1))
    y = _tile(s_ptr + r * N * M, rows, M, N, cols, M, 1)
    res = y - th
    tl.store(out, tl.sum(res * res))
    for l in tl.static_range(1, HIDDEN):
        _, th, y = _layer(j_mid_ptr + ((l - 1) * R + r) * N * N, y, s_ptr + (l * R + r) * N * M, M, N, N,
                          rows, cols, M)
        res = y - th
        tl.store(out + l * tl.num_programs(1), tl.sum(res * res))
    _, th, y = _layer(j_out_ptr + r * NL * N, y, labels_ptr, M, NL, N, rows, cols, M)
    res = y - th
    tl.store(out + HIDDEN * tl.num_programs(1), tl.sum(res * res))


@triton.jit
def _forces_kernel(fields_ptr, s_ptr, j_mid_ptr, j_out_ptr, labels_ptr, inverse_ptr, grad_s_ptr, d_first_ptr,
                   partial_j_ptr, R, N, M, NL, HIDDEN: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr):
    r, blk = tl.program_id(0), tl.program_id(1)
    rows, cols = tl.arange(0, NP), blk * BM + tl.arange(0, BM)
    layers = HIDDEN + 1
    inside = (rows[:, None] < N) & (cols[None, :] < M)
    th = _tanh(_tile(fields_ptr + r * N * M, rows, M, N, cols, M, 1))
    x = _tile(s_ptr + r * N * M, rows, M, N, cols, M, 1)
    g = (x - th) * tl.load(inverse_ptr + r * layers)
    tl.store(d_first_ptr + r * N * M + rows[:, None] * M + cols[None, :], g * (th * th - 1.0), mask=inside)
    tile = partial_j_ptr + ((r * tl.num_programs(1) + blk) * HIDDEN) * NP * NP + rows[:, None] * NP + rows[None, :]
    for l in tl.static_range(1, layers):
        if l < HIDDEN:
            J, th, y = _layer(j_mid_ptr + ((l - 1) * R + r) * N * N, x, s_ptr + (l * R + r) * N * M, M, N, N,
                              rows, cols, M)
        else:
            J, th, y = _layer(j_out_ptr + r * NL * N, x, labels_ptr, M, NL, N, rows, cols, M)
        g_up = (y - th) * tl.load(inverse_ptr + r * layers + l)
        d = g_up * (th * th - 1.0)
        down = tl.dot(tl.trans(J), d, input_precision="ieee")
        grad = grad_s_ptr + ((l - 1) * R + r) * N * M
        tl.store(grad + rows[:, None] * M + cols[None, :], g + down, mask=inside)
        tl.store(tile + (l - 1) * NP * NP, tl.dot(d, tl.trans(x), input_precision="ieee"))
        x, g = y, g_up


def _grid(R: int, M: int) -> tuple[int, int]:
    return R, triton.cdiv(M, BLOCK_IMAGES)


def _warps(side: int) -> int:
    """Warps per program: more for the wider tiles, so that they stay in registers."""
    return 4 if side <= 16 else 8


@triton_op("tdlm_triton::layer_norms_", mutates_args={"partial"})
def layer_norms_(fields: Tensor, S: Tensor, J_mid: Tensor, J_out: Tensor, labels_t: Tensor, partial: Tensor) -> None:
    """partial [R, L, blocks] <- each block's sum of r^2 per layer; S [L-1, R, N, M], fields [R, N, M],
    J_mid [L-2, R, N, N], J_out [R, NL, N], labels_t [NL, M], all contiguous."""
    hidden, R, N, M = S.shape
    side = padded_width(max(N, J_out.shape[1]))
    wrap_triton(_norms_kernel)[_grid(R, M)](fields, S, J_mid, J_out, labels_t, partial, R, N, M, J_out.shape[1],
                                            HIDDEN=hidden, NP=side, BM=BLOCK_IMAGES, num_warps=_warps(side))


@triton_op("tdlm_triton::layer_forces_", mutates_args={"grad_S", "d_first", "partial_J"})
def layer_forces_(fields: Tensor, S: Tensor, J_mid: Tensor, J_out: Tensor, labels_t: Tensor, inverse: Tensor,
                  grad_S: Tensor, d_first: Tensor, partial_J: Tensor) -> None:
    """grad_S <- dE/dS, d_first [R, N, M] <- d_1, partial_J [R, blocks, L-1, NP, NP] <- each block's
    d_l S_{l-1}^T of layers 2..L, from inverse [R, L] = 1/E (0 where E = 0)."""
    hidden, R, N, M = S.shape
    side = padded_width(max(N, J_out.shape[1]))
    wrap_triton(_forces_kernel)[_grid(R, M)](fields, S, J_mid, J_out, labels_t, inverse, grad_S, d_first, partial_J,
                                             R, N, M, J_out.shape[1], HIDDEN=hidden, NP=side, BM=BLOCK_IMAGES,
                                             num_warps=_warps(side))

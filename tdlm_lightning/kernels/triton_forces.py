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

from tdlm_lightning.kernels.triton_step import (INTERPRETED, _block_normals, _stream_words, _update, check_stream,
                                                step_constexprs)

__all__ = ["MAX_WIDTH", "TILES", "TILE_BLOCKS", "compile_variants", "layer_forces_", "layer_forces_step_",
           "layer_norms_", "padded_width", "tile"]

TILE_BLOCKS = tl.constexpr(2**60)
"""The first Philox block of the spins' tile-layout noise: far past the blocks of any state's own
stream values (block j serves values 64 (j // 16) + j % 16 + 16 w), so the two never share a block."""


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


@triton.jit(do_not_specialize=["R", "N", "M", "NL"])
def _norms_kernel(fields_ptr, s_ptr, j_mid_ptr, j_out_ptr, labels_ptr, partial_ptr, R, N, M, NL,
                  HIDDEN: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr):
    r, blk = tl.program_id(0), tl.program_id(1)
    rows, cols = tl.arange(0, NP), blk * BM + tl.arange(0, BM)
    out = partial_ptr + (r * (HIDDEN + 1)) * tl.num_programs(1) + blk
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
def _tile_noise(row0, rows, blk, M, stream_ptr, NP: tl.constexpr, BM: tl.constexpr):
    """The spins' noise of a [NP, BM] tile: spin (row, image m) takes word m % 4 of the stream's
    Philox block TILE_BLOCKS + row * ceil(M / 4) + m // 4, so each block is made once and feeds
    four neighbouring images."""
    k0, k1, counter_lo, counter_hi = _stream_words(stream_ptr)
    quads = blk * (BM // 4) + tl.arange(0, BM // 4)
    block = TILE_BLOCKS + (row0 + rows[:, None]).to(tl.int64) * ((M + 3) // 4) + quads[None, :]
    z0, z1, z2, z3 = _block_normals(block, counter_lo, counter_hi, k0, k1)
    return tl.reshape(tl.join(tl.join(z0, z2), tl.join(z1, z3)), [NP, BM])  # z0 z1 z2 z3 of each block in a row


@triton.jit(do_not_specialize=["R", "N", "M", "NL"])
def _forces_kernel(fields_ptr, s_ptr, j_mid_ptr, j_out_ptr, labels_ptr, inverse_ptr, grad_s_ptr, d_first_ptr,
                   partial_j_ptr, v_ptr, coef_ptr, stream_ptr, R, N, M, NL, HIDDEN: tl.constexpr, NP: tl.constexpr,
                   BM: tl.constexpr, STEP: tl.constexpr, PAPER: tl.constexpr, NOISE: tl.constexpr,
                   DAMP: tl.constexpr, EMULATE: tl.constexpr, MAGIC: tl.constexpr, BITS: tl.constexpr,
                   SIGN: tl.constexpr):
    """Pass 2: dE/dS of every hidden layer, d_1 and the blocks' dE/dJ; with STEP the spins and their
    velocities take their Langevin step in place instead of dE/dS being written."""
    r, blk = tl.program_id(0), tl.program_id(1)
    rows, cols = tl.arange(0, NP), blk * BM + tl.arange(0, BM)
    inside = (rows[:, None] < N) & (cols[None, :] < M)
    offsets = rows[:, None] * M + cols[None, :]
    th = _tanh(_tile(fields_ptr + r * N * M, rows, M, N, cols, M, 1))
    x = _tile(s_ptr + r * N * M, rows, M, N, cols, M, 1)
    g = (x - th) * tl.load(inverse_ptr + r * (HIDDEN + 1))
    tl.store(d_first_ptr + r * N * M + offsets, g * (th * th - 1.0), mask=inside)
    tile = partial_j_ptr + ((r * tl.num_programs(1) + blk) * HIDDEN) * NP * NP + rows[:, None] * NP + rows[None, :]
    for l in tl.static_range(1, HIDDEN + 1):
        if l < HIDDEN:
            J, th, y = _layer(j_mid_ptr + ((l - 1) * R + r) * N * N, x, s_ptr + (l * R + r) * N * M, M, N, N,
                              rows, cols, M)
        else:
            J, th, y = _layer(j_out_ptr + r * NL * N, x, labels_ptr, M, NL, N, rows, cols, M)
        g_up = (y - th) * tl.load(inverse_ptr + r * (HIDDEN + 1) + l)
        d = g_up * (th * th - 1.0)
        tl.store(tile + (l - 1) * NP * NP, tl.dot(d, tl.trans(x), input_precision="ieee"))
        force = g + tl.dot(tl.trans(J), d, input_precision="ieee")
        layer = ((l - 1) * R + r) * N * M
        if STEP:
            z = _tile_noise(((l - 1) * R + r) * N, rows, blk, M, stream_ptr, NP, BM)
            v = tl.load(v_ptr + layer + offsets, mask=inside)
            x, v = _update(x, v, force, z, v_ptr, offsets, inside, coef_ptr, PAPER, True, NOISE, DAMP, EMULATE, MAGIC,
                           BITS, SIGN)  # between the walls; z is the noise (NOISE 1), no buffer is read
            tl.store(s_ptr + layer + offsets, x, mask=inside)
            tl.store(v_ptr + layer + offsets, v, mask=inside)
        else:
            tl.store(grad_s_ptr + layer + offsets, force, mask=inside)
        x, g = y, g_up


TILES = {(16, torch.float32): (64, 4), (16, torch.float64): (32, 4), (32, torch.float32): (32, 8)}
"""(images per program, warps) for each (tile side, dtype): the widest block that compiles without
register spills for sm_80 and sm_90 (`tdlm_lightning.kernels.triton_compile` checks every variant);
wider machines use `TorchForces`."""
MAX_WIDTH = max(side for side, _ in TILES)


def tile(width: int, dtype: torch.dtype) -> tuple[int, int] | None:
    """(images per program, warps) of a machine of this width (its widest layer, the output's
    included) and dtype, or None where the kernels have no tile for it."""
    return TILES.get((padded_width(width), dtype))


def _shape(S: Tensor, J_out: Tensor) -> tuple[int, int, int, int, int, int, int]:
    hidden, R, N, M = S.shape
    width = max(N, J_out.shape[1])
    if tile(width, S.dtype) is None:
        raise RuntimeError(f"triton forces: width {width} in {S.dtype} is beyond the kernels' register tiles "
                           f"(widths up to {MAX_WIDTH}); use TorchForces")
    return (hidden, R, N, M, padded_width(width), *tile(width, S.dtype))


@triton_op("tdlm_triton::layer_norms_", mutates_args={"partial"})
def layer_norms_(fields: Tensor, S: Tensor, J_mid: Tensor, J_out: Tensor, labels_t: Tensor, partial: Tensor) -> None:
    """partial [R, L, blocks] <- each block's sum of r^2 per layer; S [L-1, R, N, M], fields [R, N, M],
    J_mid [L-2, R, N, N], J_out [R, NL, N], labels_t [NL, M], all contiguous."""
    hidden, R, N, M, side, bm, warps = _shape(S, J_out)
    wrap_triton(_norms_kernel)[(R, triton.cdiv(M, bm))](fields, S, J_mid, J_out, labels_t, partial, R, N, M,
                                                        J_out.shape[1], HIDDEN=hidden, NP=side, BM=bm,
                                                        num_warps=warps)


@triton_op("tdlm_triton::layer_forces_", mutates_args={"grad_S", "d_first", "partial_J"})
def layer_forces_(fields: Tensor, S: Tensor, J_mid: Tensor, J_out: Tensor, labels_t: Tensor, inverse: Tensor,
                  grad_S: Tensor, d_first: Tensor, partial_J: Tensor) -> None:
    """grad_S <- dE/dS, d_first [R, N, M] <- d_1, partial_J [R, blocks, L-1, NP, NP] <- each block's
    d_l S_{l-1}^T of layers 2..L, from inverse [R, L] = 1/E (0 where E = 0)."""
    hidden, R, N, M, side, bm, warps = _shape(S, J_out)
    wrap_triton(_forces_kernel)[(R, triton.cdiv(M, bm))](
        fields, S, J_mid, J_out, labels_t, inverse, grad_S, d_first, partial_J, S, inverse, inverse, R, N, M,
        J_out.shape[1], **forces_constexprs(hidden, side, bm, S.dtype, None), num_warps=warps)


@triton_op("tdlm_triton::layer_forces_step_", mutates_args={"S", "v_S", "d_first", "partial_J"})
def layer_forces_step_(fields: Tensor, S: Tensor, J_mid: Tensor, J_out: Tensor, labels_t: Tensor, inverse: Tensor,
                       v_S: Tensor, coefficients: Tensor, stream: Tensor, d_first: Tensor, partial_J: Tensor,
                       paper: bool) -> None:
    """`layer_forces_` with the spins' Langevin step fused in: S and v_S (S's layout) take one step
    in place from dE/dS (never written out), with `langevin_step_`'s ``coefficients`` and walls,
    and the noise of the stream ``stream`` = [key0, key1, counter] in the tile layout of `_tile_noise`."""
    hidden, R, N, M, side, bm, warps = _shape(S, J_out)
    if v_S.shape != S.shape or v_S.dtype != S.dtype or not v_S.is_contiguous():
        raise RuntimeError(f"layer_forces_step_: v_S must be contiguous like S {tuple(S.shape)} {S.dtype}, "
                           f"got {tuple(v_S.shape)} {v_S.dtype}")
    check_stream(stream, S.device, "layer_forces_step_")
    wrap_triton(_forces_kernel)[(R, triton.cdiv(M, bm))](
        fields, S, J_mid, J_out, labels_t, inverse, S, d_first, partial_J, v_S, coefficients, stream, R, N, M,
        J_out.shape[1], **forces_constexprs(hidden, side, bm, S.dtype, paper), num_warps=warps)


def forces_constexprs(hidden: int, side: int, bm: int, dtype: torch.dtype, step: bool | None,
                      interpreted: bool = INTERPRETED) -> dict:
    """Pass 2's constexprs: the shape's, and with ``step`` (None: no update; else whether the scheme
    is the paper's) those of the fused update with the stream's noise."""
    update = step_constexprs(dtype, bool(step), True, 0 if step is None else 1, True, interpreted)
    return dict(HIDDEN=hidden, NP=side, BM=bm, STEP=step is not None, PAPER=bool(step), NOISE=update["NOISE"],
                DAMP=True, EMULATE=update["EMULATE"], MAGIC=update["MAGIC"], BITS=update["BITS"], SIGN=update["SIGN"])


def compile_variants() -> list[tuple[str, triton.JITFunction, dict, dict, dict]]:
    """Every variant the ops launch (at the paper's depth, L = 10): (name, kernel, signature,
    constexprs, options), for `tdlm_lightning.kernels.triton_compile`."""
    hidden, variants = 9, []
    for (side, dtype), (bm, warps) in TILES.items():
        ptr, tag = ("*fp64" if dtype == torch.float64 else "*fp32"), str(dtype).removeprefix("torch.")
        sizes = dict(R="i32", N="i32", M="i32", NL="i32")
        options = dict(num_warps=warps)
        variants.append((f"layer_norms {tag} side={side} images={bm}", _norms_kernel,
                         dict(fields_ptr=ptr, s_ptr=ptr, j_mid_ptr=ptr, j_out_ptr=ptr, labels_ptr=ptr,
                              partial_ptr=ptr, **sizes), dict(HIDDEN=hidden, NP=side, BM=bm), options))
        signature = dict(fields_ptr=ptr, s_ptr=ptr, j_mid_ptr=ptr, j_out_ptr=ptr, labels_ptr=ptr, inverse_ptr=ptr,
                         grad_s_ptr=ptr, d_first_ptr=ptr, partial_j_ptr=ptr, v_ptr=ptr, coef_ptr=ptr,
                         stream_ptr="*i64", **sizes)
        steps = [("forces", None), ("forces+step baoa", False), ("forces+step paper", True)]
        for label, step in steps:
            variants.append((f"layer_{label} {tag} side={side} images={bm}", _forces_kernel,
                             {**signature, "stream_ptr": ptr if step is None else "*i64"},
                             forces_constexprs(hidden, side, bm, dtype, step, interpreted=False), options))
    return variants

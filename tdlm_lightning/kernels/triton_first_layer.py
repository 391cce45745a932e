"""The first layer's two products with the images on bf16 tensor cores, exact to float32 rounding.

The fields J_1 S_0^T [R N, M] and the weight gradient d_1 S_0 [R N, N0] have one float32
operand (J or d) and the images, whose pixels (+/-1, 0/1) are exact in bfloat16. Each program
splits its float32 tile in registers into three bf16 pieces, each the leading 8 bits of what
the pieces before it left: hi = x with its low 16 bits cleared, mid the same of x - hi, and
lo = x - hi - mid, which has at most 8 significant bits. So x = hi + mid + lo exactly for every
normal float32, a piece times a pixel is exact, and the three ``tl.dot`` of the pieces with the
images add exact products with float32 accumulation: the result carries the float32 GEMM's
rounding (3K additions instead of K, over the same terms), not bf16's.

As in `DenseFirstLayer`, pixels constant over all images leave the GEMMs: the fields add
c_k J_ik over them in float32, and their gradient columns are c_k sum_mu d_i,mu. The images are
kept packed in bf16 (varying pixels only, padded with zeros to whole tiles) in the two layouts
the products read. Triton's interpreter multiplies bf16 tensors in ``tl.dot`` as their bit
patterns, so there (``TRITON_INTERPRET=1``) the pieces, rounded through bf16, enter the dot as
float32: the same exact products.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

from tdlm_lightning.kernels import triton_support

__all__ = ["PAD", "compile_variants", "split_fields_", "split_weight_gradient_"]

PAD = 128
"""The packed images' sides are whole multiples of this (every tile's side divides it)."""
FIELDS_TILES = {16: (16, 64, 32), 64: (64, 64, 32)}
"""(rows of J, images, pixels per step) of a fields program, by `row_tile`."""
GRADIENT_TILES = {16: (16, 64, 32), 64: (64, 64, 16)}
"""(rows of d, pixels, images per step) of a weight-gradient program, by `row_tile`: N0 = 784 is
12.25 tiles of 64, and the 64-row tile steps 16 images at a time to stay in registers."""


def row_tile(rows: int) -> int:
    """Rows per program: 64 (the Hopper tensor cores' least) where the rows fill one, else 16."""
    return 16 if rows < 64 else 64


@triton.jit
def _split(x, DOT: tl.constexpr):
    """hi, mid, lo with x = hi + mid + lo exactly, each a bf16 value (as ``DOT``)."""
    hi = (x.to(tl.uint32, bitcast=True) & 0xFFFF0000).to(tl.float32, bitcast=True)
    rest = x - hi
    mid = (rest.to(tl.uint32, bitcast=True) & 0xFFFF0000).to(tl.float32, bitcast=True)
    lo = rest - mid
    return hi.to(tl.bfloat16).to(DOT), mid.to(tl.bfloat16).to(DOT), lo.to(tl.bfloat16).to(DOT)


@triton.jit
def _split_dot(x, images, acc, DOT: tl.constexpr):
    """acc + x images, the smallest piece first."""
    hi, mid, lo = _split(x, DOT)
    images = images.to(DOT)
    acc = tl.dot(lo, images, acc, input_precision="ieee")
    acc = tl.dot(mid, images, acc, input_precision="ieee")
    return tl.dot(hi, images, acc, input_precision="ieee")


@triton.jit
def _fields_kernel(j_ptr, images_ptr, pixels_ptr, constant_ptr, values_ptr, out_ptr, rows, n_images, n_input,
                   n_varying, n_constant, image_tiles, BM: tl.constexpr, BN: tl.constexpr, BK: tl.constexpr,
                   DOT: tl.constexpr):
    """out [rows, n_images] <- J S_0^T: J's varying pixels (gathered by ``pixels``) against the
    packed images [varying pixels, image_stride], plus sum c_k J_ik over the constant pixels."""
    r = tl.program_id(0) * BM + tl.arange(0, BM)
    c = tl.program_id(1) * BN + tl.arange(0, BN)
    k = tl.arange(0, BK)
    row_in = r[:, None] < rows
    image_stride = image_tiles * 128  # the packed images' rows: whole tiles
    j_rows = j_ptr + r[:, None].to(tl.int64) * n_input
    pixel_ptrs = pixels_ptr + k
    image_ptrs = images_ptr + k[:, None] * image_stride + c[None, :]
    acc = tl.zeros([BM, BN], dtype=tl.float32)
    for k0 in range(0, n_varying, BK):
        x = tl.load(j_rows + tl.load(pixel_ptrs)[None, :], mask=row_in & (k0 + k[None, :] < n_varying), other=0.0)
        acc = _split_dot(x, tl.load(image_ptrs), acc, DOT)
        pixel_ptrs += BK
        image_ptrs += BK * image_stride
    bias = tl.zeros([BM], dtype=tl.float32)
    for k0 in range(0, n_constant, BK):
        slot = k0 + k
        inside = slot < n_constant
        pixel = tl.load(constant_ptr + slot, mask=inside, other=0)
        value = tl.load(values_ptr + slot, mask=inside, other=0.0)
        x = tl.load(j_rows + pixel[None, :], mask=row_in & inside[None, :], other=0.0)
        bias += tl.sum(x * value[None, :], axis=1)
    out = out_ptr + r[:, None].to(tl.int64) * n_images + c[None, :]
    tl.store(out, acc + bias[:, None], mask=row_in & (c[None, :] < n_images))


@triton.jit
def _weight_gradient_kernel(d_ptr, images_ptr, pixels_ptr, constant_ptr, values_ptr, out_ptr, rows, n_images,
                            n_input, n_varying, n_constant, image_tiles, BM: tl.constexpr, BN: tl.constexpr,
                            BK: tl.constexpr, DOT: tl.constexpr):
    """out [rows, n_input] <- d S_0: the varying pixels' columns from d against the packed images
    [images, image_stride] (scattered by ``pixels``); the programs past them write the constant
    pixels' columns, c_k times the row sums of d."""
    r = tl.program_id(0) * BM + tl.arange(0, BM)
    first = tl.program_id(1) * BN
    m = tl.arange(0, BK)
    row_in = r[:, None] < rows
    image_stride = image_tiles * 128  # the packed images' rows: whole tiles
    d_ptrs = d_ptr + r[:, None].to(tl.int64) * n_images + m[None, :]
    out_rows = out_ptr + r[:, None].to(tl.int64) * n_input
    if first < n_varying:
        slot = first + tl.arange(0, BN)
        image_ptrs = images_ptr + m[:, None] * image_stride + slot[None, :]
        acc = tl.zeros([BM, BN], dtype=tl.float32)
        for m0 in range(0, n_images, BK):
            x = tl.load(d_ptrs, mask=row_in & (m0 + m[None, :] < n_images), other=0.0)
            acc = _split_dot(x, tl.load(image_ptrs), acc, DOT)
            d_ptrs += BK
            image_ptrs += BK * image_stride
        pixel = tl.load(pixels_ptr + slot)
        tl.store(out_rows + pixel[None, :], acc, mask=row_in & (slot[None, :] < n_varying))
    else:
        total = tl.zeros([BM], dtype=tl.float32)
        for m0 in range(0, n_images, BK):
            total += tl.sum(tl.load(d_ptrs, mask=row_in & (m0 + m[None, :] < n_images), other=0.0), axis=1)
            d_ptrs += BK
        for k0 in range(0, n_constant, BN):
            slot = k0 + tl.arange(0, BN)
            inside = slot < n_constant
            pixel = tl.load(constant_ptr + slot, mask=inside, other=0)
            value = tl.load(values_ptr + slot, mask=inside, other=0.0)
            tl.store(out_rows + pixel[None, :], total[:, None] * value[None, :], mask=row_in & inside[None, :])


def _dot_dtype():
    """bf16 on a GPU; float32 (holding bf16 values) under the interpreter."""
    return tl.float32 if triton_support.interpreted() else tl.bfloat16


def _check(op: str, **tensors: Tensor) -> None:
    for name, t in tensors.items():
        if t.dtype != torch.float32 or t.dim() != 2 or not t.is_contiguous():
            raise RuntimeError(f"{op}: {name} must be a contiguous 2-d float32 tensor, got {t.dtype} "
                               f"{tuple(t.shape)}{'' if t.is_contiguous() else ' (not contiguous)'}")


@triton_op("tdlm_triton::split_fields_", mutates_args={"out"})
def split_fields_(J: Tensor, images_t: Tensor, pixels: Tensor, constant: Tensor, values: Tensor, out: Tensor,
                  n_varying: int, n_constant: int) -> None:
    """out [rows, M] <- J [rows, N0] S_0^T, from the packed images_t [varying, M] (bf16, padded), the
    varying pixels' indices (padded with 0), and the constant pixels' indices and values."""
    _check("split_fields_", J=J, out=out)
    rows, n_images = out.shape
    BM, BN, BK = FIELDS_TILES[row_tile(rows)]
    grid = (triton.cdiv(rows, BM), triton.cdiv(n_images, BN))
    wrap_triton(_fields_kernel)[grid](J, images_t, pixels, constant, values, out, rows, n_images, J.shape[1],
                                      n_varying, n_constant, images_t.shape[1] // PAD, BM=BM, BN=BN, BK=BK,
                                      DOT=_dot_dtype())


@triton_op("tdlm_triton::split_weight_gradient_", mutates_args={"out"})
def split_weight_gradient_(d: Tensor, images: Tensor, pixels: Tensor, constant: Tensor, values: Tensor,
                           out: Tensor, n_varying: int, n_constant: int) -> None:
    """out [rows, N0] <- d [rows, M] S_0, from the packed images [M, varying] (bf16, padded)."""
    _check("split_weight_gradient_", d=d, out=out)
    rows, n_input = out.shape
    BM, BN, BK = GRADIENT_TILES[row_tile(rows)]
    grid = (triton.cdiv(rows, BM), triton.cdiv(n_varying, BN) + (1 if n_constant else 0))
    wrap_triton(_weight_gradient_kernel)[grid](d, images, pixels, constant, values, out, rows, d.shape[1], n_input,
                                               n_varying, n_constant, images.shape[1] // PAD, BM=BM, BN=BN, BK=BK,
                                               DOT=_dot_dtype())


def compile_variants() -> list[tuple]:
    """(name, kernel, signature, constexprs, options) of each tile the two ops launch on a GPU."""
    pointers = dict(images_ptr="*bf16", pixels_ptr="*i32", constant_ptr="*i32", values_ptr="*fp32", out_ptr="*fp32")
    ints = dict.fromkeys(("rows", "n_images", "n_input", "n_varying", "n_constant", "image_tiles"), "i32")
    found = []
    for kernel, operand, tiles in ((_fields_kernel, "j_ptr", FIELDS_TILES),
                                   (_weight_gradient_kernel, "d_ptr", GRADIENT_TILES)):
        for BM, BN, BK in tiles.values():
            found.append((f"first_layer{kernel.__name__.removesuffix('_kernel')}_{BM}x{BN}x{BK}", kernel,
                          {operand: "*fp32", **pointers, **ints}, dict(BM=BM, BN=BN, BK=BK, DOT=tl.bfloat16), {}))
    return found

"""The one-pass Langevin step and the philox fill as Triton kernels, registered as torch ops.

``torch.ops.tdlm_triton.langevin_step_`` does what ``csrc/langevin_step.cpp`` does on CPU, in
one read of x, v and the gradient and one write of x and v: the kick, the drifts, the specular
walls (any number of bounces), and the Ornstein-Uhlenbeck thermostat with its Gaussian noise
made in the kernel. The noise is the project's own stream (``csrc/philox.h``): Philox4x32-10
of the counter words (block, step) under the key, written out round by round with 32-bit
``umulhi``, then Box-Muller in single-precision basic operations. The kernels are compiled
without contraction (``enable_fp_fusion=False``), division and square root round as IEEE
(``div_rn``, ``sqrt_rn``), and a fused multiply-add stands exactly where the CPU step has one,
so each operation rounds as on the CPU and the same inputs and stream state are to give the CPU
step's bits. ``TRITON_INTERPRET=1`` runs the kernels on CPU tensors (the tests do); the interpreter
evaluates ``tl.fma`` as a product and a sum, so there a float32 fma is taken in float64 (exact
product, one rounding of the sum before the final one).

Each program owns whole groups of 64 stream values (16 Philox blocks, the C++ stream's group),
so every Philox block is computed once and gives its four values to four lanes of the update.
This module imports triton; `tdlm_lightning.kernels.triton_support` imports it on demand.
"""

from __future__ import annotations

import os

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

__all__ = ["GROUPS_PER_PROGRAM", "check_stream", "compile_variants", "langevin_step_", "philox_normal_", "step_constexprs"]

INTERPRETED = os.environ.get("TRITON_INTERPRET", "0") == "1"
DEVICE_GROUPS, INTERPRETER_GROUPS = 16, 256
GROUPS_PER_PROGRAM = INTERPRETER_GROUPS if INTERPRETED else DEVICE_GROUPS
"""Groups of 64 stream values per program: 1024 elements on a GPU; 16384 in the interpreter,
whose cost is per operation on a program's block, not per element."""
COMPILE = {"enable_fp_fusion": False}
"""Launch options: no a*b+c contraction beyond the explicit fma."""

# Philox4x32-10 constants and the Box-Muller polynomials of csrc/philox.h (exact float32 values).
# (constexpr objects, not annotations: the compiler reads a global only if its value is a tl.constexpr).
M0 = tl.constexpr(0xD2511F53)
M1 = tl.constexpr(0xCD9E8D57)
W0 = tl.constexpr(0x9E3779B9)
W1 = tl.constexpr(0xBB67AE85)
LN2 = tl.constexpr(float.fromhex("0x1.62e430p-1"))
HALF_PI = tl.constexpr(float.fromhex("0x1.921fb6p+0"))
LOG_C = tl.constexpr(tuple(float.fromhex(h) for h in ("0x1.c71c72p-4", "0x1.24924ap-3", "0x1.99999ap-3",
                                                      "0x1.555556p-2")))
SIN_C = tl.constexpr(tuple(float.fromhex(h) for h in ("0x1.71de3ap-19", "0x1.ae6456p-26", "0x1.a01a02p-13",
                                                      "0x1.111112p-7", "0x1.555556p-3")))
COS_C = tl.constexpr(tuple(float.fromhex(h) for h in ("0x1.1eed8ep-29", "0x1.27e4fcp-22", "0x1.a01a02p-16",
                                                      "0x1.6c16c2p-10", "0x1.555556p-5")))


@triton.jit
def _fma(a, b, c, EMULATE: tl.constexpr):
    """a * b + c rounded once (under the interpreter, float32 through float64)."""
    if EMULATE:
        return (a.to(tl.float64) * b.to(tl.float64) + c.to(tl.float64)).to(c.dtype)
    else:
        return tl.fma(a, b, c)


@triton.jit
def _philox(c0, c1, c2, c3, k0, k1):
    """Philox4x32-10 of the counter words under the key (uint32 tensors)."""
    m0 = tl.full([], M0, tl.uint32)
    m1 = tl.full([], M1, tl.uint32)
    a = k0.to(tl.uint32)
    b = k1.to(tl.uint32)
    for _ in tl.static_range(10):
        hi0, lo0 = tl.umulhi(c0, m0), c0 * m0
        hi1, lo1 = tl.umulhi(c2, m1), c2 * m1
        c0, c1, c2, c3 = hi1 ^ c1 ^ a, lo1, hi0 ^ c3 ^ b, lo0
        a += tl.full([], W0, tl.uint32)
        b += tl.full([], W1, tl.uint32)
    return c0, c1, c2, c3


@triton.jit
def _box_muller(a, b):
    """z0 = rho cos(angle), z1 = rho sin(angle) of the word pair (a, b), as csrc/philox.h."""
    u = ((a >> 8) + 1).to(tl.int32).to(tl.float32) * 5.9604644775390625e-08  # 2^-24
    ub = u.to(tl.uint32, bitcast=True)
    mb = (ub & 0x7FFFFF) | 0x3F800000
    big = mb > 0x3FB504F3  # m > sqrt 2: fold (sqrt 2, 2) onto (1/sqrt 2, 1)
    m1 = mb.to(tl.float32, bitcast=True)
    e1 = ((ub >> 23).to(tl.int32) - 127).to(tl.float32)
    m = tl.where(big, m1 * 0.5, m1)
    e = tl.where(big, e1 + 1.0, e1)
    s = tl.math.div_rn(m - 1.0, m + 1.0)
    s2 = s * s
    p = s2 * LOG_C[0] + LOG_C[1]
    p = p * s2 + LOG_C[2]
    p = p * s2 + LOG_C[3]
    p = p * s2 + 1.0
    rho = tl.math.sqrt_rn((e * LN2 + (s * 2.0) * p) * -2.0)
    f = (((b >> 6) & 0xFFFFFF).to(tl.int32).to(tl.float32) * 5.9604644775390625e-08) * HALF_PI
    f2 = f * f
    sn = SIN_C[0] - f2 * SIN_C[1]
    sn = sn * f2 - SIN_C[2]
    sn = sn * f2 + SIN_C[3]
    sn = sn * f2 - SIN_C[4]
    sn = (sn * f2) * f + f
    cs = f2 * COS_C[0] - COS_C[1]
    cs = cs * f2 + COS_C[2]
    cs = cs * f2 - COS_C[3]
    cs = cs * f2 + COS_C[4]
    cs = cs * f2 - 0.5
    cs = cs * f2 + 1.0
    odd = ((b >> 30) & 1) == 1  # the quarter turn: odd quarters swap cos and sin, the second half negates
    turn = b & 0x80000000
    c1 = tl.where(odd, -sn, cs)
    s1 = tl.where(odd, cs, sn)
    z0 = rho * (c1.to(tl.uint32, bitcast=True) ^ turn).to(tl.float32, bitcast=True)
    z1 = rho * (s1.to(tl.uint32, bitcast=True) ^ turn).to(tl.float32, bitcast=True)
    return z0, z1


@triton.jit
def _stream_words(stream_ptr):
    """The stream state's words (uint32): key k0, k1 and the step counter's low and high halves,
    from the int64 tensor [key0, key1, counter] (a counter >= 2^63 is stored in two's complement)."""
    counter = tl.load(stream_ptr + 2)
    return (tl.load(stream_ptr).to(tl.uint32), tl.load(stream_ptr + 1).to(tl.uint32),
            (counter & 0xFFFFFFFF).to(tl.uint32), ((counter >> 32) & 0xFFFFFFFF).to(tl.uint32))


@triton.jit
def _block_normals(block, counter_lo, counter_hi, k0, k1):
    """The four normals of the stream's Philox blocks ``block`` (an int64 tensor) at this step:
    z0, z1 from words (0, 1) and z2, z3 from words (2, 3)."""
    zero = tl.zeros(block.shape, dtype=tl.uint32)
    c0 = (block & 0xFFFFFFFF).to(tl.uint32)
    c1 = ((block >> 32) & 0xFFFFFFFF).to(tl.uint32)
    x0, x1, x2, x3 = _philox(c0, c1, zero + counter_lo, zero + counter_hi, k0, k1)
    z0, z1 = _box_muller(x0, x1)
    z2, z3 = _box_muller(x2, x3)
    return z0, z1, z2, z3


@triton.jit
def _group_normals(group0, stream_ptr, GROUPS: tl.constexpr):
    """The stream's values of groups group0 .. group0 + GROUPS - 1, as four [GROUPS, 16] arrays
    (z_l of lane t of group g is value 64 g + 16 l + t: word l of block 16 g + t), and the element
    offsets of lane 0."""
    k0, k1, counter_lo, counter_hi = _stream_words(stream_ptr)
    g = group0 + tl.arange(0, GROUPS)[:, None].to(tl.int64)
    t = tl.arange(0, 16)[None, :].to(tl.int64)
    z0, z1, z2, z3 = _block_normals(g * 16 + t, counter_lo, counter_hi, k0, k1)
    return z0, z1, z2, z3, g * 64 + t


@triton.jit
def _round_half_even(u, MAGIC: tl.constexpr):
    """nearbyint(u): (u + c) - c with c = copysign(2^p, u) rounds to even where |u| < 2^p."""
    c = tl.where(u < 0, -MAGIC, MAGIC)
    return tl.where(tl.abs(u) < MAGIC, (u + c) - c, u)


@triton.jit
def _copysign(q, u, BITS: tl.constexpr, SIGN: tl.constexpr):
    """|q| with the sign of u."""
    qb = q.to(BITS, bitcast=True)
    ub = u.to(BITS, bitcast=True)
    return ((qb & (SIGN - 1)) | (ub & SIGN)).to(q.dtype, bitcast=True)


@triton.jit
def _drift(x, v, h, low, high, lo_in, hi_in, inv2w, m2w, WALLS: tl.constexpr, EMULATE: tl.constexpr,
           MAGIC: tl.constexpr, BITS: tl.constexpr, SIGN: tl.constexpr):
    """x += h v, then `reflect_` (md/walls.py) of whatever is not strictly inside (low, high)."""
    y = _fma(v, h, x, EMULATE)
    if WALLS:
        wall = tl.where(y < low, low, tl.where(y > high, high, y))  # a NaN stays NaN
        u = (y - wall) * inv2w
        q = u - _round_half_even(u, MAGIC)
        signed_q = _copysign(q, u, BITS, SIGN)
        folded = _fma(signed_q, m2w, wall, EMULATE)
        odd = tl.where(q * signed_q > 0, 1.0, 0.0).to(v.dtype)
        v_folded = v + (v * -2.0) * odd
        folded = tl.where(folded < lo_in, lo_in, tl.where(folded > hi_in, hi_in, folded))
        inside = (y > low) & (y < high)
        y = tl.where(inside, y, folded)
        v = tl.where(inside, v, v_folded)
    return y, v


@triton.jit
def _thermostat(v, noise_ptr, i, mask, z, damping, std, NOISE: tl.constexpr, DAMP: tl.constexpr,
                EMULATE: tl.constexpr):
    """v <- damping v + the noise term: none (NOISE 0), the stream's z times std (1), a buffer's (2)."""
    if NOISE == 1:
        v = _fma(v, damping, z.to(v.dtype) * std, EMULATE)
    elif NOISE == 2:
        v = _fma(v, damping, tl.load(noise_ptr + i, mask=mask), EMULATE)
    elif DAMP:
        v = v * damping
    return v


@triton.jit
def _update(x, v, g, z, noise_ptr, i, mask, coef_ptr, PAPER: tl.constexpr, WALLS: tl.constexpr, NOISE: tl.constexpr,
            DAMP: tl.constexpr, EMULATE: tl.constexpr, MAGIC: tl.constexpr, BITS: tl.constexpr, SIGN: tl.constexpr):
    """One Langevin step of x and v (force -g) with the coefficients at coef_ptr, the C++ step's
    operations in its order: kick, drift, thermostat, drift (baoa) or thermostat, kick, drift (paper)."""
    kick, h, damping, std = tl.load(coef_ptr), tl.load(coef_ptr + 1), tl.load(coef_ptr + 2), tl.load(coef_ptr + 3)
    low, high, lo_in, hi_in = tl.load(coef_ptr + 4), tl.load(coef_ptr + 5), tl.load(coef_ptr + 6), tl.load(coef_ptr + 7)
    inv2w, m2w = tl.load(coef_ptr + 8), tl.load(coef_ptr + 9)
    if PAPER:
        v = _thermostat(v, noise_ptr, i, mask, z, damping, std, NOISE, DAMP, EMULATE)
        v = _fma(g, kick, v, EMULATE)
        x, v = _drift(x, v, h, low, high, lo_in, hi_in, inv2w, m2w, WALLS, EMULATE, MAGIC, BITS, SIGN)
    else:
        v = _fma(g, kick, v, EMULATE)
        x, v = _drift(x, v, h, low, high, lo_in, hi_in, inv2w, m2w, WALLS, EMULATE, MAGIC, BITS, SIGN)
        v = _thermostat(v, noise_ptr, i, mask, z, damping, std, NOISE, DAMP, EMULATE)
        x, v = _drift(x, v, h, low, high, lo_in, hi_in, inv2w, m2w, WALLS, EMULATE, MAGIC, BITS, SIGN)
    return x, v


@triton.jit(do_not_specialize=["n", "first", "group0"])
def _step_kernel(x_ptr, v_ptr, g_ptr, noise_ptr, coef_ptr, stream_ptr, n, first, group0,
                 PAPER: tl.constexpr, WALLS: tl.constexpr, NOISE: tl.constexpr, DAMP: tl.constexpr,
                 GROUPS: tl.constexpr, EMULATE: tl.constexpr, MAGIC: tl.constexpr, BITS: tl.constexpr,
                 SIGN: tl.constexpr):
    """One step of the elements whose stream values fall in this program's groups (kept in stream
    groups with any noise: a buffer's element i is taken as the stream's value first + i)."""
    group = group0 + tl.program_id(0) * GROUPS
    if NOISE == 1:
        z0, z1, z2, z3, e0 = _group_normals(group, stream_ptr, GROUPS)
    else:
        e0 = (group + tl.arange(0, GROUPS)[:, None].to(tl.int64)) * 64 + tl.arange(0, 16)[None, :]
        z0 = tl.zeros([GROUPS, 16], dtype=tl.float32)
        z1 = z0
        z2 = z0
        z3 = z0
    for lane in tl.static_range(4):
        z = z0 if lane == 0 else (z1 if lane == 1 else (z2 if lane == 2 else z3))
        i = e0 + lane * 16 - first
        mask = (i >= 0) & (i < n)
        x, v = _update(tl.load(x_ptr + i, mask=mask), tl.load(v_ptr + i, mask=mask), tl.load(g_ptr + i, mask=mask), z,
                       noise_ptr, i, mask, coef_ptr, PAPER, WALLS, NOISE, DAMP, EMULATE, MAGIC, BITS, SIGN)
        tl.store(x_ptr + i, x, mask=mask)
        tl.store(v_ptr + i, v, mask=mask)


@triton.jit(do_not_specialize=["n", "first", "group0"])
def _fill_kernel(out_ptr, std_ptr, stream_ptr, n, first, group0, GROUPS: tl.constexpr):
    """out <- the stream's values first .. first + n - 1, times std."""
    std = tl.load(std_ptr)
    z0, z1, z2, z3, e0 = _group_normals(group0 + tl.program_id(0) * GROUPS, stream_ptr, GROUPS)
    for lane in tl.static_range(4):
        z = z0 if lane == 0 else (z1 if lane == 1 else (z2 if lane == 2 else z3))
        i = e0 + lane * 16 - first
        tl.store(out_ptr + i, z.to(std.dtype) * std, mask=(i >= 0) & (i < n))


def _float_traits(dtype: torch.dtype) -> dict:
    """The constexprs of a dtype: the round-to-integer constant, its bit type and sign bit."""
    if dtype == torch.float64:
        return dict(MAGIC=2.0**52, BITS=tl.uint64, SIGN=1 << 63)
    return dict(MAGIC=2.0**23, BITS=tl.uint32, SIGN=1 << 31)


def step_constexprs(dtype: torch.dtype, paper: bool, walls: bool, noise: int, damp: bool,
                    interpreted: bool = INTERPRETED) -> dict:
    """The step kernel's constexprs for a launch: ``noise`` 0 (none), 1 (the stream) or 2 (a buffer);
    with any noise the thermostat damps (``damp`` matters only without it)."""
    return dict(PAPER=paper, WALLS=walls, NOISE=noise, DAMP=damp or noise != 0,
                GROUPS=INTERPRETER_GROUPS if interpreted else DEVICE_GROUPS, EMULATE=interpreted and dtype == torch.float32,
                **_float_traits(dtype))


def _stream_grid(n: int, first: int) -> tuple[int, tuple[int]]:
    """The first group of values first .. first + n - 1 and the launch grid over their groups."""
    group0 = first // 64
    groups = (first + n - 1) // 64 - group0 + 1 if n else 0
    return group0, (triton.cdiv(groups, GROUPS_PER_PROGRAM),)


def _check(t: Tensor, x: Tensor, name: str) -> None:
    if t.device != x.device or t.dtype != x.dtype or t.numel() != x.numel() or not t.is_contiguous():
        raise RuntimeError(f"langevin_step_: {name} must be a contiguous {x.dtype} tensor of {x.numel()} elements "
                           f"on {x.device}, got {t.dtype} {tuple(t.shape)} on {t.device}")


def check_stream(stream: Tensor, device: torch.device, op: str) -> None:
    """A stream state must be the int64 tensor [key0, key1, counter] on the kernels' device."""
    if stream.dtype != torch.int64 or stream.numel() != 3 or stream.device != device or not stream.is_contiguous():
        raise RuntimeError(f"{op}: stream must be a contiguous int64 tensor [key0, key1, counter] on {device}, "
                           f"got {stream.dtype} {tuple(stream.shape)} on {stream.device}")


@triton_op("tdlm_triton::langevin_step_", mutates_args={"x", "v"})
def langevin_step_(x: Tensor, v: Tensor, grad: Tensor, noise: Tensor | None, coefficients: Tensor, stream: Tensor,
                   first: int, paper: bool, walls: bool, philox: bool, damp: bool) -> None:
    """x, v <- one step in place (flat contiguous float32/64 tensors alike, x and v apart).

    ``coefficients`` (x's dtype and device): kick, drift, damping, noise std, low, high, the
    interior values next to them, 1/(2w), -2w. The noise term is ``noise`` (already scaled), or
    with ``philox`` values ``first`` on of the stream ``stream`` = [key0, key1, counter] (read on
    the device, so a CUDA graph replays it) times the std, or none (damping only where ``damp``).
    """
    if x.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"langevin_step_: x must be float32 or float64, got {x.dtype}")
    for t, name in ((x, "x"), (v, "v"), (grad, "grad")) + (() if noise is None else ((noise, "noise"),)):
        _check(t, x, name)
    check_stream(stream, x.device, "langevin_step_")
    if philox and noise is not None:
        raise RuntimeError("langevin_step_: give noise or philox, not both")
    group0, grid = _stream_grid(x.numel(), first if philox else 0)
    mode = 1 if philox else (0 if noise is None else 2)
    wrap_triton(_step_kernel)[grid](x, v, grad, x if noise is None else noise, coefficients, stream, x.numel(),
                                    first if philox else 0, group0,
                                    **step_constexprs(x.dtype, paper, walls, mode, damp), **COMPILE)


@triton_op("tdlm_triton::philox_normal_", mutates_args={"out"})
def philox_normal_(out: Tensor, std: Tensor, stream: Tensor, first: int) -> None:
    """out (contiguous float32/64) <- values first .. of the stream ``stream`` = [key0, key1,
    counter] at its counter, times std (a 1-element tensor)."""
    check_stream(stream, out.device, "philox_normal_")
    group0, grid = _stream_grid(out.numel(), first)
    wrap_triton(_fill_kernel)[grid](out, std, stream, out.numel(), first, group0, GROUPS=GROUPS_PER_PROGRAM,
                                    **COMPILE)


def _pointer(dtype: torch.dtype) -> str:
    return "*fp64" if dtype == torch.float64 else "*fp32"


def compile_variants() -> list[tuple[str, triton.JITFunction, dict, dict, dict]]:
    """Every variant of these kernels that the ops launch on a GPU: (name, kernel, signature,
    constexprs, options), for `tdlm_lightning.kernels.triton_compile`."""
    variants = []
    for index in ("i32", "i64"):  # the offsets of a state beyond 2^31 elements come as int64
        variants.append((f"langevin_step float32 baoa walls=True noise=philox first:{index}", _step_kernel,
                         dict(x_ptr="*fp32", v_ptr="*fp32", g_ptr="*fp32", noise_ptr="*fp32", coef_ptr="*fp32",
                              stream_ptr="*i64", n="i32", first=index, group0=index),
                         step_constexprs(torch.float32, False, True, 1, True, interpreted=False), {**COMPILE}))
    for dtype in (torch.float32, torch.float64):
        ptr, tag = _pointer(dtype), str(dtype).removeprefix("torch.")
        for paper in (False, True):
            for walls in (False, True):
                for mode, damp in ((0, False), (0, True), (1, True), (2, True)):
                    constexprs = step_constexprs(dtype, paper, walls, mode, damp, interpreted=False)
                    signature = dict(x_ptr=ptr, v_ptr=ptr, g_ptr=ptr, noise_ptr=ptr, coef_ptr=ptr, stream_ptr="*i64",
                                     n="i32", first="i32", group0="i32")
                    name = (f"langevin_step {tag} {'paper' if paper else 'baoa'} walls={walls} "
                            f"noise={('none', 'philox', 'buffer')[mode]} damp={constexprs['DAMP']}")
                    variants.append((name, _step_kernel, signature, constexprs, {**COMPILE}))
        variants.append((f"philox_normal {tag}", _fill_kernel,
                         dict(out_ptr=ptr, std_ptr=ptr, stream_ptr="*i64", n="i32", first="i32", group0="i32"),
                         dict(GROUPS=DEVICE_GROUPS), {**COMPILE}))
    return variants

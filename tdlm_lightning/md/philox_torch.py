"""The philox noise stream in plain torch operations: the same bits on any device, with no kernel.

`kernels/csrc/philox.h` defines the stream; this module computes it with torch operations only,
so an eager step makes the philox noise where no compiled fill runs (a CPU without a compiler,
a GPU without triton, any other device). Philox4x32-10 is done on 32-bit words held in int64
tensors, each 32 x 32-bit product cut into two exact 16 x 32-bit ones, so no value overflows.
Box-Muller is done in float32 with one torch operation per IEEE operation of the C++ code, in its
order (a torch operation rounds once; a float32 tensor times a Python float rounds the float to
float32 first, and every constant here is a float32 value; the square root is corrected to the
IEEE one), so each value is the C++ one bit for bit (tests/test_philox_torch.py). `philox_fill`
picks the compiled fill where it runs, this one elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from tdlm_lightning.md import fused

__all__ = ["philox_fill", "philox_normal_", "philox_words"]

M0, M1, W0, W1 = 0xD2511F53, 0xCD9E8D57, 0x9E3779B9, 0xBB67AE85
WORD = 0xFFFFFFFF
LANES = 16  # blocks per group of the stream
GROUP = 4 * LANES  # values per group
CHUNK_GROUPS = 1 << 14  # groups made at once: bounds the temporaries to ~30 MB
HEX = float.fromhex

Fill = Callable[..., Tensor]


def _mulhilo(m: int, x: Tensor) -> tuple[Tensor, Tensor]:
    """The high and low 32-bit words of the 64-bit product m * x (m a constant, x < 2^32)."""
    low16 = x * (m & 0xFFFF)  # < 2^48
    high16 = x * (m >> 16)  # < 2^48; m x = high16 2^16 + low16
    hi = (high16 + (low16 >> 16)) >> 16
    lo = (((high16 & 0xFFFF) << 16) + low16) & WORD
    return hi, lo


def philox_words(blocks: Tensor, counter: int | Tensor, key: tuple[int, int]) -> tuple[Tensor, ...]:
    """Philox4x32-10 of the counter words (block mod 2^32, block / 2^32, counter mod 2^32,
    counter / 2^32) under ``key``: four int64 tensors of 32-bit words, one entry per block. The
    counter is a Python integer or an int64 tensor on the blocks' device (a counter >= 2^63 in
    two's complement)."""
    c0, c1 = blocks & WORD, (blocks >> 32) & WORD
    c2 = torch.as_tensor(counter & WORD, dtype=torch.int64, device=blocks.device).expand_as(blocks)
    c3 = torch.as_tensor((counter >> 32) & WORD, dtype=torch.int64, device=blocks.device).expand_as(blocks)
    for r in range(10):
        k0, k1 = (key[0] + r * W0) & WORD, (key[1] + r * W1) & WORD
        hi0, lo0 = _mulhilo(M0, c0)
        hi1, lo1 = _mulhilo(M1, c2)
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
    return c0, c1, c2, c3


def _sqrt(x: Tensor) -> Tensor:
    """The correctly rounded float32 square root (IEEE's): torch's vectorised CPU sqrt may miss it
    by one unit in the last place, so the neighbour whose square lies on the right side of the
    midpoints is taken (the midpoints and their squares are exact in float64)."""
    r = torch.sqrt(x)
    up, down = torch.nextafter(r, torch.full_like(r, torch.inf)), torch.nextafter(r, torch.zeros_like(r))
    x64, r64 = x.double(), r.double()
    above, below = (r64 + up.double()) * 0.5, (r64 + down.double()) * 0.5
    return torch.where(x64 > above * above, up, torch.where(x64 < below * below, down, r))


def _box_muller(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """z0 = rho cos(angle), z1 = rho sin(angle) of the word pairs (a, b), as philox.h computes them."""
    f32 = torch.float32
    u = ((a >> 8) + 1).to(f32) * HEX("0x1p-24")
    ub = u.view(torch.int32)
    mb = (ub & 0x7FFFFF) | 0x3F800000
    big = mb > 0x3FB504F3  # m > sqrt 2: fold (sqrt 2, 2) onto (1/sqrt 2, 1)
    m1, e1 = mb.view(f32), ((ub >> 23) - 127).to(f32)
    m, e = torch.where(big, m1 * 0.5, m1), torch.where(big, e1 + 1.0, e1)
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    p = s2 * HEX("0x1.c71c72p-4") + HEX("0x1.24924ap-3")
    p = p * s2 + HEX("0x1.99999ap-3")
    p = p * s2 + HEX("0x1.555556p-2")
    p = p * s2 + 1.0
    ln = e * HEX("0x1.62e430p-1") + (s * 2.0) * p
    rho = _sqrt(ln * -2.0)
    f = (((b >> 6) & 0xFFFFFF).to(f32) * HEX("0x1p-24")) * HEX("0x1.921fb6p+0")
    f2 = f * f
    sn = HEX("0x1.71de3ap-19") - f2 * HEX("0x1.ae6456p-26")
    sn = sn * f2 - HEX("0x1.a01a02p-13")
    sn = sn * f2 + HEX("0x1.111112p-7")
    sn = sn * f2 - HEX("0x1.555556p-3")
    sn = (sn * f2) * f + f
    cs = f2 * HEX("0x1.1eed8ep-29") - HEX("0x1.27e4fcp-22")
    cs = cs * f2 + HEX("0x1.a01a02p-16")
    cs = cs * f2 - HEX("0x1.6c16c2p-10")
    cs = cs * f2 + HEX("0x1.555556p-5")
    cs = cs * f2 - 0.5
    cs = cs * f2 + 1.0
    odd, turn = ((b >> 30) & 1).bool(), ((b >> 31) & 1).bool()  # the quarter turn
    c1, s1 = torch.where(odd, -sn, cs), torch.where(odd, cs, sn)
    return rho * torch.where(turn, -c1, c1), rho * torch.where(turn, -s1, s1)


def _groups(g0: int, n_groups: int, counter: int | Tensor, key: tuple[int, int], device: torch.device) -> Tensor:
    """The float32 values of groups g0 .. g0 + n_groups - 1, in stream order."""
    blocks = torch.arange(LANES * g0, LANES * (g0 + n_groups), dtype=torch.int64, device=device)
    x0, x1, x2, x3 = philox_words(blocks, counter, key)
    z = (*_box_muller(x0, x1), *_box_muller(x2, x3))  # value 64 g + 16 l + t is z_l of block 16 g + t
    return torch.stack([zl.view(n_groups, LANES) for zl in z], dim=1).view(-1)


def philox_normal_(out: Tensor, first: int, counter: int | None, key: tuple[int, int], std: float = 1.0,
                   stream: Tensor | None = None) -> Tensor:
    """out (contiguous float32/64) <- values first .. of the philox stream's step ``counter``, times
    std: `fused.philox_normal_`'s values, in torch operations. With ``counter`` None the counter is
    read on the device from ``stream`` ([key0, key1, counter], `md.philox.PhiloxStream.words`), so
    no host read is made and a CUDA graph can capture the fill."""
    if counter is None:
        if stream is None:
            raise ValueError("philox_normal_: give the counter or the stream's words")
        counter = stream[2]
    if out.dtype not in fused.DTYPES or not out.is_contiguous():
        raise ValueError(f"philox_normal_: out must be a contiguous float32/64 tensor, got {out.dtype}")
    if first < 0 or not (0 <= key[0] <= WORD and 0 <= key[1] <= WORD):
        raise ValueError(f"philox_normal_: first must be >= 0 and the key words 32-bit, got {first}, {key}")
    flat, done, n = out.view(-1), 0, out.numel()
    while done < n:
        g0 = (first + done) // GROUP
        skip = first + done - g0 * GROUP
        n_groups = min(CHUNK_GROUPS, (skip + n - done + GROUP - 1) // GROUP)
        values = _groups(g0, n_groups, counter, key, out.device)[skip:skip + n - done]
        target = flat[done:done + values.numel()]
        if out.dtype == torch.float64:
            target.copy_(values).mul_(std)
        else:
            torch.mul(values, std, out=target)
        done += values.numel()
    return out


def philox_fill(device: torch.device) -> Fill:
    """The fill of the philox stream for tensors on ``device``: the compiled one where it runs
    (`fused.philox_normal_`), else `philox_normal_`; the same values either way."""
    return fused.philox_normal_ if fused.problem(device) is None else philox_normal_

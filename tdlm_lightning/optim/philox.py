"""Counter-based Gaussian noise: the stream defined in ``philox_normal.h``, in C and in torch.

Value e of step c under key (k0, k1) is a pure function of (k0, k1, c, e): Philox4x32-10 of a
block of e, then Box-Muller written in IEEE-754 single-precision basic operations only (the
header says exactly which), so that it is the same bits wherever it is made: the compiled fill
(``philox_normal.c``: AVX-512, AVX2 or plain C builds agree), its torch version here
(`philox_normal_reference`, which runs where no compiler is), any thread, any chunking.

Why not torch's ``normal_``: on CPU that is mt19937 and Box-Muller at ~3 ns a number, a fifth of
an MD step at the default run's size and 4 ms a step at the issue's benchmark size on another
core; the compiled fill makes the same number of values 1.9x faster (AVX-512; 1.3x with AVX2), and
since any range of a step's stream can be made alone, it can be drawn ahead or in pieces with
no generator state to roll back. The quality is Philox's (Random123: passes BigCrush), checked
here against its published known-answer vectors; the tails end at sqrt(-2 ln 2^-24) = 5.77
standard deviations, as for torch's float32 ``normal_``.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache

import torch
from torch import Tensor

from tdlm_lightning import native

__all__ = ["PhiloxFill", "PhiloxKey", "fill_", "key_from", "philox_mismatch", "philox_normal_reference",
           "philox_rounds", "philox_words", "verified_philox"]

SOURCE = "optim/philox_normal.c"
DTYPES = {torch.float32: 0, torch.float64: 1}
GROUP = 64
"""Values per group: 16 Philox blocks of four words (the stream's layout, see the header)."""

PhiloxKey = tuple[int, int]
M0, M1, W0, W1 = 0xD2511F53, 0xCD9E8D57, 0x9E3779B9, 0xBB67AE85
MASK32 = 0xFFFFFFFF
# float32 constants exactly as the header writes them; the series in the order its Horner steps use
# them: 1/9, 1/7, 1/5, 1/3 (atanh); 1/9!, 1/11!, 1/7!, 1/5!, 1/3! (sin); 1/12!, 1/10!, 1/8!, 1/6!, 1/4! (cos).
LN2, HALF_PI, SQRT2_BITS = float.fromhex("0x1.62e430p-1"), float.fromhex("0x1.921fb6p+0"), 0x3FB504F3
LOG_SERIES = tuple(float.fromhex(h) for h in ("0x1.c71c72p-4", "0x1.24924ap-3", "0x1.99999ap-3", "0x1.555556p-2"))
SIN_SERIES = tuple(float.fromhex(h) for h in ("0x1.71de3ap-19", "0x1.ae6456p-26", "0x1.a01a02p-13", "0x1.111112p-7",
                                              "0x1.555556p-3"))
COS_SERIES = tuple(float.fromhex(h) for h in ("0x1.1eed8ep-29", "0x1.27e4fcp-22", "0x1.a01a02p-16", "0x1.6c16c2p-10",
                                              "0x1.555556p-5"))


def key_from(generator: torch.Generator) -> PhiloxKey:
    """A stream key drawn from ``generator`` (two 32-bit words)."""
    words = torch.randint(0, 2**32, (2,), generator=generator, dtype=torch.int64, device=generator.device)
    return int(words[0]), int(words[1])


def _mul_hi_lo(x: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """High and low 32-bit words of x * m (x < 2^32 in int64), without int64 overflow."""
    a, b = x * (m & 0xFFFF), x * (m >> 16)  # each < 2^48
    low_sum = a + ((b & 0xFFFF) << 16)
    return (b >> 16) + (low_sum >> 32), low_sum & MASK32


def philox_words(blocks: Tensor, counter: int, key: PhiloxKey) -> list[Tensor]:
    """Philox4x32-10 of the counters (block mod 2^32, block / 2^32, counter's two words): four int64
    tensors of 32-bit words, shaped like ``blocks`` (int64, >= 0)."""
    return philox_rounds([blocks & MASK32, blocks >> 32, torch.full_like(blocks, counter & MASK32),
                          torch.full_like(blocks, counter >> 32)], key)


def philox_rounds(c: list[Tensor], key: PhiloxKey) -> list[Tensor]:
    """Philox4x32-10 of four counter words (int64 tensors of values < 2^32) under ``key``."""
    k0, k1 = key
    for r in range(10):
        if r:
            k0, k1 = (k0 + W0) & MASK32, (k1 + W1) & MASK32
        hi0, lo0 = _mul_hi_lo(c[0], M0)
        hi1, lo1 = _mul_hi_lo(c[2], M1)
        c = [hi1 ^ c[1] ^ k0, lo1, hi0 ^ c[3] ^ k1, lo0]
    return c


def _box_muller(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """The header's Box-Muller, operation by operation, in float32 (a, b: int64 words)."""
    f32 = dict(dtype=torch.float32, device=a.device)

    def const(x: float) -> Tensor:
        return torch.tensor(x, **f32)

    u = ((a >> 8) + 1).to(torch.float32) * const(2.0**-24)
    ub = u.view(torch.int32)
    e = ((ub >> 23) - 127).to(torch.float32)
    mb = (ub & 0x7FFFFF) | 0x3F800000
    m = mb.view(torch.float32)
    big = (SQRT2_BITS - mb) < 0
    m = torch.where(big, m * const(0.5), m)
    e = torch.where(big, e + const(1.0), e)
    one = const(1.0)
    s = (m - one) / (m + one)
    s2 = s * s
    p = s2 * const(LOG_SERIES[0]) + const(LOG_SERIES[1])
    for c in LOG_SERIES[2:]:
        p = p * s2 + const(c)
    p = p * s2 + one
    ln = e * const(LN2) + (s * const(2.0)) * p
    # torch.sqrt in float32 is not correctly rounded on every CPU (MKL's vector sqrt is within
    # an ulp); the float64 root rounded to float32 is the correctly rounded float32 root.
    rho = torch.sqrt((ln * const(-2.0)).double()).float()
    f = (((b >> 6) & 0xFFFFFF).to(torch.float32) * const(2.0**-24)) * const(HALF_PI)
    f2 = f * f
    sn = const(SIN_SERIES[0]) - f2 * const(SIN_SERIES[1])
    sn = sn * f2 - const(SIN_SERIES[2])
    sn = sn * f2 + const(SIN_SERIES[3])
    sn = sn * f2 - const(SIN_SERIES[4])
    sn = (sn * f2) * f + f
    cs = f2 * const(COS_SERIES[0]) - const(COS_SERIES[1])
    cs = cs * f2 + const(COS_SERIES[2])
    cs = cs * f2 - const(COS_SERIES[3])
    cs = cs * f2 + const(COS_SERIES[4])
    cs = cs * f2 - const(0.5)
    cs = cs * f2 + one
    odd, turn = (b & 0x40000000) != 0, (b & 0x80000000) != 0
    c, sv = torch.where(odd, torch.neg(sn), cs), torch.where(odd, cs, sn)
    c, sv = torch.where(turn, torch.neg(c), c), torch.where(turn, torch.neg(sv), sv)
    return rho * c, rho * sv


def philox_normal_reference(n: int, first: int, counter: int, key: PhiloxKey, dtype: torch.dtype = torch.float32,
                            std: float = 1.0, device: torch.device | str = "cpu") -> Tensor:
    """Values first .. first + n - 1 of step ``counter``'s stream, times ``std`` in ``dtype``: the
    definition, in torch operations (any device; ~50 kernels over the values)."""
    if n == 0:
        return torch.empty(0, dtype=dtype, device=device)
    g0, g1 = first // GROUP, (first + n - 1) // GROUP
    blocks = (torch.arange(g0, g1 + 1, dtype=torch.int64, device=device) * 16)[:, None] + torch.arange(16, device=device)
    x = philox_words(blocks, counter, key)
    z0, z1 = _box_muller(x[0], x[1])
    z2, z3 = _box_muller(x[2], x[3])
    values = torch.stack([z0, z1, z2, z3], dim=1).reshape(-1)  # group g: z_l of block 16 g + t at 16 l + t
    start = first - g0 * GROUP
    return values[start : start + n].to(dtype) * torch.tensor(std, dtype=dtype, device=device)


class PhiloxFill:
    """The compiled fill: out <- values first .. of step ``counter``'s stream, times std (CPU float32/64)."""

    def __init__(self, library: native.Library) -> None:
        self.path = library.path
        self._fill = library.handle.tdlm_philox_normal
        self._fill.restype = None
        self._fill.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_long, ctypes.c_uint64, ctypes.c_uint64,
                               ctypes.c_uint32, ctypes.c_uint32, ctypes.c_double]

    @staticmethod
    def accepts(out: Tensor) -> bool:
        """Whether the kernel can fill ``out``: a contiguous CPU float32/64 tensor."""
        return out.device.type == "cpu" and out.dtype in DTYPES and out.is_contiguous()

    def __call__(self, out: Tensor, first: int, counter: int, key: PhiloxKey, std: float) -> None:
        self._fill(DTYPES[out.dtype], out.data_ptr(), out.numel(), first, counter, key[0], key[1], std)


def philox_mismatch(kernel: PhiloxFill) -> str | None:
    """The first probe on which ``kernel`` and `philox_normal_reference` differ (None: bit-identical).

    Probes: lengths around a group (1, 63, 64, 65) and across the kernel's chunk (5000), starts
    inside a group and past 2^32 blocks, counters with a high word, the all-ones key, a std that
    rounds, both dtypes.
    """
    for dtype in DTYPES:
        for n, first, counter, key, std in ((1, 0, 0, (0, 0), 1.0), (63, 5, 1, (1, 2), 0.3),
                                            (65, 64 * 3 + 17, 2**32 + 7, (MASK32, MASK32), 1.7),
                                            (64, 2**38 + 64, 2**40 - 1, (0x12345678, 0x9ABCDEF0), 1e-3),
                                            (5000, 999, 3, (7, 11), 0.1)):
            out = torch.empty(n, dtype=dtype)
            kernel(out, first, counter, key, std)
            expected = philox_normal_reference(n, first, counter, key, dtype, std)
            if not torch.equal(out, expected) or not torch.equal(torch.signbit(out), torch.signbit(expected)):
                return f"{dtype}, n={n}, first={first}, counter={counter}, key={key}, std={std}"
    return None


def verified_philox() -> PhiloxFill | None:
    """The compiled fill if native kernels are on, it builds, and it matches the reference bit for bit."""
    return _checked_philox() if native.enabled() else None


@lru_cache(maxsize=1)
def _checked_philox() -> PhiloxFill | None:
    return native.load_checked(SOURCE, PhiloxFill, philox_mismatch)


def fill_(out: Tensor, first: int, counter: int, key: PhiloxKey, std: float) -> Tensor:
    """out (flat) <- values first .. first + out.numel() - 1 of step ``counter``, times std: the
    compiled fill where it takes ``out``, else the torch reference (the same bits, slower)."""
    kernel = verified_philox()
    if kernel is not None and PhiloxFill.accepts(out):
        kernel(out, first, counter, key, std)
    else:
        out.copy_(philox_normal_reference(out.numel(), first, counter, key, out.dtype, std, out.device).view(out.shape))
    return out

"""The thermostat's noise over a hundred million values: moments, the tails out to five standard
deviations, and no correlation between neighbouring counters (MD steps) or neighbouring blocks.

Every bound is five standard errors of the statistic for an exact unit Gaussian stream, so a
correct stream fails one with probability ~6e-7; the stream is fixed by its key, so a pass is
reproducible. The far tail is where a Box-Muller transform goes wrong first (a logarithm that
loses bits near u = 0, too few bits of u): P(|z| > 5) = 5.7e-7 needs ~1e8 values to count.
"""

from __future__ import annotations

import math

import pytest
import torch

from conftest import needs_native
from tdlm_lightning.md import fused

pytestmark = needs_native

KEY = (0x9E3779B9, 0x7F4A7C15)
CHUNK, CHUNKS = 1 << 22, 32  # 1.3e8 values for the tails, made and counted chunk by chunk
MOMENT_CHUNKS = 4  # 1.7e7 values for the moments (in double)
Z = 5.0
TAIL_CAP = math.sqrt(-2 * math.log(2.0**-24))  # u >= 2^-24: |z| <= 5.77
TAILS = (4.0, 4.5, 5.0)


def _chunk(index: int, counter: int = 5, key=KEY, n: int = CHUNK) -> torch.Tensor:
    return fused.philox_normal_(torch.empty(n), index * n, counter, key)


@pytest.fixture(scope="module")
def totals() -> dict[str, float]:
    """Sums of z, z^2, z^3, z^4 (over the first chunks), the counts beyond each tail threshold
    and the largest |z| (over all)."""
    out = {"n": 0.0, "n_moments": 0.0, "max": 0.0, **{f"z{k}": 0.0 for k in range(1, 5)},
           **{f"tail{t}": 0.0 for t in TAILS}}
    for i in range(CHUNKS):
        z = _chunk(i)
        out["n"] += z.numel()
        far = z.abs()
        far = far[far > TAILS[0]]
        out["max"] = max(out["max"], far.max().item())
        for t in TAILS:
            out[f"tail{t}"] += (far > t).sum().item()
        if i < MOMENT_CHUNKS:
            z = z.double()
            z2 = z * z
            out["n_moments"] += z.numel()
            for k, power in enumerate((z, z2, z2 * z, z2 * z2), start=1):
                out[f"z{k}"] += power.sum().item()
    return out


def test_the_moments_are_a_unit_gaussians(totals):
    # Standard errors of the sample moments: sqrt(Var(z^k) / n), Var z = 1, Var z^2 = 2,
    # Var z^3 = 15, Var z^4 = 96.
    n = totals["n_moments"]
    for k, (mean, var) in {1: (0, 1), 2: (1, 2), 3: (0, 15), 4: (3, 96)}.items():
        assert abs(totals[f"z{k}"] / n - mean) < Z * math.sqrt(var / n), k


def test_the_tails_hold_their_gaussian_share_out_to_five_sigma(totals):
    # The count beyond t is binomial: standard error sqrt(n p) for p << 1. Beyond 5 sigma ~77
    # values are expected; a stream that truncates there or doubles it is many errors off.
    n = totals["n"]
    for t in TAILS:
        p = math.erfc(t / math.sqrt(2))
        assert abs(totals[f"tail{t}"] - n * p) < Z * math.sqrt(n * p), t
    assert 5.0 < totals["max"] <= TAIL_CAP + 1e-6


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return torch.corrcoef(torch.stack((a, b)))[0, 1].item()


def test_neighbouring_counters_and_blocks_are_independent():
    """Values at one index on steps c and c + 1, and values of neighbouring blocks and of one
    block's four outputs (lags 1, 16, 32 within a group of 64): neither the values nor their
    squares correlate (a Box-Muller pair shares its radius, so its squares would if it were wrong)."""
    n = 1 << 21
    bound = Z / math.sqrt(n)  # a sample correlation of independent series: standard error 1/sqrt(n)
    for counter in (0, 2**32 - 1, 2**32):
        now, after = _chunk(0, counter, n=n).double(), _chunk(0, counter + 1, n=n).double()
        assert abs(_corr(now, after)) < bound, counter
        assert abs(_corr(now**2, after**2)) < bound, counter
    z = _chunk(1, n=n).double().view(-1, 4, 16)
    pairs = {"neighbouring blocks": (z[:, :, :-1], z[:, :, 1:]), "a Box-Muller pair": (z[:, 0], z[:, 1]),
             "a block's two pairs": (z[:, :2], z[:, 2:])}
    for name, (a, b) in pairs.items():
        a, b = a.reshape(-1), b.reshape(-1)
        scaled = Z / math.sqrt(a.numel())
        assert abs(_corr(a, b)) < scaled, name
        assert abs(_corr(a**2, b**2)) < scaled, name

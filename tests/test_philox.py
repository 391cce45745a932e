"""The counter-based noise stream: Philox's published answers, values that depend only on
(key, counter, index), and Gaussian statistics."""

from __future__ import annotations

import math
import platform
import shutil
import subprocess

import pytest
import torch
from scipy import stats

from conftest import needs_native
from tdlm_lightning.kernels import build
from tdlm_lightning.md import fused
from tdlm_lightning.md.philox import PhiloxStream

pytestmark = needs_native


@pytest.mark.parametrize("block, counter, key, expected", [
    # Random123's known-answer vectors for philox4x32-10 (kat_vectors), counter words (c0, c1, c2, c3)
    # written as block = c0 + 2^32 c1 and counter = c2 + 2^32 c3.
    (0, 0, (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    (2**64 - 1, 2**64 - 1, (0xFFFFFFFF, 0xFFFFFFFF), (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    (0x85A308D3_243F6A88, 0x03707344_13198A2E, (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
])
def test_philox_matches_the_published_known_answers(block, counter, key, expected):
    assert fused.philox_words(block, counter, key) == expected


def _values(n: int, first: int = 0, counter: int = 0, key=(1, 2), dtype=torch.float32, std: float = 1.0):
    return fused.philox_normal_(torch.empty(n, dtype=dtype), first, counter, key, std)


def test_a_value_depends_only_on_key_counter_and_index():
    n, key = 70_000, (5, 6)
    whole = _values(n, 0, 3, key)
    cuts = [0, 1, 17, 64, 65, 511, 999, 4096 + 64 * 7 + 3, 33_000, 65_536 + 5, n]
    pieces = [_values(b - a, a, 3, key) for a, b in zip(cuts, cuts[1:])]
    assert torch.equal(torch.cat(pieces), whole)
    far = 2**40 + 12_345  # starts far into a step, past 2^32 blocks
    assert torch.equal(_values(300, far, 3, key)[100:], _values(200, far + 100, 3, key))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_step_makes_in_its_kernel_the_values_of_the_fill(dtype):
    """With v = 0 and no force the step leaves v = its noise term: the stream's values from ``first`` on,
    however the span is cut into calls (and into the kernel's blocks and chunks)."""
    n, key, counter, std = 100_003, (0xDEADBEEF, 42), 2**33 + 1, 0.7
    expected = _values(n, 1000, counter, key, dtype, std)
    for cuts in ([0, n], [0, 1, 700, 40_000, n]):
        v = torch.zeros(n, dtype=dtype)
        for a, b in zip(cuts, cuts[1:]):
            x, g = torch.zeros(b - a, dtype=dtype), torch.zeros(b - a, dtype=dtype)
            fused.langevin_step_(x, v[a:b], g, scheme="paper", kick=-0.1, drift=0.1, damping=0.5,
                                 philox=(*key, counter, 1000 + a), noise_std=std)
        assert torch.equal(v, expected)
    assert torch.equal(_values(n, 1000, counter, key, torch.float64), _values(n, 1000, counter, key).double())


STREAM_DUMP = r"""
#include <cstdio>
#include "philox.h"
int main() {  // the bits of ranges of the stream that start and end inside groups, under keys past 2^31
  const unsigned long long starts[] = {0, 5, 1ull << 40}, counters[] = {0, 3, (1ull << 33) + 1};
  float z[1000];
  for (unsigned long long first : starts)
    for (unsigned long long counter : counters) {
      tdlm::philox::normal_range(z, 1000, first, counter, 0xDEADBEEFu, 42u);
      for (float v : z) std::printf("%a\n", v);
    }
}
"""


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64") or shutil.which("c++") is None,
                    reason="the rounds have an AVX2 form only on x86, built here by the system C++ compiler")
def test_the_avx2_rounds_give_the_portable_loop_bits(tmp_path):
    """philox.h's rounds in AVX2 intrinsics and as the portable loop (what NEON and other CPUs run)."""
    if "avx2" not in build.cpu_flags().split():
        pytest.skip("this CPU has no AVX2")
    (tmp_path / "dump.cpp").write_text(STREAM_DUMP)
    outputs = []
    for arch in ("-mavx2", "-mno-avx2"):
        binary = tmp_path / f"dump{arch}"
        subprocess.run(["c++", "-O2", "-std=c++17", *build.FLAGS, arch, f"-I{build.SOURCES[0].parent}",
                        str(tmp_path / "dump.cpp"), "-o", str(binary)], check=True)
        outputs.append(subprocess.run([str(binary)], check=True, capture_output=True, text=True).stdout)
    assert outputs[0] == outputs[1] and len(outputs[0].split()) == 9000


def test_other_counters_and_keys_give_other_values():
    base = _values(4096, 0, 7, (11, 12))
    for counter, key in ((8, (11, 12)), (7 + 2**32, (11, 12)), (7, (12, 12)), (7, (11, 13))):
        other = _values(4096, 0, counter, key)
        assert (other != base).float().mean() > 0.999  # ties only by chance, ~1 in 2^24 per value
    assert not torch.equal(_values(64, 64), _values(64, 0))  # neighbouring groups differ too


def test_the_stream_state_round_trips_and_rejects_what_is_not_one():
    stream = PhiloxStream((3, 4), 17)
    assert PhiloxStream.from_state(stream.state()) == stream
    for bad in ({"kind": "torch"}, {"kind": "philox", "key": [1], "counter": 0}, [1, 2],
                {"kind": "philox", "key": [2**32, 0], "counter": 0}):
        with pytest.raises(ValueError, match="noise_stream"):
            PhiloxStream.from_state(bad)


N_STAT = 1 << 21
Z = 5.0
"""Statistical bounds are 5 standard errors: a correct Gaussian stream fails one with p ~ 6e-7.
The stream is fixed by its key, so a pass is reproducible, not lucky on each run."""


@pytest.fixture(scope="module")
def draws() -> torch.Tensor:
    return _values(N_STAT, 0, 11, (2024, 12)).double()


def test_moments_are_those_of_a_unit_gaussian(draws):
    # Standard errors of the sample moments of a unit Gaussian: sqrt(Var(z^k) / n), with
    # Var z = 1, Var z^2 = 2, Var z^3 = 15, Var z^4 = 96.
    n = draws.numel()
    assert abs(draws.mean()) < Z / math.sqrt(n)
    assert abs(draws.var() - 1) < Z * math.sqrt(2 / n)
    assert abs((draws**3).mean()) < Z * math.sqrt(15 / n)
    assert abs((draws**4).mean() - 3) < Z * math.sqrt(96 / n)


def test_the_distribution_and_its_tails_are_gaussian(draws):
    n = draws.numel()
    # Kolmogorov's limit law: P(sqrt(n) D > 1.95) = 0.001. The polynomials' error (< 1e-7) and the
    # 2^-24 grid of u are far below 1/sqrt(n) = 7e-4.
    assert stats.kstest(draws.numpy(), "norm").statistic < 1.95 / math.sqrt(n)
    # Tail fractions against the binomial standard error sqrt(p / n) (p << 1): the far tail is
    # where a Box-Muller with a poor logarithm near u = 0 (or too few bits of u) goes wrong.
    for threshold in (2.0, 3.0, 4.0, 4.5):
        p = math.erfc(threshold / math.sqrt(2))
        observed = (draws.abs() > threshold).double().mean().item()
        assert abs(observed - p) < Z * math.sqrt(p / n), threshold
    # u = ((a >> 8) + 1) 2^-24 >= 2^-24 caps |z| at sqrt(-2 ln 2^-24) = 5.77.
    assert draws.abs().max() <= math.sqrt(-2 * math.log(2.0**-24)) + 1e-6


def test_pairs_neighbours_steps_and_keys_are_uncorrelated(draws):
    # Sample correlations of independent series have standard error 1/sqrt(n).
    bound = Z / math.sqrt(draws.numel())
    groups = draws.view(-1, 4, 16)
    partners = (groups[:, 0].reshape(-1), groups[:, 1].reshape(-1))  # z0, z1 of one Box-Muller pair
    assert abs(torch.corrcoef(torch.stack(partners))[0, 1]) < 2 * bound  # half as many pairs
    angle = torch.atan2(partners[1], partners[0])  # a pair's angle is uniform
    assert stats.kstest(((angle + math.pi) / (2 * math.pi)).numpy(), "uniform").statistic < 1.95 / math.sqrt(
        angle.numel())
    assert abs(torch.corrcoef(torch.stack((draws[:-1], draws[1:])))[0, 1]) < bound
    for counter, key in ((12, (2024, 12)), (11, (2025, 12))):
        other = _values(N_STAT, 0, counter, key).double()
        assert abs(torch.corrcoef(torch.stack((draws, other)))[0, 1]) < bound

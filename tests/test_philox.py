"""The counter-based noise stream: Philox's published answers, one stream on every path, Gaussian."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import pytest
import torch
from scipy import stats

from tdlm_lightning import native
from tdlm_lightning.optim import philox

needs_kernel = pytest.mark.skipif(philox.verified_philox() is None, reason="no compiled philox fill here")


@pytest.mark.parametrize("counter, key, expected", [
    # Random123's known-answer vectors for philox4x32-10 (kat_vectors): counter words, key words, output.
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
])
def test_philox_rounds_match_the_published_known_answers(counter, key, expected):
    words = philox.philox_rounds([torch.tensor([w]) for w in counter], key)
    assert tuple(int(w) for w in words) == expected


def test_a_value_block_is_philox_of_its_number_and_the_step():
    blocks = torch.tensor([0, 1, 2**32 + 5, 2**62 + 3])
    words = philox.philox_words(blocks, 2**35 + 9, (7, 8))
    for i, block in enumerate(blocks.tolist()):
        expected = philox.philox_rounds([torch.tensor([w]) for w in (block % 2**32, block >> 32, 9, 8)], (7, 8))
        assert [int(w[i]) for w in words] == [int(w) for w in expected]


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_fill_and_the_torch_reference_give_the_same_bits(dtype):
    kernel = philox.verified_philox()
    for n, first, counter, std in ((100_003, 12_345, 2**33 + 1, 0.7), (4096 * 3 + 5, 2**40 + 3, 9, 1.0)):
        out = torch.empty(n, dtype=dtype)
        kernel(out, first, counter, (0xDEADBEEF, 42), std)
        assert torch.equal(out, philox.philox_normal_reference(n, first, counter, (0xDEADBEEF, 42), dtype, std))


@needs_kernel
def test_any_chunking_of_a_step_gives_the_same_values():
    n, key = 20_000, (5, 6)
    whole = philox.fill_(torch.empty(n), 0, 3, key, 1.0)
    cuts = [0, 1, 17, 64, 65, 999, 4096 + 64 * 7 + 3, 13_001, n]
    pieces = [philox.fill_(torch.empty(b - a), a, 3, key, 1.0) for a, b in zip(cuts, cuts[1:])]
    assert torch.equal(torch.cat(pieces), whole)


def test_without_compiled_kernels_the_fill_gives_the_same_bits(monkeypatch):
    native_out = philox.fill_(torch.empty(3000, dtype=torch.float64), 70, 2, (1, 2), 0.25)
    monkeypatch.setenv("TDLM_NATIVE", "0")
    assert philox.verified_philox() is None
    assert torch.equal(philox.fill_(torch.empty(3000, dtype=torch.float64), 70, 2, (1, 2), 0.25), native_out)


@needs_kernel
@pytest.mark.parametrize("flags", [("-mno-avx512f",), ("-mno-avx512f", "-mno-avx2")], ids=["avx2", "no-avx"])
def test_builds_for_other_instruction_sets_give_the_same_bits(flags, tmp_path):
    import ctypes

    compiler = native._compiler()
    source = native.PACKAGE / philox.SOURCE
    library = tmp_path / "philox.so"
    done = subprocess.run([compiler, *native.FLAGS, *flags, "-o", str(library), str(source), "-lm"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    other = philox.PhiloxFill(native.Library(ctypes.CDLL(str(library)), Path(library)))
    for n, first, counter in ((70_001, 33, 4), (129, 2**36 + 1, 2**32 + 5)):
        a, b = torch.empty(n), torch.empty(n)
        other(a, first, counter, (9, 10), 1.3)
        philox.verified_philox()(b, first, counter, (9, 10), 1.3)
        assert torch.equal(a, b)


def test_the_build_key_covers_the_included_header():
    texts = native._source_texts(native.PACKAGE / philox.SOURCE)
    assert len(texts) == 2 and "Philox4x32-10" in texts[1]


N_STAT = 1 << 20
Z_BOUND = 5.0
"""Statistical bounds are 5 standard errors: a correct Gaussian stream fails one with p ~ 6e-7
(the stream is fixed by its key, so a pass is reproducible, not lucky each run)."""


@pytest.fixture(scope="module")
def draws() -> torch.Tensor:
    return philox.philox_normal_reference(N_STAT, 0, 11, (2024, 12)).double()


def test_moments_are_those_of_a_unit_gaussian(draws):
    n = draws.numel()
    assert abs(draws.mean()) < Z_BOUND / math.sqrt(n)
    assert abs(draws.var() - 1) < Z_BOUND * math.sqrt(2 / n)
    assert abs((draws**3).mean()) < Z_BOUND * math.sqrt(15 / n)
    assert abs((draws**4).mean() - 3) < Z_BOUND * math.sqrt(96 / n)


def test_the_distribution_passes_kolmogorov_smirnov(draws):
    # Kolmogorov's limit law: P(sqrt(n) D > 1.95) = 0.001; the polynomials' error (< 1e-7) is far below 1/sqrt(n).
    assert stats.kstest(draws.numpy(), "norm").statistic < 1.95 / math.sqrt(draws.numel())
    tail = (draws.abs() > 3).double().mean()  # P(|z| > 3) = 0.0026998
    assert abs(tail - 0.0026998) < Z_BOUND * math.sqrt(0.0027 / draws.numel())


def test_neighbours_box_muller_partners_and_successive_steps_are_uncorrelated(draws):
    bound = Z_BOUND / math.sqrt(draws.numel())
    groups = draws.view(-1, 4, 16)
    partners = (groups[:, 0].reshape(-1), groups[:, 1].reshape(-1))  # z0, z1 of one Box-Muller pair
    assert abs(torch.corrcoef(torch.stack(partners))[0, 1]) < 2 * bound
    angle = torch.atan2(partners[1], partners[0])  # a pair's angle is uniform
    assert stats.kstest(((angle + math.pi) / (2 * math.pi)).numpy(), "uniform").statistic < 1.95 / math.sqrt(angle.numel())
    assert abs(torch.corrcoef(torch.stack((draws[:-1], draws[1:])))[0, 1]) < bound
    next_step = philox.philox_normal_reference(N_STAT, 0, 12, (2024, 12)).double()
    assert abs(torch.corrcoef(torch.stack((draws, next_step)))[0, 1]) < bound
    other_key = philox.philox_normal_reference(N_STAT, 0, 11, (2025, 12)).double()
    assert abs(torch.corrcoef(torch.stack((draws, other_key)))[0, 1]) < bound

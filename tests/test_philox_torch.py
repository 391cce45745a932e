"""The philox stream in torch operations gives the compiled stream's values bit for bit.

`md.philox_torch` makes the stream where no compiled fill runs; every value must be the one of
`torch.ops.tdlm.philox_normal_` (and so of the fused step), whatever the range, counter, key,
dtype and std, and whether the counter comes as an integer or as the stream's device words.
"""

from __future__ import annotations

import pytest
import torch

from conftest import needs_native
from tdlm_lightning.md import fused, philox_torch
from tdlm_lightning.md.philox import stream_words

pytestmark = needs_native

RANGES = [  # (n, first, counter, key, std): group edges, long ranges, counters past 2^32 and 2^62
    (70_000, 0, 3, (5, 6), 1.0),
    (1000, 17, 2**33 + 1, (0xDEADBEEF, 42), 0.7),
    (300, 2**40 + 12_345, 7, (0xFFFFFFFF, 0xFFFFFFFF), 1e-5),
    (5, 63, 0, (0, 0), 2.0),
    (0, 5, 1, (1, 2), 1.0),
    (2**20 + 77, 3, 2**62 + 9, (123, 456), 1.3),
]


def bits(t: torch.Tensor) -> torch.Tensor:
    return t.view(torch.int32 if t.dtype == torch.float32 else torch.int64)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n, first, counter, key, std", RANGES)
def test_the_torch_fill_gives_the_compiled_fills_bits(dtype, n, first, counter, key, std):
    compiled = fused.philox_normal_(torch.empty(n, dtype=dtype), first, counter, key, std)
    made = philox_torch.philox_normal_(torch.empty(n, dtype=dtype), first, counter, key, std)
    assert torch.equal(bits(made), bits(compiled))
    on_device = philox_torch.philox_normal_(torch.empty(n, dtype=dtype), first, None, key, std,
                                            stream=stream_words(key, counter, "cpu"))  # the counter as device words
    assert torch.equal(bits(on_device), bits(compiled))


def test_the_torch_rounds_give_the_generators_words():
    cases = [(0, 0, (0, 0)), (2**62 + 5, 2**64 - 1, (0xFFFFFFFF, 0xFFFFFFFF)),
             (0x85A308D3_243F6A88, 0x03707344_13198A2E, (0xA4093822, 0x299F31D0))]
    for block, counter, key in cases:
        signed = block - 2**64 if block >= 2**63 else block
        words = philox_torch.philox_words(torch.tensor([signed]), counter, key)
        assert tuple(int(w) for w in words) == fused.philox_words(block, counter, key)


def test_the_fill_follows_the_kernels_and_refuses_bad_output(monkeypatch):
    assert philox_torch.philox_fill(torch.device("cpu")) is fused.philox_normal_
    monkeypatch.setattr(fused, "problem", lambda device: "no compiler here")
    assert philox_torch.philox_fill(torch.device("cpu")) is philox_torch.philox_normal_
    with pytest.raises(ValueError, match="float32/64"):
        philox_torch.philox_normal_(torch.empty(4, dtype=torch.float16), 0, 0, (1, 2))
    with pytest.raises(ValueError, match="counter or the stream"):
        philox_torch.philox_normal_(torch.empty(4), 0, None, (1, 2))

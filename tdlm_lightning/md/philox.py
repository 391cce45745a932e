"""The counter-based noise stream: what a step's values are, and the stream's state.

Value e of step c under key (k0, k1) is a pure function of (k0, k1, c, e): Philox4x32-10 of
block e's counter words, then Box-Muller in single-precision basic operations
(``kernels/csrc/philox.h`` defines it exactly), so it is the same bits on every CPU, thread
count and split of the work. The compiled step (`tdlm_lightning.md.fused`) makes the values
where it uses them, so no noise buffer is written or read; the state is the key and the step
counter, both saved with the optimizer. The quality is Philox's (Random123: passes BigCrush);
the tails end at sqrt(-2 ln 2^-24) = 5.77 standard deviations, as for torch's float32 ``normal_``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

__all__ = ["PhiloxKey", "PhiloxNoise", "PhiloxStream", "key_from", "stream_words"]

PhiloxKey = tuple[int, int]


def key_from(generator: torch.Generator) -> PhiloxKey:
    """A stream key drawn from ``generator`` (two 32-bit words)."""
    words = torch.randint(0, 2**32, (2,), generator=generator, dtype=torch.int64, device=generator.device)
    return int(words[0]), int(words[1])


@dataclass(frozen=True)
class PhiloxNoise:
    """The noise of one step for a list of tensors: tensor i gets values firsts[i] .. of step
    ``counter``'s stream under ``key`` (times the thermostat's std). Where the stream's state
    lives on the device (``words``, see `PhiloxStream.words`), the kernels read the key and the
    counter there and ``counter`` is None."""

    key: PhiloxKey
    counter: int | None
    firsts: tuple[int, ...]
    words: Tensor | None = None


def stream_words(key: PhiloxKey, counter: int, device: torch.device | str) -> Tensor:
    """The int64 tensor [key0, key1, counter] the Triton kernels read (a counter >= 2^63 in two's complement)."""
    signed = counter - (1 << 64) if counter >= 1 << 63 else counter
    return torch.tensor([key[0], key[1], signed], dtype=torch.int64, device=device)


@dataclass
class PhiloxStream:
    """The stream's state: its key and the step whose values come next.

    With ``words`` (`on_device`) the counter lives in that device tensor, which the Triton
    kernels read and `advance` moves on with a device op, so steps can be captured in a CUDA
    graph and replayed; the host reads it back only for `state` (a checkpoint)."""

    key: PhiloxKey
    counter: int = 0
    words: Tensor | None = field(default=None, compare=False, repr=False)

    def on_device(self, device: torch.device | str) -> PhiloxStream:
        """Keep the counter in a tensor on ``device`` from now on."""
        self.words = stream_words(self.key, self.current_counter(), device)
        return self

    def current_counter(self) -> int:
        """The step whose values come next (read back from the device where the counter lives there)."""
        return self.counter if self.words is None else int(self.words[2]) & ((1 << 64) - 1)

    def advance(self) -> None:
        """The step's values are used: move on to the next counter (on the device where it lives there)."""
        if self.words is None:
            self.counter += 1
        else:
            self.words[2:].add_(1)

    def noise(self, firsts: tuple[int, ...]) -> PhiloxNoise:
        """This step's noise for tensors starting at ``firsts`` in the step's stream."""
        if self.words is None:
            return PhiloxNoise(self.key, self.counter, firsts)
        return PhiloxNoise(self.key, None, firsts, self.words)

    def state(self) -> dict[str, Any]:
        """What a checkpoint stores (plain values: torch.load with weights_only takes them)."""
        return {"kind": "philox", "key": list(self.key), "counter": self.current_counter()}

    @classmethod
    def from_state(cls, state: Any) -> PhiloxStream:
        """The stream `state` described; a clear error for anything else."""
        try:
            if state["kind"] != "philox":
                raise ValueError
            k0, k1 = (int(k) for k in state["key"])
            counter = int(state["counter"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"noise_stream: not a 'philox' stream state: {state!r}") from None
        if not (0 <= k0 < 2**32 and 0 <= k1 < 2**32 and 0 <= counter < 2**64):
            raise ValueError(f"noise_stream: 'philox' key words must be 32-bit and the counter in [0, 2^64), got {state!r}")
        return cls((k0, k1), counter)

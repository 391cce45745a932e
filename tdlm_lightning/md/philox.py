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

from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["PhiloxKey", "PhiloxNoise", "PhiloxStream", "key_from"]

PhiloxKey = tuple[int, int]


def key_from(generator: torch.Generator) -> PhiloxKey:
    """A stream key drawn from ``generator`` (two 32-bit words)."""
    words = torch.randint(0, 2**32, (2,), generator=generator, dtype=torch.int64, device=generator.device)
    return int(words[0]), int(words[1])


@dataclass(frozen=True)
class PhiloxNoise:
    """The noise of one step for a list of tensors: tensor i gets values firsts[i] .. of step
    ``counter``'s stream under ``key`` (times the thermostat's std)."""

    key: PhiloxKey
    counter: int
    firsts: tuple[int, ...]


@dataclass
class PhiloxStream:
    """The stream's state: its key and the step whose values come next."""

    key: PhiloxKey
    counter: int = 0

    def state(self) -> dict[str, Any]:
        """What a checkpoint stores (plain values: torch.load with weights_only takes them)."""
        return {"kind": "philox", "key": list(self.key), "counter": self.counter}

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
        if not (0 <= k0 < 2**32 and 0 <= k1 < 2**32 and 0 <= counter < 2**63):
            raise ValueError(f"noise_stream: 'philox' key words must be 32-bit and the counter >= 0, got {state!r}")
        return cls((k0, k1), counter)

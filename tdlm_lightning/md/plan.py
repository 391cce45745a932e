"""How `LangevinOptimizer` cuts its param groups into functional steps, and when it must cut again.

Per group, the parameters with a gradient in runs of one dtype (a parameter without one ends a
run); a run whose positions, velocities and gradients each lie back to back in one storage
(`~tdlm_lightning.md.packing`) is one flat span, so the update is one call over it. Each tensor
also gets its first value in a step's philox stream: its place among all parameters, so its
noise does not depend on packing or on which other parameters are frozen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.md.hyper import Hyper, fingerprint
from tdlm_lightning.md.noise import Segment
from tdlm_lightning.md.packing import FlatSpans, pack

__all__ = ["Call", "Plan", "layout_key", "make_plan", "pack_velocities", "velocity"]


@dataclass
class Call:
    """One functional step: a group's tensors with a gradient (packed runs as one span each)."""

    hyper: Hyper
    xs: list[Tensor]
    vs: list[Tensor]
    grads: list[Tensor]
    firsts: tuple[int, ...]  # each tensor's first value in a step's philox stream


@dataclass
class Plan:
    """A step's calls, the torch stream's noise segments (in call order), and the layout they were made for."""

    key: tuple | None
    calls: list[Call]
    segments: tuple[Segment, ...]


def velocity(state: dict[Tensor, dict[str, Any]], p: Tensor) -> Tensor:
    """The velocity of ``p``, which must still have its shape."""
    v = state[p]["velocity"]
    if v.shape != p.shape:
        raise RuntimeError(f"velocity shape {tuple(v.shape)} != parameter shape {tuple(p.shape)}: "
                           "call resample_velocities() after reshaping parameters")
    return v


def pack_velocities(group: dict[str, Any], state: dict[Tensor, dict[str, Any]]) -> None:
    """Lay a group's velocities back to back (per dtype), like packed parameters."""
    by_dtype: dict[torch.dtype, list[Tensor]] = {}
    for p in group["params"]:
        by_dtype.setdefault(p.dtype, []).append(p)
    for params in by_dtype.values():
        for p, v in zip(params, pack([state[p]["velocity"] for p in params])):
            state[p]["velocity"] = v


def layout_key(groups: list[dict[str, Any]], state: dict[Tensor, dict[str, Any]]) -> tuple | None:
    """What a plan depends on: group values, and every tensor's identity and layout (a plan
    holds its tensors, so no address in the key is reused while it is cached); None when a
    group value is unhashable."""
    key: list[Any] = []
    for group in groups:
        values = fingerprint(group)
        if values is None:
            return None
        key.append(values)
        for p in group["params"]:
            g, v = p.grad, state[p].get("velocity")
            key.append(None if g is None else (p.data_ptr(), p.dtype, p.shape, p.stride(), g.data_ptr(), g.dtype,
                                               g.shape, g.stride(), None if v is None else (v.data_ptr(), v.shape)))
    return tuple(key)


def make_plan(groups: list[dict[str, Any]], state: dict[Tensor, dict[str, Any]], hyper_of: Callable[[dict], Hyper],
              spans: FlatSpans, key: tuple | None) -> Plan:
    """Validate every group (``hyper_of``) and cut it into calls (see the module)."""
    calls, segments, offset = [], [], 0
    for group in groups:
        hyper = hyper_of(group)
        runs: list[list[tuple[Tensor, Tensor, Tensor, int]]] = [[]]
        for p in group["params"]:
            if p.grad is None:
                runs.append([])
            else:
                if runs[-1] and runs[-1][-1][0].dtype != p.dtype:
                    runs.append([])
                runs[-1].append((p, velocity(state, p), p.grad, offset))
            offset += p.numel()
        call = Call(hyper, [], [], [], ())
        for run in filter(None, runs):
            merged = [spans([entry[i] for entry in run]) if len(run) > 1 else None for i in range(3)]
            entries = [(*merged, run[0][3])] if all(s is not None for s in merged) else run
            for x, v, g, first in entries:
                call.xs.append(x)
                call.vs.append(v)
                call.grads.append(g)
                call.firsts += (first,)
                if hyper.noise_std > 0:
                    segments.append((x.dtype, x.shape, hyper.noise_std))
        if call.xs:
            calls.append(call)
    return Plan(key, calls, tuple(segments))

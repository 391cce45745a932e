r"""One underdamped Langevin step over lists of tensors, in the pattern of torch.optim's functional API.

`langevin` updates positions ``params`` and velocities in place from ``grads`` (dE/dx, so the
force is -grad) with one of three implementations that give the same numbers bit for bit on CPU:
`_single_tensor_langevin` (torch ops per tensor), `_multi_tensor_langevin` (``torch._foreach_*``
ops over the lists) and `_fused_langevin` (the compiled one-pass step, `tdlm_lightning.md.fused`).
Every operation rounds once, as torch's kernels do: ``add_`` with ``alpha`` is one fused
multiply-add on CPU, and the compiled step uses fma exactly there.

The thermostat's noise term is ``noise``: None (damping only, for a zero noise std), one tensor
per parameter already scaled by the std (consumed: the multi-tensor step writes into it), or a
`PhiloxNoise` (values of the counter-based stream, made in the compiled step or by the compiled
fill: the CPU kernels, or the Triton kernels on CUDA).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from tdlm_lightning.md import fused as fused_op
from tdlm_lightning.md.hyper import Hyper, parse
from tdlm_lightning.md.philox import PhiloxNoise
from tdlm_lightning.md.philox_torch import philox_fill
from tdlm_lightning.md.walls import Scratch, fold_

__all__ = ["langevin"]

Noise = Sequence[Tensor] | PhiloxNoise | None


@torch.no_grad()
def langevin(
    params: Sequence[Tensor],
    grads: Sequence[Tensor],
    velocities: Sequence[Tensor],
    noise: Noise,
    *,
    dt: float,
    friction: float,
    temperature: float,
    mass: float = 1.0,
    bounds: tuple[float, float] | None = None,
    scheme: str = "baoa",
    foreach: bool | None = None,
    fused: bool | None = None,
    capturable: bool = False,
    scratch: Scratch | None = None,
) -> None:
    """One Langevin step of length dt of every (param, grad, velocity), in place.

    Schemes as in `~tdlm_lightning.md.langevin.LangevinOptimizer`. ``foreach=None`` uses the
    foreach ops on CUDA, ``fused=None`` means False. ``capturable`` reads nothing on the host
    (for CUDA graphs); without it a CPU step checks on the host whether anything left the box.
    ``scratch`` keeps the walls' buffers from step to step.
    """
    hyper = parse(dict(dt=dt, temperature=temperature, friction=friction, mass=mass, bounds=bounds, scheme=scheme))
    step(hyper, params, grads, velocities, noise, foreach=foreach, fused=fused, capturable=capturable,
         scratch=scratch)


def step(hyper: Hyper, params: Sequence[Tensor], grads: Sequence[Tensor], velocities: Sequence[Tensor],
         noise: Noise, *, foreach: bool | None = None, fused: bool | None = None, capturable: bool = False,
         scratch: Scratch | None = None) -> None:
    """`langevin` with already validated hyperparameters."""
    if not len(params) == len(grads) == len(velocities):
        raise ValueError(f"params, grads and velocities differ in length: {len(params)}, {len(grads)}, "
                         f"{len(velocities)}")
    if fused and foreach:
        raise ValueError("fused=True and foreach=True exclude each other")
    if not params:
        return
    if hyper.noise_std == 0.0:
        noise = None
    elif noise is None:
        raise ValueError(f"noise is None but the thermostat's noise std is {hyper.noise_std} (temperature > 0)")
    elif not isinstance(noise, PhiloxNoise) and len(noise) != len(params):
        raise ValueError(f"noise has {len(noise)} tensors for {len(params)} params")
    if foreach is None:
        foreach = params[0].device.type == "cuda"
    if fused:
        _fused_langevin(hyper, params, grads, velocities, noise)
        return
    if isinstance(noise, PhiloxNoise):
        noise = _philox_values(noise, velocities, hyper.noise_std)
    impl = _multi_tensor_langevin if foreach else _single_tensor_langevin
    impl(hyper, list(params), list(grads), list(velocities), None if noise is None else list(noise),
         sync=params[0].device.type == "cpu" and not capturable, scratch=Scratch() if scratch is None else scratch)


def _philox_values(noise: PhiloxNoise, velocities: Sequence[Tensor], std: float) -> list[Tensor]:
    """The philox stream's values for each tensor, times std, in fresh buffers (the compiled fill where
    it runs, else the same values from torch operations: `md.philox_torch`)."""
    if len(noise.firsts) != len(velocities):
        raise ValueError(f"noise has {len(noise.firsts)} starts for {len(velocities)} params")
    fill = philox_fill(velocities[0].device) if velocities else None
    return [fill(torch.empty_like(v, memory_format=torch.contiguous_format), first, noise.counter, noise.key, std,
                 stream=noise.words) for v, first in zip(velocities, noise.firsts)]


def _walls(hyper: Hyper, xs: list[Tensor], vs: list[Tensor], sync: bool, scratch: Scratch) -> None:
    if hyper.bounds is not None:
        low, high = hyper.bounds
        for x, v in zip(xs, vs):
            fold_(x, v, low, high, scratch, sync=sync)


def _single_tensor_langevin(hyper: Hyper, xs: list[Tensor], grads: list[Tensor], vs: list[Tensor],
                            noise: list[Tensor] | None, *, sync: bool, scratch: Scratch) -> None:
    """The step with torch ops, one tensor at a time."""
    damping = hyper.damping

    def thermostat(v: Tensor, n: Tensor | None) -> None:
        if n is not None:
            torch.add(n, v, alpha=damping, out=v)
        elif damping != 1.0:
            v.mul_(damping)

    def drift(x: Tensor, v: Tensor, h: float) -> None:
        x.add_(v, alpha=h)
        _walls(hyper, [x], [v], sync, scratch)

    for i, (x, g, v) in enumerate(zip(xs, grads, vs)):
        n = None if noise is None else noise[i]
        if hyper.scheme == "baoa":
            v.add_(g, alpha=hyper.kick)
            drift(x, v, hyper.drift)
            thermostat(v, n)
            drift(x, v, hyper.drift)
        else:
            thermostat(v, n)
            v.add_(g, alpha=hyper.kick)
            drift(x, v, hyper.drift)


def _multi_tensor_langevin(hyper: Hyper, xs: list[Tensor], grads: list[Tensor], vs: list[Tensor],
                           noise: list[Tensor] | None, *, sync: bool, scratch: Scratch) -> None:
    """The step with ``torch._foreach_*`` ops over the lists (the walls per tensor)."""
    damping = hyper.damping

    def thermostat() -> None:
        if noise is not None:
            torch._foreach_add_(noise, vs, alpha=damping)
            torch._foreach_copy_(vs, noise)
        elif damping != 1.0:
            torch._foreach_mul_(vs, damping)

    def drift(h: float) -> None:
        torch._foreach_add_(xs, vs, alpha=h)
        _walls(hyper, xs, vs, sync, scratch)

    if hyper.scheme == "baoa":
        torch._foreach_add_(vs, grads, alpha=hyper.kick)
        drift(hyper.drift)
        thermostat()
        drift(hyper.drift)
    else:
        thermostat()
        torch._foreach_add_(vs, grads, alpha=hyper.kick)
        drift(hyper.drift)


def _fused_langevin(hyper: Hyper, xs: Sequence[Tensor], grads: Sequence[Tensor], vs: Sequence[Tensor],
                    noise: Noise) -> None:
    """The compiled one-pass step, one call per tensor (non-contiguous ones through contiguous copies)."""
    if isinstance(noise, PhiloxNoise) and len(noise.firsts) != len(xs):
        raise ValueError(f"noise has {len(noise.firsts)} starts for {len(xs)} params")
    for i, (x, g, v) in enumerate(zip(xs, grads, vs)):
        philox = buffer = None
        if isinstance(noise, PhiloxNoise):
            philox = (*noise.key, noise.counter, noise.firsts[i])
        elif noise is not None:
            buffer = noise[i].contiguous()
        xc, vc = x.contiguous(), v.contiguous()
        fused_op.langevin_step_(xc, vc, g.contiguous(), scheme=hyper.scheme, kick=hyper.kick, drift=hyper.drift,
                                damping=hyper.damping, noise=buffer, philox=philox, noise_std=hyper.noise_std,
                                bounds=hyper.bounds, stream=noise.words if isinstance(noise, PhiloxNoise) else None)
        if xc is not x:
            x.copy_(xc)
        if vc is not v:
            v.copy_(vc)

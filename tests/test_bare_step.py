"""The MD loop's optimizer step without torch.optim's wrapper: the same trajectory, and every
registered step hook and profiler range still sees every step."""

from __future__ import annotations

import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook

from tdlm_lightning.md import LangevinOptimizer, bare_step


def _particles(seed: int = 0) -> tuple[torch.nn.Parameter, LangevinOptimizer]:
    x = torch.nn.Parameter(torch.linspace(-0.5, 0.5, 64, dtype=torch.float64))
    opt = LangevinOptimizer([x], dt=0.1, temperature=0.3, friction=1.0, bounds=(-1.0, 1.0),
                            generator=torch.Generator().manual_seed(seed))
    return x, opt


def _run(step_of, steps: int = 5) -> torch.Tensor:
    x, opt = _particles()
    for _ in range(steps):
        x.grad = 2 * x.detach()
        step_of(opt)()
    return x.detach().clone()


def test_the_bare_step_moves_the_particles_as_the_step_does():
    assert torch.equal(_run(bare_step), _run(lambda opt: opt.step))


def test_hooks_and_profiles_still_see_every_step():
    calls = []
    x, opt = _particles()
    assert bare_step(opt) != opt.step  # nothing to see: the wrapper is left out
    opt.register_step_post_hook(lambda *args: calls.append("own"))
    handle = register_optimizer_step_pre_hook(lambda *args: calls.append("global"))
    try:
        for _ in range(3):
            x.grad = torch.zeros_like(x)
            bare_step(opt)()
    finally:
        handle.remove()
    assert calls.count("own") == 3 and calls.count("global") == 3
    with torch.profiler.profile() as profile:
        x.grad = torch.zeros_like(x)
        bare_step(opt)()
    assert any(e.name.startswith("Optimizer.step#LangevinOptimizer") for e in profile.events())

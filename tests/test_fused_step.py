"""The compiled one-pass step gives the numbers of the eager steps bit for bit, on any thread count."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import needs_native
from tdlm_lightning.md import LangevinOptimizer, fused, functional
from tdlm_lightning.md.hyper import parse
from tdlm_lightning.md.philox import PhiloxNoise

pytestmark = needs_native

PROBE = 3 * 512 + 37
"""Elements per probe: several of the kernel's blocks and a ragged end."""
BOUNDS = [(-1.0, 1.0), (-0.3, 0.9), None]  # widths 2 (a power of two) and 1.2 (rounds), and no walls
MODES = ["buffer", "philox", "damp", "none"]  # noise from a buffer, made in the kernel, damping only, neither


def _probe(dtype: torch.dtype, n: int = PROBE, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Positions, velocities and gradients that stay inside, leave the box by less and by more than
    its width (many bounces), land on a wall, start on or beyond one, and carry NaNs and infinities."""
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 0.999
    speed = torch.tensor([1e-2, 1.0, 1e2, 3e2, 1e4], dtype=torch.float64)[torch.arange(n) % 5]
    v = torch.randn(n, generator=g, dtype=torch.float64) * speed
    grad = torch.randn(n, generator=g, dtype=torch.float64)
    x[7], v[7], grad[7] = 1.0, 0.0, 0.0        # on the wall, at rest
    x[8], v[8], grad[8] = 0.9, 2.0, 0.0        # lands exactly on a wall after the first drift (dt = 0.1)
    x[9], v[9] = 3.5, 0.0                      # starts outside
    x[10], v[10] = -0.0, -0.0                  # signed zeros
    grad[11] = math.nan
    x[12] = math.nan
    v[13] = math.inf
    x[14], v[14] = 0.5, 1e30                   # far beyond any box in one drift
    return x.to(dtype), v.to(dtype), grad.to(dtype)


def _run(impl: str, dtype: torch.dtype, scheme: str, mode: str, bounds, n: int = PROBE):
    """x, v after one functional step on the probe by ``impl`` ("single", "foreach" or "fused")."""
    temperature, friction = (0.7, 0.8) if mode in ("buffer", "philox") else (0.0, 0.8 if mode == "damp" else 0.0)
    hyper = parse(dict(dt=0.1, temperature=temperature, friction=friction, mass=1.3, bounds=bounds, scheme=scheme))
    x, v, grad = _probe(dtype, n)
    noise = None
    if mode == "buffer":
        noise = [torch.randn(n, generator=torch.Generator().manual_seed(1), dtype=dtype) * hyper.noise_std]
    elif mode == "philox":
        noise = PhiloxNoise((0x1234, 0xFEDCBA98), 2**33 + 5, (70,))
    functional.step(hyper, [x], [grad], [v], noise, foreach=impl == "foreach", fused=impl == "fused")
    return x, v


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same bits: values, signs of zeros and NaNs in the same places."""
    return torch.equal(a.view(torch.int64 if a.dtype == torch.float64 else torch.int32),
                       b.view(torch.int64 if b.dtype == torch.float64 else torch.int32)) or (
        torch.equal(torch.isnan(a), torch.isnan(b)) and torch.equal(torch.signbit(a), torch.signbit(b))
        and torch.equal(a.nan_to_num(0.0), b.nan_to_num(0.0)))


@pytest.mark.parametrize("bounds", BOUNDS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("scheme", ["baoa", "paper"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_foreach_and_single_tensor_steps_are_bit_identical(dtype, scheme, mode, bounds):
    single, foreach, compiled = (_run(impl, dtype, scheme, mode, bounds) for impl in ("single", "foreach", "fused"))
    for a, b, c in zip(single, foreach, compiled):
        assert _same(a, b) and _same(a, c)
    x = compiled[0]
    if bounds is not None:  # every coordinate that is not NaN ends strictly inside
        low, high = bounds
        finite = ~torch.isnan(x)
        assert bool(((x[finite] > low) & (x[finite] < high)).all()) and not finite.all()


def test_the_probe_reaches_every_wall_branch():
    x, v, grad = _probe(torch.float64)
    after = x + 0.05 * (v - 0.1 * grad)  # about the first drift
    overshoot = torch.where(after > 1, after - 1, torch.where(after < -1, -1 - after, 0.0))
    assert (overshoot == 0).any() and ((0 < overshoot) & (overshoot < 2)).any() and (overshoot > 4).any()
    x1, v1 = _run("fused", torch.float64, "baoa", "none", (-1.0, 1.0))
    flipped = torch.sign(v1) == -torch.sign(v)
    assert flipped.any() and (~flipped).any()  # odd and even numbers of bounces
    assert x1[7] == torch.nextafter(torch.tensor(1.0, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64))
    assert math.isnan(x1[12]) and math.isnan(x1[11])  # a NaN stays NaN


@pytest.mark.parametrize("mode", ["buffer", "philox"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_thread_or_two_give_the_same_bits(dtype, mode):
    n = 5 * 32768 + 999  # several of the kernel's parallel chunks and a ragged one
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _run("fused", dtype, "baoa", mode, (-1.0, 1.0), n)
        torch.set_num_threads(2)
        two = _run("fused", dtype, "baoa", mode, (-1.0, 1.0), n)
    finally:
        torch.set_num_threads(threads)
    assert all(_same(a, b) for a, b in zip(one, two))
    assert all(_same(a, b) for a, b in zip(one, _run("single", dtype, "baoa", mode, (-1.0, 1.0), n)))


def test_non_contiguous_parameters_take_the_fused_step_with_the_same_numbers():
    def run(fused_step: bool):
        g = torch.Generator().manual_seed(0)
        flat = torch.nn.Parameter(torch.rand(33, 7, generator=g, dtype=torch.float64) * 2 - 1)
        strided = torch.nn.Parameter((torch.rand(9, 8, generator=g, dtype=torch.float64) * 2 - 1).T)
        opt = LangevinOptimizer([flat, strided], dt=0.2, temperature=0.5, friction=1.0, bounds=(-1.0, 1.0),
                                generator=torch.Generator().manual_seed(5), fused=fused_step, noise="philox")
        for _ in range(30):
            for p in (flat, strided):
                p.grad = -3.0 * p.detach()
            opt.step()
        return [flat.detach(), strided.detach()] + [opt.state[p]["velocity"] for p in (flat, strided)]

    for a, b in zip(run(False), run(True)):
        assert torch.equal(a, b)


def test_the_optimizer_uses_the_compiled_step_where_it_can():
    p = torch.nn.Parameter(torch.zeros(10))
    make = lambda **kw: LangevinOptimizer([p], dt=0.1, temperature=1.0, friction=1.0, **kw)  # noqa: E731
    default = make()
    assert default.fused and default.noise_stream == "philox"
    assert not make(fused=False).fused and make(fused=False).noise_stream == "philox"  # the same stream
    assert not make(capturable=True).fused and make(capturable=True).noise_stream == "torch"
    half = torch.nn.Parameter(torch.zeros(3, dtype=torch.float16))
    with pytest.raises(ValueError, match="float32 or float64.*float16"):
        LangevinOptimizer([half], dt=0.1, temperature=1.0, friction=1.0)
    with pytest.raises(AttributeError):
        default.fused = False  # read-only
    for bad in ("yes", 1):
        with pytest.raises(ValueError, match="fused"):
            make(fused=bad)


def test_misuse_of_the_op_is_a_clear_error():
    x, v, g = (torch.zeros(8) for _ in range(3))
    base = dict(scheme="baoa", kick=-0.1, drift=0.05, damping=1.0)
    cases = [
        ((x, v, g[:4]), {}, "grad has 4 elements"),
        ((x, v.double(), g), {}, "v has dtype Double"),
        ((x, torch.zeros(8, 2)[:, 0], g), {}, "v must be contiguous"),
        ((x.half(), v.half(), g.half()), {}, "float32 or float64"),
        ((x, x, g), {}, "must not share memory"),
        ((x, v, g), {"scheme": "verlet"}, "scheme"),
        ((x, v, g), {"bounds": (1.0, -1.0)}, "bounds"),
        ((x, v, g), {"noise": torch.zeros(8), "philox": (1, 2, 3, 4)}, "not both"),
        ((x, v, g), {"philox": (2**32, 0, 0, 0)}, "32-bit"),
    ]
    for args, overrides, message in cases:
        with pytest.raises(RuntimeError, match=message):
            fused.langevin_step_(*args, **{**base, **overrides})

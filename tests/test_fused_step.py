"""The compiled one-pass CPU step gives the eager step's numbers bit for bit, or is not used."""

from __future__ import annotations

import warnings

import pytest
import torch

from conftest import needs_fused_step
from tdlm_lightning import bench, native
from tdlm_lightning.optim import LangevinOptimizer, fused, langevin, philox


def _optimizer(params, fused_step, **kw):
    return LangevinOptimizer(params, generator=torch.Generator().manual_seed(5), fused_step=fused_step,
                             prefetch_noise=False, **kw)


@needs_fused_step
def test_the_kernel_is_used_by_default_on_cpu_unless_turned_off(monkeypatch):
    monkeypatch.delenv("TDLM_NATIVE", raising=False)  # the suite may run with the kernels off
    p = torch.nn.Parameter(torch.zeros(10))
    assert _optimizer([p], None, dt=0.1, temperature=1.0, friction=1.0).uses_fused_step
    assert not _optimizer([p], False, dt=0.1, temperature=1.0, friction=1.0).uses_fused_step
    monkeypatch.setenv("TDLM_NATIVE", "0")
    assert not _optimizer([p], None, dt=0.1, temperature=1.0, friction=1.0).uses_fused_step
    assert _optimizer([p], True, dt=0.1, temperature=1.0, friction=1.0).uses_fused_step  # asked for explicitly


def _machine_run(fused_step: bool, dtype: str, scheme: str, bounds=True, steps: int = 150):
    """A small TDLM at a temperature high enough that many coordinates hit the walls."""
    machine = bench.make_machine(bench.parse_args(f"--M 40 --N 4 --L 4 --replicas 3 --dtype {dtype}".split()))
    optimizer = _optimizer(machine.parameters(), fused_step, dt=5e-2, temperature=0.3, friction=0.5,
                           bounds=bench.WALLS if bounds else None, scheme=scheme)
    machine.integrate(steps, optimizer)
    return [p.detach().clone() for p in machine.parameters()], [optimizer.state[p]["velocity"].clone()
                                                                 for p in machine.parameters()]


@needs_fused_step
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("scheme", ["baoa", "paper"])
def test_a_tdlm_trajectory_is_the_same_bit_for_bit_with_the_kernel_and_without(dtype, scheme):
    torch.manual_seed(0)
    eager = _machine_run(False, dtype, scheme)
    torch.manual_seed(0)
    compiled = _machine_run(True, dtype, scheme)
    for a, b in zip(eager[0] + eager[1], compiled[0] + compiled[1]):
        assert torch.equal(a, b)
    torch.manual_seed(0)
    free = _machine_run(False, dtype, scheme, bounds=False)
    assert max(p.abs().max().item() for p in free[0]) > 1  # without walls they leave: the walls acted
    assert max(p.abs().max().item() for p in compiled[0]) < 1


@needs_fused_step
def test_loose_and_odd_parameters_mix_kernel_and_eager_calls_with_the_same_numbers():
    def run(fused_step):
        g = torch.Generator().manual_seed(0)
        contiguous = torch.nn.Parameter(torch.rand(33, 7, generator=g, dtype=torch.float64) * 2 - 1)
        strided = torch.nn.Parameter((torch.rand(9, 8, generator=g, dtype=torch.float64) * 2 - 1).T)
        strided32 = torch.nn.Parameter((torch.rand(6, 5, generator=g) * 2 - 1).T)  # not contiguous: eager
        params = [contiguous, strided, strided32]
        opt = _optimizer(params, fused_step, dt=0.2, temperature=0.5, friction=1.0, bounds=(-1.0, 1.0))
        for _ in range(30):
            for p in params:
                p.grad = -3.0 * p.detach()
            opt.step()
        return params, opt

    eager, compiled = run(False), run(True)
    assert len(compiled[1]._prepared.fused_calls) == 1 and len(compiled[1]._prepared.eager_calls) == 2
    for p, q in zip(eager[0], compiled[0]):
        assert torch.equal(p, q) and torch.equal(eager[1].state[p]["velocity"], compiled[1].state[q]["velocity"])


class _Perturbed:
    """The real kernel, then one element of x moved by one ulp (or the walls left out)."""

    def __init__(self, kernel: fused.FusedStep, skip_walls: bool = False) -> None:
        self.kernel, self.skip_walls, self.path = kernel, skip_walls, kernel.path

    def __call__(self, x, v, g, noise, params):
        if self.skip_walls:
            params = fused.StepParams(*(getattr(params, name) for name, _ in fused.StepParams._fields_))
            params.walls = 0
        self.kernel(x, v, g, noise, params)
        if not self.skip_walls:
            x[3] = torch.nextafter(x[3], torch.tensor(2.0, dtype=x.dtype))


@needs_fused_step
@pytest.mark.parametrize("skip_walls", [False, True])
def test_the_load_time_check_catches_a_kernel_that_rounds_or_reflects_differently(skip_walls):
    kernel = langevin.verified_fused_step()
    assert langevin.fused_step_mismatch(kernel) is None
    assert langevin.fused_step_mismatch(_Perturbed(kernel, skip_walls)) is not None


def test_without_a_compiler_the_eager_step_runs_and_asking_for_the_kernel_fails_clearly(monkeypatch, tmp_path):
    monkeypatch.delenv("TDLM_NATIVE", raising=False)  # the suite may run with the kernels off
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("TDLM_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "load", native.load.__wrapped__)  # uncached for this test
    monkeypatch.setattr(langevin, "verified_fused_step", langevin.verified_fused_step.__wrapped__)
    p = torch.nn.Parameter(torch.zeros(10))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        opt = _optimizer([p], None, dt=0.1, temperature=1.0, friction=1.0)
    assert not opt.uses_fused_step
    assert any("no-such-cc" in str(w.message) for w in caught)
    p.grad = torch.ones(10)
    opt.step()
    assert torch.isfinite(p).all()
    with pytest.raises(RuntimeError, match="fused_step=True.*no-such-cc"), pytest.warns(RuntimeWarning):
        _optimizer([p], True, dt=0.1, temperature=1.0, friction=1.0)


@needs_fused_step
def test_the_library_is_built_once_per_cache_and_loads_from_it(monkeypatch, tmp_path):
    monkeypatch.setenv("TDLM_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(native, "load", native.load.__wrapped__)  # uncached for this test
    first = fused.FusedStep(native.load(fused.SOURCE))
    built = list(tmp_path.glob("fused_step-*.so"))
    assert len(built) == 1 and first.path == built[0] and not list(tmp_path.glob("*.partial"))
    stamp = built[0].stat().st_mtime_ns
    second = fused.FusedStep(native.load(fused.SOURCE))
    assert second.path == built[0] and built[0].stat().st_mtime_ns == stamp
    assert langevin.fused_step_mismatch(second) is None


def test_fused_step_must_be_a_bool():
    with pytest.raises(ValueError, match="fused_step"):
        _optimizer([torch.nn.Parameter(torch.zeros(3))], "yes", dt=0.1, temperature=1.0, friction=1.0)


@needs_fused_step
def test_the_kernel_split_over_threads_gives_the_same_numbers():
    """With two intra-op threads a large parameter is split over two kernel threads."""
    assert fused.MIN_PER_THREAD * 2 < 300_000

    def run(fused_step):
        g = torch.Generator().manual_seed(2)
        p = torch.nn.Parameter(torch.rand(300_001, generator=g) * 2 - 1)  # an odd split
        opt = _optimizer([p], fused_step, dt=0.5, temperature=0.5, friction=1.0, bounds=(-1.0, 1.0),
                         init_velocity="zero")
        for _ in range(5):
            p.grad = 4.0 * p.detach()
            opt.step()
        return p.detach(), opt.state[p]["velocity"], opt.noise_path

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        eager, compiled = run(False), run(True)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(eager[0], compiled[0]) and torch.equal(eager[1], compiled[1])
    assert (compiled[1] != 0).all()  # from zero velocities: every element was updated, on both threads
    if philox.verified_philox() is not None:  # each thread made its part of the noise, from its offset
        assert compiled[2] == "made inside the fused step" and eager[2] == "drawn in the step"

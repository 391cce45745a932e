"""Noise drawn ahead on a worker thread gives the same trajectory as noise drawn in the step."""

from __future__ import annotations

import io

import pytest
import torch

from tdlm_lightning.machine import ThermalMachine
from tdlm_lightning.optim import LangevinOptimizer, noise


def _setup(prefetch: bool, stream: str):
    torch.manual_seed(0)
    a = torch.nn.Parameter(torch.rand(40, 30, dtype=torch.float64) * 2 - 1)
    b = torch.nn.Parameter(torch.rand(50, dtype=torch.float32) * 2 - 1)
    opt = LangevinOptimizer([a, b], dt=0.1, temperature=0.5, friction=1.0, bounds=(-1.0, 1.0),
                            prefetch_noise=prefetch, noise=stream)
    return opt, [a, b]


def _steps(opt, params, n: int) -> None:
    for _ in range(n):
        for p in opt.param_groups[-1]["params"]:
            p.grad = None
        for p in params:
            p.grad = 3.0 * p.detach()
        opt.step()


def _finish_draw_ahead(opt: LangevinOptimizer) -> None:
    if opt._noise._pending is not None:
        opt._noise._pending[2].result()


def _history(prefetch: bool, stream: str) -> tuple[list[torch.Tensor], bool]:
    """Everything a run sees while the generator is used around and between prefetched draws."""
    opt, params = _setup(prefetch, stream)
    seen = []
    _steps(opt, params, 3)
    in_flight = opt._noise._pending is not None
    _finish_draw_ahead(opt)  # so a state read too late really is one draw ahead
    saved = io.BytesIO()
    torch.save(opt.state_dict(), saved)  # taken while the next draw may be in flight
    seen.append(torch.randn(4, generator=opt.generator, dtype=torch.float64))  # other use of the generator
    opt.param_groups[0]["temperature"] = 0.2  # a scheduler changes a hyperparameter
    _steps(opt, params, 2)
    opt.resample_velocities()
    _steps(opt, params, 2)
    c = torch.nn.Parameter(torch.zeros(9, dtype=torch.float64))  # the plan changes: a rollback
    opt.add_param_group({"params": [c]})
    _steps(opt, params + [c], 3)
    _finish_draw_ahead(opt)
    _steps(opt, params, 2)  # c gets no gradient: fewer numbers drawn, the draw ahead is rolled back
    seen += [p.detach().clone() for p in params + [c]] + [opt.state[p]["velocity"].clone() for p in params + [c]]

    resumed, params2 = _setup(prefetch, stream)  # resume from the mid-run checkpoint
    with torch.no_grad():
        _steps(resumed, params2, 3)  # reach the same positions as at the save
    saved.seek(0)
    resumed.load_state_dict(torch.load(saved, weights_only=True))
    _steps(resumed, params2, 4)
    seen += [p.detach().clone() for p in params2]
    return seen, in_flight


@pytest.mark.parametrize("stream", noise.STREAMS)
def test_prefetched_noise_gives_the_same_stream_through_resume_resampling_and_shape_changes(monkeypatch, stream):
    monkeypatch.setattr(noise, "PREFETCH_MIN_NUMEL", 0)  # the test tensors are small
    plain, plain_in_flight = _history(prefetch=False, stream=stream)
    ahead, ahead_in_flight = _history(prefetch=True, stream=stream)
    assert not plain_in_flight and ahead_in_flight  # the worker really drew ahead
    assert len(plain) == len(ahead)
    for u, w in zip(plain, ahead):
        assert u.dtype == w.dtype and torch.equal(u, w)


def test_small_draws_are_not_prefetched():
    opt, params = _setup(prefetch=True, stream="philox")
    _steps(opt, params, 2)
    assert opt._noise._pending is None  # 1250 numbers: a thread hand-off costs more than the draw


def test_prefetch_noise_must_be_a_bool():
    with pytest.raises(ValueError, match="prefetch_noise"):
        LangevinOptimizer([torch.nn.Parameter(torch.zeros(2))], dt=0.1, temperature=1.0, friction=1.0,
                          prefetch_noise="yes")


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_run_with_noise_drawn_ahead_resumes_from_its_checkpoint_bit_for_bit(tiny_config, tmp_path, monkeypatch):
    # The checkpoint at the end of the first leg is written while the next step's noise is in
    # flight; the resumed leg must redraw exactly that noise. The plain run (tiny draws are not
    # prefetched) is the reference.
    from tdlm_lightning.run import build_run, execute

    def run(name: str, t_max: float, *extra: str):
        run = build_run(tiny_config(f"t_max={t_max}", "checkpoint.every_steps=0", *extra), tmp_path / name)
        execute(run)
        return run

    plain = run("plain", 1.0)
    monkeypatch.setattr(noise, "PREFETCH_MIN_NUMEL", 0)
    # Where the compiled kernels carry the step the machine makes the noise in the fused step
    # instead; without them (as on a CPU without AVX-512) the run draws ahead.
    monkeypatch.setattr(ThermalMachine, "_compiled_forces", lambda self: False)
    first = run("ahead", 0.5)
    assert first.trainer.optimizers[0]._noise._pending is not None  # saved with a draw in flight
    resumed = run("ahead", 1.0, "ckpt_path=last")
    assert resumed.machine.md_step == plain.machine.md_step == 100
    assert resumed.machine.resumed_at_step == 50 and plain.machine.resumed_at_step == 0  # for steps/s
    for p, q in zip(plain.machine.state, resumed.machine.state):
        assert torch.equal(p, q)
    for p, q in zip(plain.trainer.optimizers[0].state.values(), resumed.trainer.optimizers[0].state.values()):
        assert torch.equal(p["velocity"], q["velocity"])


def test_the_optimizer_says_where_its_noise_is_made(monkeypatch):
    opt, params = _setup(prefetch=True, stream="philox")
    assert opt.noise_path == "no step yet"
    _steps(opt, params, 2)
    if opt.uses_fused_step:  # small and fused: the kernel makes the noise, no buffer is kept
        assert opt.noise_path == "made inside the fused step" and opt._noise.buffers() == []
    else:
        assert opt.noise_path == "drawn in the step"
    monkeypatch.setattr(noise, "PREFETCH_MIN_NUMEL", 0)
    ahead, params = _setup(prefetch=True, stream="philox")
    _steps(ahead, params, 2)
    assert ahead.noise_path == "drawn ahead on a worker thread"
    plain, params = _setup(prefetch=False, stream="torch")
    _steps(plain, params, 1)
    assert plain.noise_path == "drawn in the step" and plain._noise.buffers()
    for group in plain.param_groups:
        group["temperature"] = 0.0
    _steps(plain, params, 1)
    assert plain.noise_path == "none"

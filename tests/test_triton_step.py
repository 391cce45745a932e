"""The Triton kernels, run on CPU in Triton's interpreter: the step gives the CPU step's numbers,
the fill the CPU noise stream value for value, kT and the walls, an exact resume, and the fused
force passes the autograd forces.

TRITON_INTERPRET=1 must be set before the kernels are first imported, so
`test_the_triton_kernels_pass_in_the_interpreter` runs this file again in a subprocess with it;
there every other test runs, elsewhere they are skipped, except on a CUDA device, where they run
the compiled kernels (benchmarks/gpu_check.sh). The interpreter makes about 1e5 element updates
a second, so the shapes are small: a few thousand elements, tens of steps.
"""

from __future__ import annotations

import copy
import math
from types import SimpleNamespace

import pytest
import torch

from conftest import TRITON_DEVICE as DEVICE
from conftest import needs_native, rerun_in_interpreter, reruns_in_interpreter
from conftest import needs_triton as interpreted
from test_fused_step import _probe, _same
from tdlm_lightning.kernels import backend
from tdlm_lightning.md import LangevinOptimizer, fused, functional
from tdlm_lightning.md.hyper import parse
from tdlm_lightning.md.philox import stream_words
from tdlm_lightning.physics.fused_forces import SpinStep, TritonForces
from tdlm_lightning.physics.hamiltonian import AutogradForces
from tdlm_lightning.physics.state import TdlmState
from tdlm_lightning.simulation import Simulation

KEY, COUNTER, FIRST = (0x1234, 0xFEDCBA98), 2**33 + 5, 70  # words past 2^31 and 2^32: every word of the layout


@reruns_in_interpreter
def test_the_triton_kernels_pass_in_the_interpreter():
    rerun_in_interpreter(__file__)


def test_backend_triton_without_a_gpu_or_the_interpreter_names_the_key(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(ValueError, match="machine.backend=triton: .*CUDA device"):
        backend.resolve("triton", "cpu")
    assert fused.implementation("cpu") == "native" and fused.implementation("cuda") == "triton"


def _step(dtype, scheme, mode, bounds, implementation):
    """x, v after one step on the probe: the Triton op ("triton") or the per-tensor torch step
    ("torch", its noise buffer the CPU stream's values where ``mode`` is philox)."""
    temperature, friction = (0.7, 0.8) if mode in ("buffer", "philox") else (0.0, 0.8 if mode == "damp" else 0.0)
    hyper = parse(dict(dt=0.1, temperature=temperature, friction=friction, mass=1.3, bounds=bounds, scheme=scheme))
    x, v, grad = (t.to(DEVICE if implementation == "triton" else "cpu") for t in _probe(dtype))
    buffer = None
    if mode == "buffer":
        buffer = (torch.randn(x.numel(), generator=torch.Generator().manual_seed(1), dtype=dtype)
                  * hyper.noise_std).to(x.device)
    elif mode == "philox" and implementation == "torch":
        buffer = torch.empty_like(x)
        torch.ops.tdlm.philox_normal_(buffer, FIRST, COUNTER, *KEY, hyper.noise_std)  # the C++ stream
    if implementation == "triton":
        fused.langevin_step_(x, v, grad, scheme=scheme, kick=hyper.kick, drift=hyper.drift, damping=hyper.damping,
                             noise=buffer, philox=(*KEY, COUNTER, FIRST) if mode == "philox" else None,
                             noise_std=hyper.noise_std, bounds=hyper.bounds)
    else:
        functional.step(hyper, [x], [grad], [v], None if buffer is None else [buffer], foreach=False, fused=False)
    return x.cpu(), v.cpu()


@interpreted
@needs_native
@pytest.mark.parametrize("bounds", [(-1.0, 1.0), (-0.3, 0.9), None])
@pytest.mark.parametrize("mode", ["philox", "buffer", "damp", "none"])
@pytest.mark.parametrize("scheme", ["baoa", "paper"])
@pytest.mark.parametrize("dtype", [torch.float32] + ([torch.float64] if DEVICE == "cuda" else []))
def test_the_step_gives_the_cpu_step_bit_for_bit(dtype, scheme, mode, bounds):
    """Kick, drifts, walls with many bounces, NaNs and infinities, thermostat: every bit, and with
    philox the noise made in the kernel is the C++ stream's."""
    triton, torch_step = (_step(dtype, scheme, mode, bounds, impl) for impl in ("triton", "torch"))
    assert all(_same(a, b) for a, b in zip(triton, torch_step))


@interpreted
@needs_native
@pytest.mark.skipif(DEVICE == "cuda", reason="exact on a GPU (its fma rounds once)")
@pytest.mark.parametrize("scheme", ["baoa", "paper"])
def test_the_step_in_float64_agrees_to_the_interpreters_rounding(scheme):
    # The interpreter takes a float64 fma as a product and a sum (one extra rounding, 1.1e-16
    # relative), which the fold of an overshoot divides by 2w and multiplies back: 1e-13 bounds it
    # away from the probe's 1e4 and 1e30 speeds (there the fold keeps few bits of any position).
    (x, v), (x_ref, v_ref) = (_step(torch.float64, scheme, "philox", (-0.3, 0.9), impl) for impl in ("triton", "torch"))
    slow = _probe(torch.float64)[1].abs() <= 3e2
    torch.testing.assert_close(x[slow], x_ref[slow], rtol=1e-13, atol=1e-13, equal_nan=True)
    torch.testing.assert_close(v[slow], v_ref[slow], rtol=1e-13, atol=1e-13, equal_nan=True)


@interpreted
@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_fill_is_the_cpu_stream_value_for_value(dtype):
    for n, first, counter, key in ((5000, 0, 0, (1, 2)), (777, 2**40 + 12_345, 2**33 + 1, (0xDEADBEEF, 42))):
        out = fused.philox_normal_(torch.empty(n, dtype=dtype, device=DEVICE), first, counter, key, 0.7).cpu()
        reference = torch.ops.tdlm.philox_normal_(torch.empty(n, dtype=dtype), first, counter, *key, 0.7)
        assert torch.equal(out, reference)


def _box(n: int, steps: int, dt: float, state=None):
    """Free particles between walls at +/-1 on the fused (Triton) step; returns x, v, the optimizer."""
    x = torch.nn.Parameter((torch.rand(n, generator=torch.Generator().manual_seed(0)) * 2 - 1).to(DEVICE))
    opt = LangevinOptimizer([x], dt=dt, temperature=0.5, friction=1.0, bounds=(-1.0, 1.0), fused=True,
                            generator=torch.Generator(device=DEVICE).manual_seed(3))
    if state is not None:
        x.data.copy_(state[0])
        opt.load_state_dict(copy.deepcopy(state[1]))
    for _ in range(steps):
        x.grad = torch.zeros_like(x)
        opt.step()
    return x.detach().clone(), opt.state[x]["velocity"].clone(), opt


@interpreted
def test_free_particles_in_a_box_sample_kt_and_a_flat_density():
    """m<v^2> = kT and a uniform density between the walls, at a dt where one drift of 2v
    crosses the box (width 2) several times for fast particles: many bounces per drift."""
    n = 10_000
    x, v, opt = _box(n, 12, dt=4.0)
    assert opt.fused and opt.noise_stream == "philox"
    # Maxwell start, exact OU steps and speed-preserving reflections keep v exactly Maxwellian:
    # the mean of v^2 over 1e4 walkers has a std of kT sqrt(2/n) = 0.0071; 5 std = 0.035.
    assert abs(v.square().mean().item() - 0.5) < 0.035
    assert bool(((x > -1) & (x < 1)).all())
    # Uniform in (-1, 1): each of 10 bins holds 1000 +/- 30 walkers; 5 std = 150.
    counts = torch.histc(x, bins=10, min=-1.0, max=1.0)
    assert (counts - n / 10).abs().max().item() < 150, counts


@interpreted
def test_a_resumed_run_continues_bit_for_bit():
    whole_x, whole_v, opt = _box(2048, 6, dt=0.5)
    half_x, _, half = _box(2048, 3, dt=0.5)
    state = half.state_dict()
    assert state["noise_stream"]["counter"] == 3
    resumed_x, resumed_v, resumed = _box(2048, 3, dt=0.5, state=(half_x, state))
    assert torch.equal(resumed_x, whole_x) and torch.equal(resumed_v, whole_v)
    assert resumed.state_dict()["noise_stream"] == opt.state_dict()["noise_stream"]


@interpreted
def test_backend_triton_runs_the_machine_on_the_fused_step(make_state):
    state, images, labels = make_state(depth=3, replicas=2, n_train=16, width=3, n_input=8, dtype=torch.float32)
    data = SimpleNamespace(train_images=images, train_labels=labels, test_images=images, test_labels=labels)
    machine = Simulation(width=3, depth=3, n_train=16, n_input=8, n_samples=2, backend="triton").to(DEVICE)
    machine.set_boundaries(data)
    assert machine.backend_choice.name == "triton" and (DEVICE == "cuda" or "interpreter" in machine.backend_choice.reason)
    assert isinstance(machine.force_field(), TritonForces)
    optimizer = machine.make_optimizer()
    assert optimizer.fused and optimizer.noise_stream == "philox"
    machine.advance(3)
    assert bool(torch.isfinite(machine.energies()).all()) and math.isfinite(machine.kinetic_temperature().item())
    assert all(bool(((p > -1) & (p < 1)).all()) for p in machine.state)


@interpreted
@pytest.mark.parametrize("depth, width, n_train", [(4, 3, 150), (2, 5, 40)])  # two image blocks; no middle layer
def test_the_fused_force_passes_give_the_autograd_forces(make_state, depth, width, n_train):
    state, images, labels = make_state(depth=depth, replicas=2, n_train=n_train, width=width, n_input=30)
    on_device = TdlmState(*(t.to(DEVICE) for t in state))
    energies, grads = TritonForces(on_device, images.to(DEVICE), labels.to(DEVICE))(on_device)
    reference_energies, reference = AutogradForces(state, images, labels)(state)
    # float64; only the sums' order and tanh's formula differ: round-off of a few 1e-16.
    torch.testing.assert_close(energies.cpu(), reference_energies, rtol=1e-13, atol=1e-13)
    for g, ref in zip(grads, reference):
        torch.testing.assert_close(g.cpu(), ref, rtol=1e-12, atol=1e-13)


@interpreted
def test_misuse_of_the_triton_step_is_a_clear_error_before_any_launch():
    x, v, g = (torch.zeros(8, device=DEVICE) for _ in range(3))
    base = dict(scheme="baoa", kick=-0.1, drift=0.05, damping=1.0)
    cases = [
        ((x, v, g[:4]), {}, "grad must be a contiguous torch.float32 tensor of 8 elements"),
        ((x, v.double(), g), {}, "v must be a contiguous torch.float32"),
        ((x.half(), v.half(), g.half()), {}, "float32 or float64"),
        ((x, x, g), {}, "must not share memory"),
        ((x, v, g), {"scheme": "verlet"}, "scheme"),
        ((x, v, g), {"bounds": (1.0, -1.0)}, "bounds"),
        ((x, v, g), {"noise": torch.zeros(8, device=DEVICE), "philox": (1, 2, 3, 4)}, "not both"),
        ((x, v, g), {"philox": (2**32, 0, 0, 0)}, "32-bit"),
        ((x, v, g), {"philox": (1, 2, 3, 4), "stream": torch.zeros(3, device=DEVICE)}, "int64 tensor"),
    ]
    for args, overrides, message in cases:
        with pytest.raises(RuntimeError, match=message):
            fused.langevin_step_(*args, **{**base, **overrides})


def _tile_noise_reference(shape, counter, key, std, dtype):
    """The spins' tile-layout noise from the CPU stream: spin (s, r, n, m) takes word m % 4 of
    block 2^60 + ((s R + r) N + n) ceil(M / 4) + m // 4, i.e. the stream's value
    2^62 + 64 (B // 16) + 16 (m % 4) + B % 16 with B = that block less 2^60."""
    hidden, R, N, M = shape
    rows = torch.arange(hidden * R * N).view(-1, 1)
    m = torch.arange(M).view(1, -1)
    block = rows * ((M + 3) // 4) + m // 4
    index = 64 * (block // 16) + 16 * (m % 4) + block % 16
    values = torch.ops.tdlm.philox_normal_(torch.empty(int(index.max()) + 1, dtype=dtype), 2**62, counter, *key, std)
    return values[index].view(shape)


@interpreted
@needs_native
@pytest.mark.parametrize("scheme", ["baoa", "paper"])
@pytest.mark.parametrize("counter", [7, 2**31 + 5, 2**32 + 5, 2**63 - 3])  # the C++ stream's counters end at 2^63
def test_the_fused_spin_step_is_the_forces_then_the_step_bit_for_bit(make_state, scheme, counter):
    """`step_spins` (pass 2 with the spins' update fused in) against the forces' dE/dS followed by
    the step kernel with the tile-layout noise from the CPU stream as its buffer: every bit of S
    and v_S, the weights' gradients, and the stream's words untouched (the optimizer advances them)."""
    key = (0x9E3779B9, 0x7F4A7C15)
    state, images, labels = make_state(depth=4, replicas=2, n_train=70, width=5, n_input=12, dtype=torch.float32)
    state = TdlmState(*(t.to(DEVICE) for t in state))
    images, labels = images.to(DEVICE), labels.to(DEVICE)
    hyper = parse(dict(dt=0.05, temperature=0.3, friction=0.7, mass=1.0, bounds=(-1.0, 1.0), scheme=scheme))
    velocity = torch.randn(state.S.shape, generator=torch.Generator().manual_seed(2)).to(DEVICE)
    coefficients = fused.step_coefficients(hyper.kick, hyper.drift, hyper.damping, hyper.noise_std, hyper.bounds,
                                           torch.float32, state.S.device)
    expected = TdlmState(*(t.clone() for t in state)), velocity.clone()
    forces = TritonForces(expected[0], images, labels)
    grads = forces(expected[0])[1]
    noise = _tile_noise_reference(tuple(state.S.shape), counter, key, hyper.noise_std, torch.float32).to(DEVICE)
    reference_grads = TdlmState(*(g.clone() for g in grads))
    fused.langevin_step_(expected[0].S.view(-1), expected[1].view(-1), grads.S.reshape(-1), scheme=scheme,
                         kick=hyper.kick, drift=hyper.drift, damping=hyper.damping, noise=noise.view(-1),
                         noise_std=hyper.noise_std, bounds=hyper.bounds)
    stream = stream_words(key, counter, DEVICE)
    spin_step = SpinStep(coefficients, scheme == "paper", stream.clone())
    got = TritonForces(state, images, labels).step_spins(state, velocity, spin_step)
    assert _same(state.S.cpu(), expected[0].S.cpu()) and _same(velocity.cpu(), expected[1].cpu())
    for name in ("J_in", "J_mid", "J_out"):
        assert torch.equal(getattr(got, name), getattr(reference_grads, name)), name
    assert torch.equal(spin_step.stream, stream)


@interpreted
@needs_native
@pytest.mark.parametrize("counter", [2**31 + 5, 2**32 + 5])
def test_a_device_counter_past_32_bits_gives_the_cpu_stream(counter):
    """The stream state read on the device (a counter word >= 2^31 or a high word) makes the C++ values."""
    out = fused.philox_normal_(torch.empty(300, device=DEVICE), 65, None, (5, 6), 1.0,
                               stream=stream_words((5, 6), counter, DEVICE)).cpu()
    assert torch.equal(out, torch.ops.tdlm.philox_normal_(torch.empty(300), 65, counter, 5, 6, 1.0))


@interpreted
def test_the_optimizer_keeps_the_counter_on_the_device_and_checkpoints_it():
    x = torch.nn.Parameter(torch.zeros(100, device=DEVICE))
    opt = LangevinOptimizer([x], dt=0.1, temperature=1.0, friction=1.0, bounds=(-1.0, 1.0), fused=True,
                            capturable=True, generator=torch.Generator(device=DEVICE).manual_seed(1))
    words = opt.philox_state
    assert words is not None and words.device == x.device and opt.capturable and opt.fused
    for _ in range(3):
        x.grad = torch.zeros_like(x)
        opt.step()
    assert opt.philox_state is words and int(words[2]) == 3 == opt.state_dict()["noise_stream"]["counter"]
    state = opt.state_dict()
    state["noise_stream"]["counter"] = 2**64 - 1  # the last counter: two's complement on the device
    opt.load_state_dict(state)
    assert int(opt.philox_state[2]) == -1 and opt.state_dict()["noise_stream"]["counter"] == 2**64 - 1


@interpreted
def test_graphed_fused_steps_replay_the_eager_trajectory_bit_for_bit(make_state):
    """The triton backend's whole step (fused spin update, weights' step, device counter) captured
    once and replayed: the same positions, velocities and counter as eager steps."""
    from graph_emulation import EmulatedGraphBackend
    from tdlm_lightning.simulation.cuda_graph import GraphedSteps

    state, images, labels = make_state(depth=3, replicas=2, n_train=24, width=3, n_input=8, dtype=torch.float32)
    data = SimpleNamespace(train_images=images, train_labels=labels, test_images=images, test_labels=labels)
    runs = []
    for graph in (None, GraphedSteps(3, EmulatedGraphBackend())):
        torch.manual_seed(0)
        machine = Simulation(width=3, depth=3, n_train=24, n_input=8, n_samples=2, backend="triton").to(DEVICE)
        machine.set_boundaries(data)
        machine.graphed_steps = graph
        optimizer = machine.make_optimizer(capturable=True, generator=torch.Generator(DEVICE).manual_seed(4))
        assert optimizer.fused and optimizer.capture_key() is not None
        machine.advance(11)
        runs.append(([p.detach().clone() for p in machine.state],
                     [v.clone() for v in machine.velocities()],
                     optimizer.state_dict()["noise_stream"]["counter"], graph))
    (eager_x, eager_v, eager_counter, _), (x, v, counter, graph) = runs
    assert graph.problem is None and graph.captures == 1
    assert counter == eager_counter == 11
    assert all(torch.equal(a, b) for a, b in zip(x + v, eager_x + eager_v))

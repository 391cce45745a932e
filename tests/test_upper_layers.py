"""The compiled upper layers: their tanh, their forces against autograd, and what they promise
(any thread count gives the same bits, as do builds for other instruction sets), or they are not used."""

from __future__ import annotations

import ctypes
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from tdlm_lightning import hamiltonian, native, upper_layers
from tdlm_lightning.hamiltonian import ForceBuffers, analytic_forces, autograd_forces

KERNEL = upper_layers.checked_upper_kernel()  # on any CPU; the forces use it only with AVX-512
needs_kernel = pytest.mark.skipif(
    KERNEL is None, reason="compiled upper layers unavailable: "
    + (native.problem(upper_layers.SOURCE) or "" if native.enabled() else "turned off by TDLM_NATIVE"))


@pytest.fixture
def forces_use_the_kernel(monkeypatch):
    """The forces take the kernel on any CPU (by default only where it was built with AVX-512)."""
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", upper_layers.checked_upper_kernel)


def upper_problem(n_hidden: int, R: int, M: int, N: int, n_labels: int, dtype: torch.dtype, seed: int = 0):
    """A random state of layers 2..L (values in (-1, 1)) and +/-1 labels."""
    g = torch.Generator().manual_seed(seed)

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1

    state = (uniform(n_hidden, R, M, N), torch.empty(R, N, 1, dtype=dtype), uniform(n_hidden - 1, R, N, N),
             uniform(R, n_labels, N))
    labels = torch.randint(0, 2, (M, n_labels), generator=g).to(dtype) * 2 - 1
    return state, labels


def largest(t: torch.Tensor) -> float:
    """The largest magnitude in t, at least 1 (the scale of an absolute tolerance)."""
    return max(float(t.abs().max()), 1.0) if t.numel() else 1.0


def run_kernel(kernel, state, labels, threads: int = 1, need_forces: bool = True):
    S, _, J_mid, J_out = state
    n_hidden, R, M, N = S.shape
    grads = (torch.zeros_like(S), None, torch.full_like(J_mid, torch.nan), torch.full_like(J_out, torch.nan))
    norms = torch.full((n_hidden + 1, R), torch.nan, dtype=S.dtype)
    scratch = torch.empty(threads * kernel.scratch_bytes(S.dtype, M, N, labels.shape[1]), dtype=torch.uint8)
    upper_layers.on_threads(threads, lambda: kernel(state, labels, grads, norms, scratch, need_forces))
    return norms[1:], grads[0], grads[2], grads[3]


def first_layer_problem(R: int, M: int, N: int, dtype: torch.dtype, room: int = 0, seed: int = 0):
    """Layer 1's spins S [1, R, M, N] in (-1, 1) and a buffer whose rows hold its fields [M, R*N] in
    (-2, 2) and then `room` more numbers (as the marked-pixel buffers leave room)."""
    g = torch.Generator().manual_seed(seed)
    S = torch.rand(1, R, M, N, generator=g, dtype=dtype) * 2 - 1
    return S, torch.rand(M, R * N + room, generator=g, dtype=dtype) * 4 - 2


def run_first_layer(kernel, S, rows, threads: int = 1, need_forces: bool = True):
    """E_1 [R], dE_1/dS_1 [R, M, N] and what the kernel leaves in the fields, of a copy of `rows`."""
    fields = rows.clone()[:, :S.shape[1] * S.shape[3]]
    grad_S = torch.full_like(S, torch.nan)
    norms = torch.full((2, S.shape[1]), torch.nan, dtype=S.dtype)
    upper_layers.on_threads(threads, lambda: kernel.first_layer(S, fields, grad_S, norms, need_forces))
    return norms[0], grad_S[0], fields


@needs_kernel
def test_float_tanh_is_within_three_ulps_everywhere():
    # Every 12e-6 on [-12, 12] (past 9.01 tanh is 1 in float), plus special values; the reference is
    # float64 tanh (error 1e-16, far below a float ulp). The series and the division give ~2.7 ulps.
    x = torch.cat([torch.linspace(-12, 12, 2_000_001),
                   torch.tensor([0.0, -0.0, 1e-30, -1e-38, 1e-45, 20.0, 40.0, 1e30, float("inf"), -float("inf")])])
    got, want = KERNEL.tanh(x).double(), torch.tanh(x.double())
    ulp = (want.float().abs().nextafter(torch.tensor(float("inf"))) - want.float().abs()).double()
    assert ((got - want).abs() / ulp).max() <= 3.0
    assert torch.equal(torch.signbit(KERNEL.tanh(torch.tensor([-0.0, -1e-30, -5.0]))), torch.tensor([True] * 3))
    assert KERNEL.tanh(torch.full((20,), torch.nan)).isnan().all()


@needs_kernel
def test_double_tanh_is_within_two_ulps():
    # Against tanh in long double (x86: 64-bit mantissa); where long double is double, that reference
    # is itself ~1 ulp off, hence the bound of 6e-16 (2.7 ulps) rather than the 3.6e-16 seen on x86.
    x = torch.linspace(-25, 25, 2_000_001, dtype=torch.float64)
    got = KERNEL.tanh(x).numpy().astype(np.longdouble)
    want = np.tanh(x.numpy().astype(np.longdouble))
    assert float(np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-300))) <= 6e-16
    assert torch.equal(KERNEL.tanh(torch.tensor([0.0, 30.0, -30.0], dtype=torch.float64)),
                       torch.tensor([0.0, 1.0, -1.0], dtype=torch.float64))


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vector_and_lane_tanh_give_the_same_bits(dtype):
    # An array of 16k + 5 values: the last 5 go lane by lane; shifted by one, each value takes the other path.
    x = torch.linspace(-9, 9, 16 * 300 + 5, dtype=dtype)
    whole, shifted = KERNEL.tanh(x), KERNEL.tanh(x[1:].contiguous())
    assert torch.equal(whole[1:], shifted)


@needs_kernel
@pytest.mark.parametrize("n_hidden, R, M, N, n_labels", [
    (1, 2, 9, 1, 1),     # L = 2: the last layer only, one unit
    (2, 3, 37, 5, 2),
    (3, 2, 41, 10, 2),   # the benchmark's width
    (2, 2, 23, 16, 2),   # exactly one vector of floats
    (2, 2, 19, 17, 3),   # one more: two vectors, the general path
    (2, 1, 8, 40, 2),    # the paper's widest
    (2, 1, 5, 64, 2),    # the widest taken
])
def test_forces_agree_with_autograd_to_round_off(n_hidden, R, M, N, n_labels):
    state, labels = upper_problem(n_hidden, R, M, N, n_labels, torch.float64, seed=N)
    energies, forces = upper_layers.reference_upper_layers(state, labels)
    got = run_kernel(KERNEL, state, labels, threads=2)
    for a, b in zip(got, (energies, *forces)):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13 * largest(b))
    state32 = tuple(t.float() for t in state)
    got32 = run_kernel(KERNEL, state32, labels.float())
    for a, b in zip(got32, (energies, *forces)):  # float32: its round-off (eps 6e-8) over sums of N terms
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-5 * largest(b))


@needs_kernel
def test_a_satisfied_layer_exerts_no_force_and_gives_no_nan():
    state, labels = upper_problem(2, 2, 13, 6, 2, torch.float64)
    S, _, J_mid, J_out = state
    J_mid[0, 1].zero_()
    S[1, 1].zero_()  # replica 1's layer 2: S_2 = tanh(S_1 0) = 0 exactly, E_2 = 0
    norms, gS, gJ_mid, _ = run_kernel(KERNEL, state, labels)
    assert norms[0, 1] == 0 and norms[0, 0] > 0
    assert not any(t.isnan().any() for t in (gS, gJ_mid))
    assert gJ_mid[0, 1].abs().max() == 0  # dE_2/dJ_2 = 0 for that replica
    energies, (ref_S, ref_J_mid, _) = upper_layers.reference_upper_layers(state, labels)
    torch.testing.assert_close(gS, ref_S, rtol=1e-13, atol=1e-13)


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_any_thread_count_gives_the_same_bits(dtype):
    state, labels = upper_problem(3, 5, 101, 10, 2, dtype, seed=3)
    one = run_kernel(KERNEL, state, labels, threads=1)
    S, rows = first_layer_problem(5, 301, 10, dtype, room=4, seed=3)
    first = run_first_layer(KERNEL, S, rows, threads=1)
    for threads in (2, 3, 8):
        for a, b in zip(one, run_kernel(KERNEL, state, labels, threads=threads)):
            assert torch.equal(a, b)
        for a, b in zip(first, run_first_layer(KERNEL, S, rows, threads=threads)):
            assert torch.equal(a, b)


@needs_kernel
def test_energies_alone_are_those_of_the_forces_call():
    state, labels = upper_problem(3, 2, 30, 7, 2, torch.float32)
    with_forces = run_kernel(KERNEL, state, labels)[0]
    alone = run_kernel(KERNEL, state, labels, need_forces=False)
    assert torch.equal(alone[0], with_forces)
    assert alone[2].isnan().all()  # no forces written


@needs_kernel
@pytest.mark.parametrize("R, M, N, room", [
    (2, 9, 1, 0),      # one unit
    (3, 37, 5, 7),     # rows with room after them
    (2, 130, 10, 0),   # the benchmark's width; more rows than one run of the tanh
    (2, 23, 16, 0),    # exactly one vector of floats
    (2, 19, 17, 3),    # one more
    (1, 8, 40, 0),     # the paper's widest
    (2, 5, 64, 0),     # the widest taken
])
def test_first_layer_agrees_with_autograd_to_round_off(R, M, N, room):
    S, rows = first_layer_problem(R, M, N, torch.float64, room, seed=N)
    want = upper_layers.reference_first_layer(S, rows[:, :R * N])
    for a, b in zip(run_first_layer(KERNEL, S, rows, threads=2), want):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13 * largest(b))
    got32 = run_first_layer(KERNEL, S.float(), rows.float())
    for a, b in zip(got32, want):  # float32: its round-off (eps 6e-8) over sums of M N squares
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-5 * largest(b))
    assert torch.equal(run_first_layer(KERNEL, S, rows, need_forces=False)[0], run_first_layer(KERNEL, S, rows)[0])


@needs_kernel
def test_a_satisfied_first_layer_exerts_no_force_and_gives_no_nan():
    S, rows = first_layer_problem(3, 21, 6, torch.float64)
    rows[:, 6:12], S[0, 1] = 0, 0  # replica 1: S_1 = tanh(0) exactly, E_1 = 0
    E, gS, d = run_first_layer(KERNEL, S, rows)
    assert E[1] == 0 and (E[[0, 2]] > 0).all()
    assert not gS.isnan().any() and not d.isnan().any()
    assert gS[1].abs().max() == 0 and d[:, 6:12].abs().max() == 0


@needs_kernel
def test_first_layer_takes_only_fields_of_its_shape():
    S, rows = first_layer_problem(2, 7, 3, torch.float32)
    with pytest.raises(ValueError, match=r"layer 1's fields must be \[7, 6\]"):
        KERNEL.first_layer(S, rows[:, :5], torch.empty_like(S), torch.empty(2, 2), True)
    with pytest.raises(ValueError, match="unit column stride"):
        KERNEL.first_layer(S, torch.empty(6, 7).T, torch.empty_like(S), torch.empty(2, 2), True)


@needs_kernel
@pytest.mark.parametrize("flags", [("-mno-avx512f",), ("-mno-avx512f", "-mno-avx2", "-mno-fma")],
                         ids=["avx2", "no-avx"])
def test_builds_for_other_instruction_sets_give_the_same_bits(flags, tmp_path):
    done = subprocess.run([native._compiler(), *native.FLAGS, *flags, "-o", str(tmp_path / "upper.so"),
                           str(native.PACKAGE / upper_layers.SOURCE), "-lm", "-lpthread"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    other = upper_layers.UpperLayers(native.Library(ctypes.CDLL(str(tmp_path / "upper.so")), Path(tmp_path)))
    for dtype in (torch.float32, torch.float64):
        state, labels = upper_problem(2, 2, 29, 10, 2, dtype, seed=7)
        for a, b in zip(run_kernel(KERNEL, state, labels), run_kernel(other, state, labels)):
            assert torch.equal(a, b)
        S, rows = first_layer_problem(3, 70, 10, dtype, room=2, seed=7)
        for a, b in zip(run_first_layer(KERNEL, S, rows), run_first_layer(other, S, rows)):
            assert torch.equal(a, b)
        x = torch.linspace(-10, 10, 1001, dtype=dtype)
        assert torch.equal(other.tanh(x), KERNEL.tanh(x))


@needs_kernel
def test_the_probe_catches_a_kernel_that_drops_a_term():
    assert upper_layers.upper_kernel_mismatch(KERNEL) is None

    class NoDownTerms:  # dE/dS of the input layers left without the upper layers' d J
        def scratch_bytes(self, *args):
            return KERNEL.scratch_bytes(*args)

        def __call__(self, state, labels, grads, norms, scratch, need_forces):
            kept = grads[0].clone()
            KERNEL(state, labels, grads, norms, scratch, need_forces)
            grads[0][:-1] = kept[:-1]

        def first_layer(self, S, fields, grad_S, norms, need_forces):
            KERNEL.first_layer(S, fields, grad_S, norms, need_forces)

    assert "dE/dS" in upper_layers.upper_kernel_mismatch(NoDownTerms())

    class NoTanhSlope(NoDownTerms):  # d_1 = -g_1, as if tanh'(h) were 1
        def __call__(self, *args, **options):
            KERNEL(*args, **options)

        def first_layer(self, S, fields, grad_S, norms, need_forces):
            KERNEL.first_layer(S, fields, grad_S, norms, need_forces)
            fields.copy_(-grad_S[0].transpose(0, 1).reshape(fields.shape))

    assert "d_1" in upper_layers.upper_kernel_mismatch(NoTanhSlope())


@needs_kernel
def test_full_forces_with_the_kernel_agree_with_autograd_and_keep_no_tanh_of_the_upper_layers(make_state,
                                                                                             forces_use_the_kernel):
    state, images, labels = make_state(depth=5, replicas=3, n_train=40, width=6, n_input=11, dtype=torch.float64)
    buffers = ForceBuffers(state, images, labels)  # for one thread (the suite's): a scratch within th_in
    assert buffers.upper is not None and not hasattr(buffers, "th_mid")
    assert buffers.upper_scratch.untyped_storage().data_ptr() == buffers.th_in.untyped_storage().data_ptr()
    energies, grads = analytic_forces(state, images, labels, out=buffers)
    ref_energies, ref_grads = autograd_forces(state, images, labels)
    torch.testing.assert_close(energies, ref_energies, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


def test_wide_layers_and_other_devices_take_the_eager_path(make_state):
    state, images, labels = make_state(depth=3, replicas=1, n_train=4, width=upper_layers.MAX_WIDTH + 1, n_input=5)
    assert not upper_layers.UpperLayers.accepts(state.S, labels)
    assert ForceBuffers(state, images, labels).upper is None
    assert not upper_layers.UpperLayers.accepts(state.S.to(torch.bfloat16), labels.to(torch.bfloat16))


def test_without_compiled_kernels_the_eager_path_runs(make_state, monkeypatch):
    monkeypatch.setenv("TDLM_NATIVE", "0")
    state, images, labels = make_state(depth=4, replicas=2, n_train=9, width=5, n_input=7, dtype=torch.float64)
    assert ForceBuffers(state, images, labels).upper is None
    energies, grads = analytic_forces(state, images, labels)
    ref_energies, ref_grads = autograd_forces(state, images, labels)
    torch.testing.assert_close(energies, ref_energies, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


@needs_kernel
def test_a_run_records_its_upper_layers_path_and_a_resume_on_another_path_warns(tiny_config, tmp_path, monkeypatch,
                                                                                forces_use_the_kernel):
    from tdlm_lightning.run import build_run, execute

    execute(build_run(tiny_config("t_max=0.5", "checkpoint.every_steps=0"), tmp_path / "run"))
    assert json.loads((tmp_path / "run" / "run.json").read_text())["upper_layers_path"] == "compiled per replica, from layer 1's tanh"
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", lambda: None)  # as without a compiler
    with pytest.warns(UserWarning, match="compiled per replica, from layer 1's tanh for the rest of the forces and this run uses batched torch"):
        execute(build_run(tiny_config("t_max=0.75", "checkpoint.every_steps=0", "ckpt_path=last"), tmp_path / "run"))
    assert json.loads((tmp_path / "run" / "run.json").read_text())["upper_layers_path"] == "batched torch kernels"

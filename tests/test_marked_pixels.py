"""The first layer's products as gathers over the images' marked pixels (`marked_pixels`)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from tdlm_lightning import bench, hamiltonian, marked_pixels, native
from tdlm_lightning.hamiltonian import ForceBuffers, TdlmState, analytic_forces, autograd_forces
from tdlm_lightning.marked_pixels import MarkedPixels, group_lists, marked_kernel_mismatch, ordered_sums

KERNEL = marked_pixels.verified_marked_kernel()
needs_kernel = pytest.mark.skipif(KERNEL is None, reason="marked-pixel kernel unavailable here: "
                                  + (native.problem(marked_pixels.SOURCE) or "turned off by TDLM_NATIVE"))


@pytest.fixture(autouse=True)
def kernel_on(monkeypatch):
    """The forces use the kernel checked at import (None where it cannot be built or TDLM_NATIVE=0
    is set, and the kernel tests then skip), whatever a test changes afterwards."""
    monkeypatch.setattr(hamiltonian, "verified_marked_kernel", lambda: KERNEL)


def sparse_images(n_train: int, n_input: int, kind: str, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """Two-valued images with ~15% of one value ("ink") and three constant pixels of each value."""
    g = torch.Generator().manual_seed(seed)
    ink = torch.rand(n_train, n_input, generator=g) < 0.15
    background, ink_value = {"+/-1": (-1.0, 1.0), "0/1": (0.0, 1.0), "rare low": (1.0, -1.0)}[kind]
    images = torch.where(ink, ink_value, background)
    images[:, :3], images[:, 3:6] = background, ink_value
    return images.to(dtype)


def state_for(images: torch.Tensor, depth=4, replicas=3, width=5, seed=1) -> tuple[TdlmState, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    M, n_input = images.shape

    def u(*shape):
        return (torch.rand(*shape, generator=g, dtype=images.dtype) * 2 - 1) * 0.9

    state = TdlmState(u(depth - 1, replicas, M, width), u(replicas, width, n_input),
                      u(depth - 2, replicas, width, width), u(replicas, 2, width))
    labels = torch.eye(2, dtype=images.dtype)[torch.arange(M) % 2] * 2 - 1
    return state, labels


def test_grouped_lists_hold_every_list_once_longest_first_padded_with_the_zero_row():
    lists = [np.array([1, 4]), np.array([], dtype=np.int64), np.array([0, 2, 3, 5]), np.array([2])]
    grouped = group_lists(lists, zero=9, group=3, targets=[10, 11, 12, 13])
    start, idx, rows = grouped.start.tolist(), grouped.idx.view(-1, 3).tolist(), grouped.rows.tolist()
    # Lists 2, 0, 3 (lengths 4, 2, 1) in a group of 4 positions; list 1 (empty) alone in a group of 0.
    assert start == [0, 4, 4] and rows == [12, 10, 13, 11, -1, -1] and len(idx) == 4
    assert [r[0] for r in idx] == [0, 2, 3, 5] and [r[1] for r in idx] == [1, 4, 9, 9]
    assert [r[2] for r in idx] == [2, 9, 9, 9]
    assert grouped.zero == 9 and grouped.n_out == 14
    assert [(row, members.tolist()) for row, members in grouped.plain()] == [
        (12, [0, 2, 3, 5]), (10, [1, 4]), (13, [2]), (11, [])]


def test_lists_that_name_rows_outside_the_source_are_refused():
    with pytest.raises(ValueError, match="source rows 0..8"):
        group_lists([np.array([1, 9])], zero=9, group=2)
    with pytest.raises(ValueError, match="one output row each"):
        group_lists([np.array([1])], zero=9, group=2, targets=[0, 1])


@needs_kernel
def test_the_kernel_sums_in_list_order_as_torch_additions_do():
    assert marked_kernel_mismatch(KERNEL) is None


class _Reversed:
    """The kernel on reversed lists: the same sums in another order, which rounds differently."""

    def __init__(self, kernel):
        self.kernel, self.group, self.lanes, self.room = kernel, kernel.group, kernel.lanes, kernel.room

    def __call__(self, lists, src, offset, scale, out):
        plain = lists.plain()
        reverse = group_lists([members[::-1] for _, members in plain], lists.zero, self.group, [r for r, _ in plain])
        self.kernel(reverse, src, offset, scale, out)


@needs_kernel
def test_the_load_time_check_catches_another_order_of_summation():
    assert marked_kernel_mismatch(_Reversed(KERNEL)) is not None


@needs_kernel
def test_the_kernel_refuses_a_source_without_its_zero_row_and_room():
    lists = group_lists([np.array([0, 1])], zero=2, group=KERNEL.group)
    with pytest.raises(ValueError, match="zero row and room"):
        KERNEL(lists, torch.zeros(2, 4), torch.zeros(4), 1.0, torch.empty(1, 4))


@needs_kernel
@pytest.mark.parametrize("kind", ["+/-1", "0/1", "rare low"])
def test_marked_forces_agree_with_autograd_to_float64_round_off(kind):
    images = sparse_images(40, 29, kind)
    state, labels = state_for(images)
    buffers = ForceBuffers(state, images, labels)
    assert buffers.marked is not None and buffers.varying is None
    assert buffers.marked.scale == {"+/-1": 2.0, "0/1": 1.0, "rare low": -2.0}[kind]
    e_marked, g_marked = analytic_forces(state, images, labels, out=buffers)
    e_auto, g_auto = autograd_forces(state, images, labels)
    torch.testing.assert_close(e_marked, e_auto, rtol=1e-13, atol=1e-13)
    for name, a, b in zip(TdlmState._fields, g_marked, g_auto):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13, msg=name)


@needs_kernel
def test_marked_fields_and_weight_gradient_are_the_ordered_sums_bit_for_bit():
    images = sparse_images(37, 23, "+/-1", dtype=torch.float32)
    state, labels = state_for(images, replicas=2, width=3)
    buffers = ForceBuffers(state, images, labels)
    marked = buffers.marked
    J = state.J_in.reshape(-1, images.shape[1])
    fields = buffers.first_layer_fields(J, images)
    bias = torch.mv(J, marked.base)
    assert torch.equal(fields, ordered_sums(marked.by_image, J.T.contiguous(), bias, marked.scale))
    d = buffers.th_in
    d.uniform_(-1, 1, generator=torch.Generator().manual_seed(3))
    buffers.first_layer_weight_gradient(d, images)
    d_sum = d.sum(dim=0)
    expected = torch.outer(d_sum, marked.base)
    by_pixel = ordered_sums(marked.by_pixel, d, d_sum * marked.unmarked, marked.scale)
    expected[:, marked.varying] = by_pixel[marked.varying].T
    assert torch.equal(buffers.grads.J_in.view(J.shape), expected)


@needs_kernel
def test_the_transposed_weights_borrow_the_force_buffer_where_it_holds_them_with_the_same_bits():
    images = sparse_images(60, 40, "+/-1")
    constant = (images == images[:1]).all(dim=0)
    state, labels = state_for(images)
    J = state.J_in.reshape(-1, images.shape[1])
    borrowed = ForceBuffers(state, images, labels)
    assert borrowed.marked.weights_storage.untyped_storage().data_ptr() == borrowed.grads.S.untyped_storage().data_ptr()
    borrowed.grads.S.fill_(float("nan"))  # what the last step left there, the zero row included, must not count
    fields = borrowed.first_layer_fields(J, images).clone()
    own = MarkedPixels.of(images, constant, J.shape[0], KERNEL)
    assert own.weights_storage.untyped_storage().data_ptr() != borrowed.grads.S.untyped_storage().data_ptr()
    out, bias = torch.empty_like(fields), torch.empty(J.shape[0], dtype=J.dtype)
    own.fields(J, bias, out)
    assert torch.equal(fields, out) and not fields.isnan().any()
    small = MarkedPixels.of(images, constant, J.shape[0], KERNEL, free=torch.empty(40 * J.shape[0], dtype=J.dtype))
    assert small.weights_storage.numel() == (40 + 1) * J.shape[0] + KERNEL.room(J.dtype)  # too small: its own
    energies, grads = analytic_forces(state, images, labels, out=borrowed)
    ref_energies, ref_grads = autograd_forces(state, images, labels)
    torch.testing.assert_close(energies, ref_energies, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


@needs_kernel
def test_float32_marked_forces_are_the_dense_ones_to_float32_round_off(monkeypatch):
    """The two paths sum in other orders: relative differences of a few float32 ulp (1e-7) times
    the square root of the ~100 terms per sum; 2e-5 of the largest force leaves room, and no bit
    pattern need agree."""
    images = sparse_images(60, 40, "+/-1", dtype=torch.float32)
    state, labels = state_for(images, replicas=2, width=6)
    marked = analytic_forces(state, images, labels, out=ForceBuffers(state, images, labels))
    monkeypatch.setattr(hamiltonian, "verified_marked_kernel", lambda: None)
    dense = analytic_forces(state, images, labels, out=ForceBuffers(state, images, labels))
    torch.testing.assert_close(marked[0], dense[0], rtol=2e-5, atol=0)
    for name, a, b in zip(TdlmState._fields, marked[1], dense[1]):
        torch.testing.assert_close(a, b, rtol=0, atol=2e-5 * float(b.abs().max()), msg=name)


@pytest.mark.parametrize("case", ["dense ink", "three values", "no kernel", "all constant"])
def test_the_gemms_run_where_the_marks_do_not_pay_or_cannot_be_used(case, monkeypatch):
    images = sparse_images(30, 20, "+/-1")
    if case == "dense ink":
        images = torch.where(torch.rand(30, 20, generator=torch.Generator().manual_seed(0)) < 0.5, 1.0, -1.0).double()
        assert marked_pixels.MAX_MARKED_SHARE < 0.45
    elif case == "three values":
        images[0, 10] = 0.5
    elif case == "no kernel":
        monkeypatch.setattr(hamiltonian, "verified_marked_kernel", lambda: None)
    else:
        images[:] = images[:1]
    state, labels = state_for(images)
    buffers = ForceBuffers(state, images, labels)
    assert buffers.marked is None
    e, g = analytic_forces(state, images, labels, out=buffers)
    e_auto, g_auto = autograd_forces(state, images, labels)
    torch.testing.assert_close(g.J_in, g_auto.J_in, rtol=1e-12, atol=1e-13)


@needs_kernel
def test_the_benchmark_machine_uses_the_marks_and_counts_their_lists_as_image_data():
    machine = bench.make_machine(bench.parse_args("--M 50 --N 3 --L 3 --replicas 2".split()))
    optimizer = machine.make_optimizer()
    machine.integrate(2, optimizer)
    buffers = machine._force_workspace(machine.state)
    assert buffers.marked is not None and "marked-pixel gathers" in bench.first_layer_form(machine)
    held = bench._held_by_kind(machine, optimizer)
    names = {id(t) for t in held["image copy"]}
    assert all(id(t) in names for t in buffers.marked.list_tensors())
    assert bench.force_product_flops(machine) == (bench.matmul_flops(50, 3, 3, 2, n_input=0)
                                                  + 2 * buffers.marked.marks * 2 * 3)


@needs_kernel
def test_a_tdlm_run_on_the_marks_is_reproducible_bit_for_bit():
    def run():
        torch.manual_seed(0)
        machine = bench.make_machine(bench.parse_args("--M 40 --N 4 --L 4 --replicas 2".split()))
        optimizer = machine.make_optimizer(generator=torch.Generator().manual_seed(2))
        machine.integrate(30, optimizer)
        assert machine._force_buffers.marked is not None
        return [p.detach().clone() for p in machine.parameters()]

    for a, b in zip(run(), run()):
        assert torch.equal(a, b)


def test_marked_pixels_are_not_built_for_cuda_or_other_dtypes():
    images = sparse_images(10, 12, "+/-1")
    constant = (images == images[:1]).all(dim=0)
    assert MarkedPixels.of(images.to(torch.float16), constant, 4, KERNEL) is None
    assert MarkedPixels.of(images, constant, 4, None) is None


@needs_kernel
def test_a_run_records_its_first_layer_path_and_a_resume_on_another_path_warns(tiny_config, tmp_path, monkeypatch):
    from tdlm_lightning.run import build_run, execute

    execute(build_run(tiny_config("t_max=0.5", "checkpoint.every_steps=0"), tmp_path / "run"))
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["first_layer_path"] == "marked-pixel gathers" and info["noise_stream"] == "philox"
    checkpoint = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert checkpoint["tdlm"]["first_layer_path"] == "marked-pixel gathers"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        execute(build_run(tiny_config("t_max=0.75", "checkpoint.every_steps=0", "ckpt_path=last"), tmp_path / "run"))
    assert not [w for w in caught if "first layer's products" in str(w.message)]  # the same path: silent
    monkeypatch.setattr(hamiltonian, "verified_marked_kernel", lambda: None)  # as without a compiler
    with pytest.warns(UserWarning, match="integrated with marked-pixel gathers .* this run uses GEMMs over the varying"):
        resumed = build_run(tiny_config("t_max=1.0", "checkpoint.every_steps=0", "ckpt_path=last"), tmp_path / "run")
        execute(resumed)
    assert resumed.machine.md_step == 100
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["first_layer_path"] == "GEMMs over the varying pixels"
    assert info["noise_stream"] == "philox"  # the saved stream goes on


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_any_thread_count_gives_the_same_bits(dtype):
    g = torch.Generator().manual_seed(5)
    images = torch.where(torch.rand(203, 50, generator=g) < 0.2, 1.0, 0.0).to(dtype)
    constant = torch.zeros(50, dtype=torch.bool)
    marked = MarkedPixels.of(images, constant, 24, KERNEL)
    J = torch.randn(24, 50, generator=g, dtype=dtype)
    marked.weights_t.copy_(J.T)
    outs = []
    for threads in (1, 2, 3, 7):
        out = torch.empty(203, 24, dtype=dtype)
        KERNEL(marked.by_image, marked.weights_t, torch.zeros(24, dtype=dtype), marked.scale, out, threads=threads)
        outs.append(out)
    assert all(torch.equal(outs[0], out) for out in outs[1:])

"""The compiled force tail gives the eager kernels' forces bit for bit, or is not used."""

from __future__ import annotations

import pytest
import torch

from tdlm_lightning import force_tail, hamiltonian, native
from tdlm_lightning.hamiltonian import ForceBuffers, analytic_forces

needs_tail_kernel = pytest.mark.skipif(
    force_tail.verified_tail_kernel() is None,
    reason="compiled force tail unavailable: "
    + (native.problem(force_tail.SOURCE) or "" if native.enabled() else "turned off by TDLM_NATIVE"))


def _forces(make_state, dtype, monkeypatch, compiled: bool, zero_layer: bool = False):
    state, images, labels = make_state(depth=5, replicas=3, n_train=13, width=7, n_input=11, dtype=dtype, seed=4)
    if zero_layer:  # layer 2 satisfied exactly: E_2 = 0, the subgradient 0
        with torch.no_grad():
            state.S[1].copy_(torch.tanh(state.S[0] @ state.J_mid[0].transpose(1, 2)))
    if not compiled:
        monkeypatch.setattr(force_tail, "verified_tail_kernel", lambda: None)
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", lambda: None)  # the tail's layers run eagerly
    energies, grads = analytic_forces(state, images, labels, out=ForceBuffers(state, images, labels))
    monkeypatch.undo()
    return energies, [g.clone() for g in grads]


class _Counted:
    """The verified kernel, recording whether each call's tanh was contiguous."""

    def __init__(self, kernel: force_tail.TailKernel) -> None:
        self.kernel, self.calls = kernel, []

    def accepts(self, *tensors) -> bool:
        return self.kernel.accepts(*tensors)

    def __call__(self, r, th, inverse) -> None:
        self.calls.append(th.is_contiguous())
        self.kernel(r, th, inverse)


@needs_tail_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("zero_layer", [False, True])
def test_forces_are_the_same_bit_for_bit_with_the_compiled_tail_and_without(make_state, monkeypatch, dtype,
                                                                            zero_layer):
    eager = _forces(make_state, dtype, monkeypatch, compiled=False, zero_layer=zero_layer)
    counted = _Counted(force_tail.verified_tail_kernel())
    monkeypatch.setattr(force_tail, "verified_tail_kernel", lambda: counted)
    compiled = _forces(make_state, dtype, monkeypatch, compiled=True, zero_layer=zero_layer)
    assert sorted(counted.calls) == [False, True, True]  # layer 1's strided tanh, hidden layers, layer L
    assert torch.equal(eager[0], compiled[0])
    for a, b in zip(eager[1], compiled[1]):
        assert torch.equal(a, b)
    if zero_layer:
        assert eager[0][:, 1].abs().max() < 1e-6


@needs_tail_kernel
def test_the_load_time_check_catches_a_tail_that_rounds_differently():
    kernel = force_tail.verified_tail_kernel()
    assert force_tail.tail_kernel_mismatch(kernel) is None

    class Unfused:  # (th*th rounded) - 1: one rounding more than torch's addcmul
        path = kernel.path

        def __call__(self, r, th, inverse):
            r.mul_(inverse.view(-1, 1, 1))
            th.copy_((th * th - 1) * r)

    assert force_tail.tail_kernel_mismatch(Unfused()) is not None


def test_with_native_kernels_off_the_eager_tail_runs(monkeypatch):
    force_tail.verified_tail_kernel()  # whatever an earlier call cached
    monkeypatch.setenv("TDLM_NATIVE", "0")
    assert force_tail.verified_tail_kernel() is None

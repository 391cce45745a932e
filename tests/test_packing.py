"""Parameters packed in one flat buffer get one update call with the numbers of the per-tensor loop."""

from __future__ import annotations

import copy
from unittest import mock

import pytest
import torch

from conftest import needs_native
from simulations import small_simulation
from tdlm_lightning.md import LangevinOptimizer, functional, langevin
from tdlm_lightning.md.packing import FlatSpans, pack, span


def covered(opt: LangevinOptimizer) -> list[int]:
    """One step of ``opt``: how many tensors each of its update calls (`functional.step`) covers."""
    real, sizes = functional.step, []

    def counting(hyper, xs, *args, **kwargs):
        sizes.append(len(xs))
        return real(hyper, xs, *args, **kwargs)

    with mock.patch.object(functional, "step", counting):
        opt.step()
    return sizes


def _params(packed: bool) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(0)
    values = [torch.rand(shape, generator=g) * 2 - 1 for shape in ((30, 20), (7,), (5, 4, 3))]
    if packed:
        values = pack(values)
    return [torch.nn.Parameter(v) for v in values]


def _run(packed: bool, fused_step: bool, noise: str):
    """40 steps near the walls; the tensors the update call covers (3 loose, or 1 span)."""
    params = _params(packed)
    opt = LangevinOptimizer(params, dt=0.1, temperature=0.05, friction=1.0, bounds=(-1.0, 1.0),
                            generator=torch.Generator().manual_seed(1), fused=fused_step, noise=noise)
    grads = pack([torch.empty_like(p) for p in params]) if packed else [torch.empty_like(p) for p in params]
    for step in range(40):
        for p, g in zip(params, grads):
            torch.mul(p.detach(), -2.0, out=g)  # U = -x^2 pushes walkers onto the walls
            p.grad = g
        calls = covered(opt) if step == 39 else opt.step()
    (tensors,) = calls
    return params, opt, tensors


@pytest.mark.parametrize(("fused_step", "noise"), [(False, "torch"), pytest.param(True, "torch", marks=needs_native),
                                                   pytest.param(True, "philox", marks=needs_native),
                                                   pytest.param(False, "philox", marks=needs_native)])
def test_packed_parameters_take_the_flat_path_with_the_same_numbers(fused_step, noise):
    loose, loose_opt, loose_calls = _run(False, fused_step, noise)
    packed, packed_opt, packed_calls = _run(True, fused_step, noise)
    assert loose_calls == 3 and packed_calls == 1  # three tensors, or one flat span
    for p, q in zip(loose, packed):
        assert torch.equal(p.detach(), q.detach())
        assert torch.equal(loose_opt.state[p]["velocity"], packed_opt.state[q]["velocity"])
    assert max(p.detach().abs().max() for p in packed) < 1


def test_spans_need_one_storage_in_order_without_gaps():
    flat = torch.arange(10.0)
    a, b, c = flat[:3], flat[3:7], flat[7:]
    spans = FlatSpans()
    assert torch.equal(spans([a, b, c]), flat) and spans([a, b, c]).data_ptr() == flat.data_ptr()
    assert spans([b, a]) is None                    # out of order
    assert spans([a, flat[4:7]]) is None            # a gap
    assert spans([flat.view(2, 5).T]) is None       # non-contiguous
    assert span([a, torch.arange(3.0, 7.0)]) is None  # another storage
    assert span([a, b.double()]) is None            # another dtype


@pytest.mark.parametrize("noise", ["torch", pytest.param("philox", marks=needs_native)])
def test_a_frozen_parameter_splits_the_span_with_the_numbers_of_the_loose_layout(noise):
    runs = []
    for packed, frozen in ((True, True), (False, True), (True, False)):
        params = _params(packed)
        opt = LangevinOptimizer(params, dt=0.1, temperature=0.05, friction=1.0, fused=False, noise=noise,
                                generator=torch.Generator().manual_seed(1))
        zeros = [torch.zeros_like(p) for p in params]
        for p, g in zip(params, pack(zeros) if packed else zeros):
            p.grad = g
        if frozen:
            params[1].grad = None
        assert covered(opt) == [2 if frozen else 1]
        runs.append([opt.state[p]["velocity"].clone() for p in params])
    assert all(torch.equal(a, b) for a, b in zip(runs[0], runs[1]))
    if noise == "philox":  # tensor i's values start at its place among all parameters: freezing one changes
        assert torch.equal(runs[0][0], runs[2][0]) and torch.equal(runs[0][2], runs[2][2])  # no other's noise


@pytest.mark.parametrize("fused_step", [False, pytest.param(True, marks=needs_native)])
def test_a_prepared_step_is_redone_whenever_groups_or_tensors_change(monkeypatch, fused_step):
    """Steps that reuse their validated plan match steps that plan afresh, through every change
    that a cached plan must notice (a stale one would update the old storage or use old values)."""

    def run(cached: bool):
        if not cached:
            monkeypatch.setattr(langevin, "layout_key", lambda groups, state: None)
        torch.manual_seed(3)
        a, b = (torch.nn.Parameter(t) for t in pack([torch.rand(30) * 2 - 1, torch.rand(4, 5) * 2 - 1]))
        opt = LangevinOptimizer([a, b], dt=0.1, temperature=0.3, friction=1.0, bounds=(-1.0, 1.0),
                                fused=fused_step)
        a.grad, b.grad = pack([torch.empty_like(a), torch.empty_like(b)])  # one span, as the machine's forces

        def steps(n, params=(a, b)):
            for _ in range(n):
                for p in params:  # gradients in place, as the machine's force buffers are
                    if p.grad is None or p.grad.shape != p.shape:
                        p.grad = torch.empty_like(p)
                    torch.mul(p.detach(), 2.0, out=p.grad)
                opt.step()

        steps(3)
        opt.param_groups[0]["dt"] = 0.05            # a scheduler changes a value
        steps(2)
        snapshot = copy.deepcopy(opt.state_dict())  # (same group values: only the velocities change)
        a.data = a.data.clone()                     # new storage: a and b are no longer one span
        steps(2)
        opt.load_state_dict(snapshot)               # velocities replaced by the checkpoint's
        steps(2)
        b.grad = None                               # b frozen
        steps(2, params=(a,))
        b.data = b.data.reshape(5, 4).clone()
        opt.resample_velocities()                   # new velocities of a new shape
        steps(2)
        monkeypatch.undo()
        return [p.detach().clone() for p in (a, b)] + [opt.state[p]["velocity"].clone() for p in (a, b)]

    for x, y in zip(run(cached=True), run(cached=False)):
        assert torch.equal(x, y)


def test_the_simulation_keeps_its_state_packed_through_spawns_and_conversions():
    simulation = small_simulation(n_train=12, width=3, n_samples=2, dt=1e-2, temperature=1e-3, friction=1.0,
                                  t_max=1e-2)
    before = [p.detach().clone() for p in simulation.state]

    def packed() -> bool:
        return span([p.data for p in simulation.state]) is not None

    assert packed()
    simulation.make_optimizer()
    simulation.spawn_replicas(3)
    assert packed() and simulation.n_total == 6
    assert torch.equal(simulation.state.J_in[3:6], before[1][1].expand(3, -1, -1))  # sample 1's copies
    simulation.to(torch.float64)
    assert packed() and simulation.state.S.dtype == torch.float64
    optimizer = simulation.make_optimizer()  # of the converted state
    simulation.advance(2)
    assert span([p.grad for p in simulation.state]) is not None
    assert span(list(simulation.velocities())) is not None
    assert covered(optimizer) == [1]  # one call over the whole state

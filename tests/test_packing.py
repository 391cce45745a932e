"""Parameters packed in one flat buffer get one-kernel updates with the numbers of the per-tensor loop."""

from __future__ import annotations

import pytest
import torch

from conftest import needs_fused_step
from tdlm_lightning import bench
from tdlm_lightning.optim import LangevinOptimizer
from tdlm_lightning.optim.packing import FlatSpans, pack, span


def _params(packed: bool) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(0)
    values = [torch.rand(shape, generator=g) * 2 - 1 for shape in ((30, 20), (7,), (5, 4, 3))]
    if packed:
        values = pack(values)
    return [torch.nn.Parameter(v) for v in values]


def _run(packed: bool, fused_step: bool):
    """40 steps near the walls; the number of tensors each update call covers (3 loose, 1 span)."""
    params = _params(packed)
    opt = LangevinOptimizer(params, dt=0.1, temperature=0.05, friction=1.0, bounds=(-1.0, 1.0),
                            generator=torch.Generator().manual_seed(1), fused_step=fused_step)
    grads = pack([torch.empty_like(p) for p in params]) if packed else [torch.empty_like(p) for p in params]
    for _ in range(40):
        for p, g in zip(params, grads):
            torch.mul(p.detach(), -2.0, out=g)  # U = -x^2 pushes walkers onto the walls
            p.grad = g
        opt.step()
    prepared = opt._prepared
    calls = len(prepared.fused_calls) if fused_step else len(prepared.eager_calls[0][2])
    assert not (prepared.eager_calls if fused_step else prepared.fused_calls)
    return params, opt, calls


@pytest.mark.parametrize("fused_step", [False, pytest.param(True, marks=needs_fused_step)])
def test_packed_parameters_take_the_flat_path_with_the_same_numbers(fused_step):
    loose, loose_opt, loose_calls = _run(False, fused_step)
    packed, packed_opt, packed_calls = _run(True, fused_step)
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
    assert spans([flat.view(2, 5).T]) is None or flat.view(2, 5).T.is_contiguous()  # non-contiguous
    assert span([a, torch.arange(3.0, 7.0)]) is None  # another storage
    assert span([a, b.double()]) is None            # another dtype


def test_the_machine_keeps_its_state_packed_through_spawns_and_conversions():
    machine = bench.make_machine(bench.parse_args("--M 12 --N 3 --L 4 --replicas 2".split()))
    before = [p.detach().clone() for p in machine.parameters()]

    def packed() -> bool:
        return span([p.data for p in machine.parameters()]) is not None

    assert packed()
    machine.spawn_replicas(3)
    assert packed() and machine.n_total == 6
    assert torch.equal(machine.J_in[3:6], before[1][1].expand(3, -1, -1))  # sample 1's copies
    machine.double()
    assert packed() and machine.S.dtype == torch.float64
    opt = machine.make_optimizer()
    machine.integrate(2, opt)
    assert span([p.grad for p in machine.parameters()]) is not None
    assert span([opt.state[p]["velocity"] for p in machine.parameters()]) is not None

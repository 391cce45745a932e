"""The CPU reference of the GPU check (benchmarks/gpu_reference.pt): still what the native kernels
give, and what the Triton kernels give, in Triton's interpreter and compiled on a CUDA device.

The file holds one Langevin step in every mode (scheme, walls, noise, dtype) on probe inputs with
NaN, infinities, subnormals and positions on and beyond the walls, and the philox fill at
counters past 2^31 and 2^32 (benchmarks/make_gpu_reference.py writes it), so a GPU machine checks
its kernels against the CPU's numbers with no C++ build.
"""

from __future__ import annotations

import make_gpu_reference as reference
import pytest
import torch
from conftest import TRITON_DEVICE, needs_native, needs_triton, rerun_in_interpreter, reruns_in_interpreter
from test_fused_step import _same

from tdlm_lightning.kernels import triton_support

SAVED = reference.load()
INTERPRETED = triton_support.interpreted()


@reruns_in_interpreter
def test_the_triton_kernels_give_the_reference_in_the_interpreter():
    rerun_in_interpreter(__file__)


@needs_native
@pytest.mark.skipif(INTERPRETED, reason="the reference comes from the native kernels")
def test_the_file_is_what_the_native_kernels_give():
    fresh = reference.reference()
    assert len(fresh["steps"]) == len(SAVED["steps"]) and len(fresh["fills"]) == len(SAVED["fills"])
    for name, probe in fresh["probes"].items():
        assert all(_same(probe[k], SAVED["probes"][name][k]) for k in ("x", "v", "grad"))
    for new, old in zip(fresh["steps"], SAVED["steps"]):
        assert (new["dtype"], new["mode"], new["kwargs"]) == (old["dtype"], old["mode"], old["kwargs"])
        assert _same(new["x"], old["x"]) and _same(new["v"], old["v"]), new["kwargs"]
    for new, old in zip(fresh["fills"], SAVED["fills"]):
        assert torch.equal(new["out"], old["out"]), {k: new[k] for k in ("dtype", "n", "first", "counter")}


def test_the_reference_covers_every_mode_and_the_edge_values():
    seen = {(c["dtype"], c["kwargs"]["scheme"], c["kwargs"]["bounds"], c["mode"]) for c in SAVED["steps"]}
    assert len(seen) == 2 * 2 * len(reference.BOXES) * len(reference.MODES)
    counters = {c["kwargs"]["philox"][2] for c in SAVED["steps"] if c["mode"] == "philox"}
    assert min(counters) >= 2**31 and max(counters) > 2**32
    fills = SAVED["fills"]
    assert any(f["counter"] >= 2**32 for f in fills) and any(f["first"] % 64 for f in fills)
    for dtype, probe in SAVED["probes"].items():
        x, v, grad = probe["x"], probe["v"], probe["grad"]
        everything = torch.cat([x, v, grad])
        assert everything.isnan().any() and everything.isposinf().any() and everything.isneginf().any()
        tiny = torch.finfo(x.dtype).tiny
        assert ((everything != 0) & (everything.abs() < tiny)).any(), f"no subnormal in the {dtype} probe"
        assert (x == 1).any() and (x == -1).any() and (x.abs() > 3).any()


def _close_in_the_interpreter(got: torch.Tensor, want: torch.Tensor, moderate: torch.Tensor) -> bool:
    """float64 under the interpreter: its fma is a product and a sum (one extra rounding, 1.1e-16
    relative), which a fold at the walls divides by 2w and multiplies back; 1e-13 bounds that on
    the elements whose speed is moderate (|v| <= 300: a fast one keeps few bits through a fold)."""
    same_nan = torch.equal(got.isnan(), want.isnan())
    return same_nan and torch.allclose(got[moderate], want[moderate], rtol=1e-13, atol=1e-13, equal_nan=True)


def _case_name(case: dict) -> str:
    kwargs = case["kwargs"]
    box = "no walls" if kwargs["bounds"] is None else "walls {:g},{:g}".format(*kwargs["bounds"])
    counter = f" counter {kwargs['philox'][2]:#x}" if kwargs["philox"] else ""
    return f"{case['dtype']} {kwargs['scheme']} {box} {case['mode']}{counter}"


@needs_triton
@pytest.mark.parametrize("index", range(len(SAVED["steps"])), ids=[_case_name(c) for c in SAVED["steps"]])
def test_the_triton_step_gives_the_reference(index):
    """Bit for bit (on a GPU also in float64: its fma rounds once)."""
    case = SAVED["steps"][index]
    probe = SAVED["probes"][case["dtype"]]
    x, v, grad = (probe[k].to(TRITON_DEVICE) for k in ("x", "v", "grad"))
    x, v = x.clone(), v.clone()
    reference.run_step(case, x, v, grad)
    x, v = x.cpu(), v.cpu()
    if INTERPRETED and case["dtype"] == "float64":
        moderate = probe["v"].abs() <= 3e2
        assert _close_in_the_interpreter(x, case["x"], moderate) and _close_in_the_interpreter(v, case["v"], moderate)
    else:
        assert _same(x, case["x"]) and _same(v, case["v"]), case["kwargs"]


@needs_triton
def test_the_triton_fill_is_the_reference_stream():
    for fill in SAVED["fills"]:
        out = reference.run_fill(fill, TRITON_DEVICE).cpu()
        assert torch.equal(out, fill["out"]), {k: fill[k] for k in ("dtype", "n", "first", "counter")}

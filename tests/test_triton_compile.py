"""Every Triton kernel variant the package launches compiles for real GPUs (sm_80, sm_90) on this
CPU, without register spills at the tiles the backend chooses.

Triton's interpreter, which runs the other Triton tests, accepts code the compiler rejects, so
this runs the compiler (`tdlm_lightning.kernels.triton_compile`). A full compile takes minutes on
two cores; reports of an unchanged variant come from the package's compile record, keyed by the
hash of everything its code depends on, and every variant whose key is not there is compiled
here, so a changed kernel is always compiled again.
"""

from __future__ import annotations

import importlib.util

import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is not installed")


def test_every_variant_compiles_without_spills_for_sm80_and_sm90():
    from tdlm_lightning.kernels import triton_compile

    reports = triton_compile.reports()
    names = {r.name for r in reports}
    assert any(n.startswith("langevin_step") for n in names) and any(n.startswith("layer_forces+step") for n in names)
    assert {r.arch for r in reports} == {80, 90}
    failed = [f"{r.name} sm_{r.arch}: {r.error or f'{r.spill_bytes} bytes spilled'}" for r in reports if not r.ok]
    assert not failed, "\n".join(failed)
    assert all(0 < r.registers <= 255 for r in reports)


def test_a_kernel_the_compiler_rejects_is_reported():
    """The interpreter runs this kernel; the compiler refuses its non-constexpr static_range bound."""
    import triton
    import triton.language as tl

    from tdlm_lightning.kernels import triton_compile

    @triton.jit
    def bad(x_ptr, n, H: tl.constexpr):
        layers = H + n  # a run-time value
        for i in tl.static_range(0, layers):
            tl.store(x_ptr + i, 1.0)

    report = triton_compile.compile_variant(("bad", bad, {"x_ptr": "*fp32", "n": "i32"}, {"H": 2}, {}), 90)
    assert not report.ok and "static_range" in report.error


def test_a_changed_kernel_is_compiled_again(tmp_path):
    """A record entry under another key is not taken for a variant (the key covers the source)."""
    import json

    from tdlm_lightning.kernels import triton_compile

    variant = triton_compile.variants("philox_normal float32")[0]
    stale = {"0" * 64: {"name": variant[0], "arch": 90, "registers": 1}}
    record = tmp_path / "record.json"
    record.write_text(json.dumps(stale))
    (report,) = triton_compile.reports(archs=(90,), only="philox_normal float32", record=record)
    assert report.ok and report.registers > 1 and report.seconds > 0

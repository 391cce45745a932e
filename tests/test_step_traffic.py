"""The GPU step model (benchmarks/step_traffic.py, aten_traffic.py) counts what the shapes and the ops imply."""

from __future__ import annotations

import importlib.util

import aten_traffic
import pytest
import step_traffic as model
import torch


def _by_key(kernels):
    return {k.key: k for k in kernels}


def test_the_fused_kernels_move_the_bytes_of_their_tensors():
    # R = 2 replicas, N = 16 (no padding), M = 128 (two blocks of 64 images), L = 3: two hidden layers,
    # one middle weight matrix. Elements: S 2*2*16*128 = 8192, one layer of fields 4096,
    # J_1 2*16*784 = 25088, J_mid 2*16*16 = 512 and J_out 2*2*16 = 64; labels 2*128; 1/E 2*3.
    kernels = _by_key(model.fused_kernels(2, N=16, M=128, L=3, first_layer="split"))
    state = 4 * (8192 + 25088 + 512 + 64)
    assert model.state_bytes(2, N=16, M=128, L=3) == state
    # pass 2 reads the fields, S and v_S, the upper J's, labels and 1/E; writes S, v_S, d_1 and
    # each block's 16 x 16 dE/dJ tile of both upper layers.
    k4 = kernels["K4"]
    assert k4.read == 4 * (4096 + 2 * 8192 + 576 + 256 + 6)
    assert k4.written == 4 * (2 * 8192 + 4096) + 4 * 2 * 2 * 2 * 256
    assert kernels["K2"].read == 4 * (4096 + 8192 + 576 + 256) and kernels["K2"].written == 4 * 2 * 3 * 2
    # the J update reads x, v, dE/dx and writes x, v of the 25664 weights, once each
    assert kernels["K7"].bytes == 5 * 4 * 25664
    # the split GEMMs read float32 J_1 (or d_1) and the images as bf16 (+/-1 exactly)
    assert kernels["K1"].read == 4 * 25088 + 2 * 128 * 784 and kernels["K1"].written == 4 * 4096
    assert kernels["K5"].read == 4 * 4096 + 2 * 128 * 784 and kernels["K5"].written == 4 * 25088


def test_the_fused_kernels_count_padded_dots_and_the_first_layers_products():
    # N = 10 is padded to 16 rows, M = 200 images to four blocks of 64 columns.
    kernels = {p: _by_key(model.fused_kernels(1, N=10, M=200, L=4, first_layer=p)) for p in model.FIRST_LAYER}
    lanes = 16 * 256
    k = kernels["split"]
    assert k["K2"].fma == 3 * 16 * lanes            # J S of three upper layers
    assert k["K4"].fma == 3 * 3 * 16 * lanes        # J S, J^T d and d S^T of each
    assert kernels["fp32"]["K1"].fma == 10 * 200 * 784 and kernels["fp32"]["K1"].tensor_flops == 0
    assert kernels["tf32"]["K5"].tensor_flops == 2 * 10 * 200 * 784
    assert k["K1"].tensor_flops == 3 * 2 * 10 * 200 * 784 and k["K1"].tensor == "bf16"
    assert model.fused_kernels(1, N=10, M=200, L=4, gemm_pixels=392)[0].tensor_flops == k["K1"].tensor_flops / 2
    # the step's launches: K1, K2, four for E and 1/E, K4, K5, three for dE/dJ, K7, K8
    assert sum(kernel.launches for kernel in k.values()) == 13


def test_a_kernel_takes_its_slowest_limit():
    gpu, host = model.H100, model.Host()
    assert gpu.bandwidth == pytest.approx(3.0e12)
    cases = [(dict(read=2e9, written=1e9), "bytes"),                  # 3 GB at 3 TB/s
             (dict(read=0, written=0, fma=33.5e9), "issue"),          # 67 TFLOP/s = 33.5e12 FMAs/s
             (dict(read=0, written=0, int_ops=16.75e9), "int32"),     # half the fp32 lanes
             (dict(read=0, written=0, tensor_flops=0.99e12, tensor="bf16"), "tensor")]
    for work, bound in cases:
        seconds, limit = model.Kernel("K", "k", **work).time(gpu, host)
        assert limit == bound and seconds == pytest.approx(1e-3)
    assert model.Kernel("K", "tiny", 8, 8, launches=3).time(gpu, host) == (pytest.approx(6e-6), "launch")


def test_the_host_binds_a_small_step_until_it_is_graphed():
    host = model.Host(launch=5e-6, graph_replay=10e-6, graph_steps=100, kernel_floor=2e-6)
    kernels = model.fused_kernels(1, N=4, M=64, L=3)
    device = model.gpu_time(kernels, model.H100, host)
    assert device < 13 * 5e-6
    assert model.step_time(kernels, model.H100, host, graphed=False) == pytest.approx(13 * 5e-6)
    assert model.step_time(kernels, model.H100, host, graphed=True) == pytest.approx(device)


def test_the_eager_counter_reads_and_writes_what_an_op_touches():
    a, b, c, d = torch.ones(1000), torch.ones(1000), torch.ones(8, 16), torch.ones(16, 4)
    out = torch.empty(8, 4)
    with aten_traffic.TrafficCounter() as counter:
        torch.add(a, b)             # reads two, writes one
        a.add_(b)                   # reads a and b, writes a
        torch.mm(c, d, out=out)     # writes out without reading it
        torch.empty_like(a)         # an allocation: no kernel
        a.view(10, 100)             # a view: no kernel
        b.copy_(a)                  # reads a, writes b
    add, add_, mm, copy = counter.ops
    assert (add.read, add.written, add_.read, add_.written) == (8000, 4000, 8000, 4000)
    assert (mm.read, mm.written, mm.fma) == (4 * (128 + 64), 4 * 32, 8 * 4 * 16)
    assert (copy.read, copy.written) == (4000, 4000)


def test_the_projection_splits_the_replicas_over_the_devices(capsys):
    result = model.main("--M 64 --N 4 --L 3 --replicas 8 --launch-us 5 --graph-steps 100".split())
    host = result["host"]
    for gpu in result["gpus"]:
        for devices in (1, 2, 4):
            one = model.fused_kernels(8 // devices, N=4, M=64, L=3, first_layer="split")
            expected = 5e7 * model.step_time(one, gpu, host, graphed=True) / 3600
            assert result["hours"][gpu.name, devices, "fused split"][1] == pytest.approx(expected)
    # the eager path moves x, v and the force in and x, v out at the least, and launches more
    state = result["state_bytes"]
    assert sum(k.bytes for k in result["eager"]) > sum(k.bytes for k in result["fused"]) > 5 * state
    assert result["launches"]["eager"] > result["launches"]["fused"] == 13
    out = capsys.readouterr().out
    assert "Fig. 3 projection" in out and "target <= 3 h on 1 x H100 SXM" in out and "K4 layer_forces_step_" in out


def test_the_model_knows_the_gpu_from_its_name():
    assert model.gpu_named("NVIDIA H100 80GB HBM3") is model.H100
    assert model.gpu_named("NVIDIA H200") is model.H200
    assert model.gpu_named("NVIDIA H100 PCIe") is None and model.gpu_named("NVIDIA A100-SXM4-80GB") is None


def test_bad_flags_are_named_before_any_work(capsys):
    for argv, named in ((["--replicas", "6"], "--replicas must be divisible by 4"), (["--L", "2"], "--L must be")):
        with pytest.raises(SystemExit):
            model.main(argv)
        assert named in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is not installed")
def test_the_modeled_tile_is_the_one_the_kernels_launch():
    from tdlm_lightning.kernels import triton_forces

    assert triton_forces.tile(10, torch.float32)[0] == model.BLOCK_IMAGES
    assert triton_forces.padded_width(10) == model.padded_width(10) == 16


def test_the_compiled_count_takes_the_main_path_and_divides_by_the_lanes():
    import kernel_instructions

    sass = "\n".join(["        /*0000*/                   LDC R1, c[0x0][0x28] ;",
                      "        /*0010*/                   FFMA R2, R3, R4, R5 ;",
                      "        /*0020*/              @!P0 FFMA R2, R3, R4, R2 ;",
                      "        /*0030*/                   EXIT ;",
                      "        /*0040*/                   FADD R6, R6, R7 ;",  # a slow path after the last EXIT
                      "        /*0050*/                   RET.REL.NODEC R20 0x0 ;"])
    assert kernel_instructions.main_path(sass) == {"LDC": 1, "FFMA": 2, "EXIT": 1}
    # a [16, 64] tile over 4 warps: 8 lanes a thread; 16 groups of 64 stream values: 8 too
    assert kernel_instructions.lanes_per_thread({"NP": 16, "BM": 64}, {"num_warps": 4}) == 8
    assert kernel_instructions.lanes_per_thread({"GROUPS": 16}, {}) == 8

"""The fast paths give the physics of the plain ones, without per-step allocation; the benchmark runs."""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from tdlm_lightning import bench, hamiltonian, native, upper_layers
from tdlm_lightning import machine as machine_module
from tdlm_lightning.hamiltonian import ForceBuffers, analytic_forces, autograd_forces, layer_energies
from tdlm_lightning.marked_pixels import verified_marked_kernel
from tdlm_lightning.optim import LangevinOptimizer, langevin, noise, philox, reflect_

ROOT = Path(__file__).resolve().parents[1]


def test_buffered_forces_are_bit_identical_to_fresh_ones_and_reuse_their_memory(make_state):
    state, images, labels = make_state(depth=5, replicas=3, n_train=7, width=4, n_input=9, dtype=torch.float32)
    buffers = ForceBuffers(state, images, labels)
    pointers = [g.data_ptr() for g in buffers.grads]
    e_fresh, g_fresh = analytic_forces(state, images, labels)
    for _ in range(2):  # the second call reuses dirty buffers: nothing may leak from the first
        e_buf, g_buf = analytic_forces(state, images, labels, out=buffers)
        assert torch.equal(e_buf, e_fresh)
        assert all(torch.equal(a, b) for a, b in zip(g_buf, g_fresh))
    assert [g.data_ptr() for g in g_buf] == pointers


def test_box_check_skip_is_bit_identical_to_the_sync_free_fold(monkeypatch):
    # The CPU eager path skips the fold when every coordinate is inside; the capturable (CUDA)
    # path always folds, in passes of BRANCH_FREE_FOLD_CHUNK elements (here also 300: ragged).
    # Folding leaves interior values bit-for-bit unchanged, so the trajectories must be equal.
    # kT = 0.05 with dt = 0.1 makes ~1% of the walkers hit a wall each step (both branches run).
    trajectories, held = [], []
    for capturable, chunk in ((False, None), (True, langevin.BRANCH_FREE_FOLD_CHUNK), (True, 300)):
        monkeypatch.setattr(langevin, "BRANCH_FREE_FOLD_CHUNK", chunk or langevin.BRANCH_FREE_FOLD_CHUNK)
        x = torch.nn.Parameter(torch.rand(2000, generator=torch.Generator().manual_seed(0)) * 2 - 1)
        opt = LangevinOptimizer([x], dt=0.1, temperature=0.05, friction=1.0, bounds=(-1.0, 1.0),
                                generator=torch.Generator().manual_seed(1), fused_step=False,
                                prefetch_noise=False, capturable=capturable, noise="torch")
        for _ in range(50):
            x.grad = -2.0 * x.detach()  # U = -x^2 pushes walkers onto the walls
            opt.step()
        trajectories.append((x.detach().clone(), opt.state[x]["velocity"].clone()))
        held.append(sum(t.numel() for work in opt._flat_work.values() for t in work))
    (x1, v1), *others = trajectories
    assert all(torch.equal(x1, x2) and torch.equal(v1, v2) for x2, v2 in others)
    assert x1.abs().max() < 1
    assert held == [0, 3 * 2000, 3 * 300]  # the capturable fold's scratch: the chunk, not the tensor


@pytest.mark.parametrize("chunk", [langevin.FOLD_CHUNK, 1000])
@pytest.mark.parametrize(
    "case",
    ["inside", "few rows", "leavers everywhere", "tail only", "nan", "small tensor", "far out", "on the wall"],
)
def test_cpu_box_check_is_bit_identical_to_the_full_fold(case, chunk):
    # _reflect_outside_ skips the fold when all is inside, folds only the rows of BOX_CHECK_ROW
    # elements that hold a leaver, or folds everything in chunks with the one-bounce fold.
    g = torch.Generator().manual_seed(3)
    row = langevin.BOX_CHECK_ROW
    n = (langevin.BOX_CHECK_MIN_ROWS + 6) * row + 37 if case != "small tensor" else 3000
    x = torch.rand(n, generator=g) * 1.8 - 0.9
    v = torch.randn(n, generator=g)
    where = {
        "inside": [],
        "few rows": [5, 6, 3 * row + 1, 40 * row],
        "leavers everywhere": list(range(0, n, 97)),
        "tail only": [n - 3],
        "nan": [7, 2 * row],
        "small tensor": [0, 2999],
        "far out": [11, 12],
        "on the wall": [13, 5 * row],
    }[case]
    for k, i in enumerate(where):
        x[i] = (1.0 + 0.3 * (k % 5 + 1)) * (-1) ** k  # one bounce each
    if case == "nan":
        x[where[0]] = math.nan
    if case == "far out":
        x[where] = torch.tensor([5.5, -6.5])  # three bounces each: v flips
    if case == "on the wall":
        x[where] = torch.tensor([1.0, -1.0])  # moved inside by round-off, v kept
    x_fast, v_fast, x_full, v_full = x.clone(), v.clone(), x.clone(), v.clone()
    langevin._reflect_outside_(x_fast, v_fast, -1.0, 1.0, (torch.empty(chunk), torch.empty(chunk)))
    reflect_(x_full, v_full, -1.0, 1.0)
    assert torch.equal(x_fast.nan_to_num(5.0), x_full.nan_to_num(5.0))
    assert torch.equal(v_fast.nan_to_num(5.0), v_full.nan_to_num(5.0))
    finite = x_full.isfinite()
    assert (x_full[finite].abs() < 1).all()
    flipped = 0 if case == "on the wall" else len(where) - (case == "nan")
    assert int((v_full != v).sum()) == flipped


def test_integrate_allocates_nothing_that_persists_per_step():
    machine = bench.make_machine(bench.parse_args("--M 12 --N 3 --L 4 --replicas 2".split()))
    opt = machine.make_optimizer()
    machine.integrate(3, opt)
    before = {t.data_ptr() for t in bench._held_tensors(machine, opt)}
    grads = [p.grad.data_ptr() for p in machine.parameters()]
    machine.integrate(10, opt)
    assert {t.data_ptr() for t in bench._held_tensors(machine, opt)} == before
    assert [p.grad.data_ptr() for p in machine.parameters()] == grads


@pytest.mark.parametrize("forces", [autograd_forces, analytic_forces])
def test_matmul_flop_count_matches_torch_counter(make_state, forces, monkeypatch):
    # The autograd reference forward and backward, and the analytic path with its down-terms as
    # bmm's (as for large layers; the counter does not see an in-place baddbmm_). Random images
    # have no constant pixel to split off. The compiled upper layers, whose products the counter
    # cannot see, are left out.
    monkeypatch.setattr(hamiltonian, "PRODUCTS_MIN_LAYER", 1)
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", lambda: None)
    state, images, labels = make_state(depth=5, replicas=3, n_train=7, width=4, n_input=9)
    with FlopCounterMode(display=False) as counter:
        forces(state, images, labels)
    assert counter.get_total_flops() == bench.matmul_flops(M=7, N=4, L=5, R=3, n_input=9)


def test_naive_baseline_has_the_same_energy(make_state):
    state, images, labels = make_state(depth=4, replicas=2, n_train=6, width=3, n_input=8)
    energies = layer_energies(state, images, labels).sum(dim=1)
    for a in range(2):
        naive = bench.NaiveReplica(state, a)(images, labels)
        torch.testing.assert_close(naive.detach(), energies[a], rtol=1e-12, atol=0)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_benchmark_runs_end_to_end_on_a_tiny_config(capsys):
    results = bench.main("--M 16 --N 3 --L 3 --replicas 2 --steps 4 --naive-steps 2 --threads 1".split())
    out = capsys.readouterr().out
    for key in ("a", "b", "b_cpu", "c", "c_cpu", "gflops", "matmul_gflops", "dense_gflops", "dense_matmul_gflops",
                "bytes_per_replica"):
        assert math.isfinite(results[key]) and results[key] > 0, key
    assert "(b)/(a)" in out and "(c)/(b)" in out and "replica-steps/s" in out and "main thread busy" in out
    assert "dense-equivalent" in out and "layer-1 products as" in out
    expected = "on" if native.enabled() and langevin.verified_fused_step() is not None else "off"
    stream = "philox" if philox.verified_philox() is not None else "torch"  # torch without compiled kernels
    assert f"fused CPU step: {expected}" in out and f"noise: {stream} stream" in out
    # Held memory: state + velocity + force is the floor (3 numbers per degree of freedom).
    n_dof = 2 * 16 * 3 + 3 * 784 + 1 * 3 * 3 + 2 * 3
    assert results["bytes_per_replica"] >= 3 * n_dof * 4
    target = 3 * n_dof * 4 + 16 * 3 * 4  # + one hidden layer (M x N) of temporaries
    assert results["memory_vs_target"] == pytest.approx(results["bytes_per_replica"] / target)
    assert f"{target / 1e6:.3f} MB): {results['memory_vs_target']:.2f}x" in out


def test_bench_rejects_bad_sizes():
    with pytest.raises(SystemExit):
        bench.parse_args(["--L", "1"])
    with pytest.raises(SystemExit):  # CUDA graphs need a GPU
        bench.parse_args(["--device", "cpu", "--cuda-graph-steps", "5"])


@pytest.mark.parametrize("argv, named", [
    (["--threads", "0"], "--threads"),
    (["--skip", "a,x"], "--skip: unknown path(s) x"),
    (["--device", "tpu9"], "--device tpu9"),
    (["--device", "meta"], "only cpu and cuda"),
])
def test_bench_names_the_bad_flag_before_any_work(argv, named, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)
    assert named in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_bench_refuses_cuda_without_a_gpu(capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--device", "cuda"])
    assert "no CUDA device is available here" in capsys.readouterr().err


def _compare_trees():
    spec = importlib.util.spec_from_file_location("compare_trees", ROOT / "benchmarks" / "compare_trees.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_tree_comparison_times_each_tree_in_its_own_process(capsys, tmp_path):
    compare = _compare_trees()
    ratio = compare.main(["--baseline", str(ROOT), "--rounds", "1", "--M", "12", "--N", "3", "--L", "3",
                          "--replicas", "2", "--steps", "3"])
    out = capsys.readouterr().out
    assert ratio > 0 and "baseline" in out and "this tree" in out and "x" in out.splitlines()[-1]
    with pytest.raises(SystemExit):
        compare.main(["--baseline", str(tmp_path)])  # not a checkout: refused before any run
    assert "no tdlm_lightning/bench.py" in capsys.readouterr().err


def test_the_gpu_traffic_model_counts_at_least_what_an_update_must_move(capsys):
    spec = importlib.util.spec_from_file_location("step_traffic", ROOT / "benchmarks" / "step_traffic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    before = hamiltonian.PRODUCTS_MIN_LAYER, hamiltonian.verified_marked_kernel
    kernels, update_bytes, state_bytes = module.main("--M 12 --N 3 --L 4 --replicas 2".split())
    # The CUDA kernel choices are undone.
    assert (hamiltonian.PRODUCTS_MIN_LAYER, hamiltonian.verified_marked_kernel) == before
    # An update reads x, v, the force and the noise and writes x and v: six state-sized passes at least.
    assert kernels > 10 and update_bytes >= 6 * state_bytes
    assert "bandwidth floor" in capsys.readouterr().out


def test_the_force_path_comparison_interleaves_both_paths_in_one_process(capsys):
    compare = _compare_trees()
    ratio = compare.main(["--baseline", str(ROOT), "--force-path-only", "--rounds", "2", "--M", "12", "--N", "3",
                          "--L", "3", "--replicas", "2", "--steps", "3"])
    lines = capsys.readouterr().out.splitlines()
    assert ratio > 0 and len(lines) == 5 and lines[-1].endswith(f"{ratio:.2f}x")
    assert [line.split()[2] for line in lines[:4]] == ["baseline", "this", "baseline", "this"]


def small_machine(seed: int = 0):
    """A benchmark machine (embedded MNIST images) small enough for a test."""
    torch.manual_seed(seed)
    return bench.make_machine(bench.parse_args(["--M", "40", "--N", "5", "--L", "4", "--replicas", "2"]))


def test_the_step_shares_the_cores_between_torch_the_kernels_and_the_noise_worker():
    class Optimizer:
        def __init__(self, prefetches_noise: bool) -> None:
            self.prefetches_noise = prefetches_noise

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(4)
        for worker, carry, torch_threads in ((False, True, 1), (True, True, 1), (True, False, 3), (False, False, 4)):
            with machine_module.cores_for_the_step(Optimizer(worker), carry):
                assert (torch.get_num_threads(), native.kernel_threads()) == (torch_threads, 4)
        with pytest.raises(RuntimeError, match="inside"):
            with machine_module.cores_for_the_step(Optimizer(False), True):
                raise RuntimeError("inside")
        assert (torch.get_num_threads(), native.kernel_threads()) == (4, 4)  # restored, also after an error
        torch.set_num_threads(1)
        with machine_module.cores_for_the_step(Optimizer(True), False):
            assert (torch.get_num_threads(), native.kernel_threads()) == (1, 1)  # one core: nothing to share
    finally:
        torch.set_num_threads(threads)


@pytest.mark.skipif(not (native.enabled() and upper_layers.checked_upper_kernel() and verified_marked_kernel()
                         and philox.verified_philox() and langevin.verified_fused_step()),
                    reason="compiled kernels unavailable or turned off by TDLM_NATIVE")
def test_where_the_kernels_carry_the_step_the_fused_step_makes_the_noise_on_the_same_trajectory(monkeypatch):
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", upper_layers.checked_upper_kernel)  # on any CPU
    monkeypatch.setattr(noise, "PREFETCH_MIN_NUMEL", 0)  # so that a worker would draw even this small a state
    carried = small_machine()
    default = carried.make_optimizer()  # velocities and noise key from the seed, as below
    drawn_ahead = small_machine()
    worker = drawn_ahead.make_optimizer(prefetch_noise=True)
    assert carried.kernels_carry_the_step(default) and not default.prefetches_noise and worker.prefetches_noise
    carried.integrate(6, default)
    drawn_ahead.integrate(6, worker)
    assert (default.noise_path, worker.noise_path) == ("made inside the fused step", "drawn ahead on a worker thread")
    for a, b in zip(carried.state, drawn_ahead.state):
        assert torch.equal(a, b)
    assert default._noise.buffers() == []  # no noise buffer is held
    monkeypatch.setattr(hamiltonian, "verified_upper_kernel", lambda: None)  # the upper layers in torch
    plain = small_machine()
    optimizer = plain.make_optimizer()
    assert not plain.kernels_carry_the_step(optimizer)
    assert optimizer.prefetches_noise == (len(os.sched_getaffinity(0)) > 1)  # the optimizer's own default

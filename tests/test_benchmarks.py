"""The benchmark scripts run and measure what they claim; the integrator allocates nothing per step."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

import bench
from conftest import needs_native
from tdlm_lightning.physics.hamiltonian import reference_layer_energies

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
def test_integrate_allocates_nothing_that_persists_per_step(backend):
    machine = bench.make_machine(bench.parse_args(f"--M 12 --N 3 --L 4 --replicas 2 --backend {backend}".split()))
    optimizer = machine.make_optimizer()
    machine.integrate(3, optimizer)
    before = bench.held_memory(machine, optimizer)
    grads = [p.grad.data_ptr() for p in machine.parameters()]
    machine.integrate(10, optimizer)
    assert bench.held_memory(machine, optimizer) == before
    assert [p.grad.data_ptr() for p in machine.parameters()] == grads


def test_naive_baseline_has_the_same_energy(make_state):
    state, images, labels = make_state(depth=4, replicas=2, n_train=6, width=3, n_input=8)
    energies = reference_layer_energies(state, images, labels).sum(dim=1)
    for a in range(2):
        naive = bench.NaiveReplica(state, a)(images, labels)
        torch.testing.assert_close(naive.detach(), energies[a], rtol=1e-12, atol=0)


def test_benchmark_runs_end_to_end_on_a_tiny_config(capsys):
    results = bench.main("--M 16 --N 3 --L 3 --replicas 2 --steps 4 --naive-steps 2 --threads 1".split())
    out = capsys.readouterr().out
    for key in ("a", "b", "c", "memory_vs_floor"):
        assert math.isfinite(results[key]) and results[key] > 0, key
    assert "(b)/(a)" in out and "(c)/(b)" in out and "replica-steps/s" in out and out.startswith("CPU: ")
    # State + velocity + force is the floor (3 numbers per degree of freedom).
    assert results["memory_vs_floor"] >= 1


@pytest.mark.parametrize("argv, named", [
    (["--L", "1"], "--L must be an integer >= 2"),
    (["--threads", "0"], "--threads"),
    (["--skip", "a,x"], "--skip: unknown path(s) x"),
    (["--device", "meta"], "only cpu and cuda"),
    (["--backend", "fast"], "--backend"),
    (["--cuda-graph-steps", "5", "--device", "cpu"], "--cuda-graph-steps needs --device cuda"),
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


@pytest.mark.slow
def test_the_tree_comparison_times_each_tree_in_its_own_process(capsys, tmp_path):
    compare = load_script("compare_trees")
    ratio = compare.main(["--baseline", str(ROOT), "--rounds", "1", "--M", "12", "--N", "3", "--L", "3",
                          "--replicas", "2", "--steps", "3"])
    out = capsys.readouterr().out
    assert ratio > 0 and "baseline" in out and "this tree" in out and "x" in out.splitlines()[-1]
    with pytest.raises(SystemExit):
        compare.main(["--baseline", str(tmp_path)])  # not a checkout: refused before any run
    assert "no benchmarks/bench.py" in capsys.readouterr().err


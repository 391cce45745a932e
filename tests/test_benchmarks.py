"""The benchmark scripts run and measure what they claim; the integrator allocates nothing per step."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace as dataclass_replace
from pathlib import Path

import pytest
import torch

import bench
import roofline
import scaling
from conftest import needs_native
from simulations import small_simulation
from tdlm_lightning.physics.hamiltonian import reference_layer_energies

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
def test_integrate_allocates_nothing_that_persists_per_step(backend):
    simulation = small_simulation(n_train=12, width=3, backend=backend)
    simulation.make_optimizer()
    simulation.advance(3)
    before = bench.held_memory(simulation)
    grads = [p.grad.data_ptr() for p in simulation.state]
    simulation.advance(10)
    assert bench.held_memory(simulation) == before
    assert [p.grad.data_ptr() for p in simulation.state] == grads


def test_naive_baseline_has_the_same_energy(make_state):
    state, images, labels = make_state(depth=4, replicas=2, n_train=6, width=3, n_input=8)
    energies = reference_layer_energies(state, images, labels).sum(dim=1)
    for a in range(2):
        naive = bench.NaiveReplica(state, a)(images, labels)
        torch.testing.assert_close(naive.detach(), energies[a], rtol=1e-12, atol=0)


def test_benchmark_runs_end_to_end_on_a_tiny_config(capsys):
    results = bench.main("--M 16 --N 3 --L 3 --replicas 2 --steps 4 --naive-steps 2 --threads 1 --skip r".split())
    out = capsys.readouterr().out
    for key in ("a", "b", "c", "memory_vs_floor"):
        assert math.isfinite(results[key]) and results[key] > 0, key
    assert "(b)/(a)" in out and "(c)/(b)" in out and "replica-steps/s" in out and out.startswith("CPU: ")
    # State + velocity + force is the floor (3 numbers per degree of freedom).
    assert results["memory_vs_floor"] >= 1


@pytest.mark.parametrize("argv, named", [
    (["--L", "1"], "--L must be an integer >= 2"),
    (["--threads", "0"], "--threads"),
    (["--skip", "a,x"], "--skip: unknown part(s) x"),
    (["--figure", "out.png"], "--figure needs --scaling"),
    (["--device", "meta"], "only cpu and cuda"),
    (["--backend", "fast"], "--backend"),
    (["--cuda-graph-steps", "5", "--device", "cpu"], "--cuda-graph-steps needs --device cuda"),
])
def test_bench_names_the_bad_flag_before_any_work(argv, named, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)
    assert named in capsys.readouterr().err


@needs_native
def test_the_roofline_counts_what_the_kernels_do_and_rates_them_against_measured_limits(capsys):
    limits = roofline.measure_limits(size=128, copy_bytes=1 << 22, repeats=1)
    assert limits.ops_per_s > 1e8 and limits.bytes_per_s > 1e8  # any CPU of this century
    machine = small_simulation(n_train=40, width=4)
    work = roofline.step_work(machine)
    assert work["forces"] == roofline.combined(work["first layer"], work["layer kernel"])
    state_bytes = sum(t.numel() * t.element_size() for t in machine.state)
    # The update reads x, v and the force and writes x and v: five state-sized passes.
    assert work["update"].bytes == 5 * state_bytes and work["noise"].bytes == state_bytes
    # The layer kernel's three small products per layer grow as N^2, its elementwise work as N.
    wider = roofline.step_work(small_simulation(n_train=40, width=8))
    assert 2 * work["layer kernel"].ops < wider["layer kernel"].ops < 4 * work["layer kernel"].ops
    optimizer = machine.make_optimizer()
    machine.advance(2)
    fractions = roofline.report(machine, optimizer, step_seconds=1e-3, repeats=1, limits=limits)
    out = capsys.readouterr().out
    # (the first layer's row is the forces' time less the layer kernel's, left out if not positive)
    assert {"layer kernel", "forces", "noise", "update", "whole step"} <= set(fractions)
    assert all(math.isfinite(f) and f > 0 for f in fractions.values())
    assert "G op/s" in out and "GB/s" in out and "binding" in out


def test_the_scaling_table_varies_one_axis_at_a_time_in_both_dtypes(tmp_path, monkeypatch):
    shapes = scaling.shapes()
    assert {s["dtype"] for s in shapes} == set(scaling.DTYPES)
    for axis, values in scaling.AXES.items():
        along = {s[axis] for s in shapes if all(s[k] == v for k, v in scaling.BASE.items() if k != axis)}
        assert along == set(values), axis
    assert len(shapes) == len({tuple(sorted(s.items())) for s in shapes})  # no shape twice
    monkeypatch.setattr(scaling, "MIN_SECONDS", 0.0)
    args = bench.parse_args("--L 3 --threads 1".split())
    rows = [scaling.measure(args, {"M": m, "N": 3, "replicas": 2, "dtype": "float64"}) for m in (8, 16)]
    assert all(r.steps_per_s > 0 and r.mb_per_replica > 0 and r.dof > 0 for r in rows)
    assert rows[1].dof > rows[0].dof  # the spins grow with M
    assert math.isclose(rows[0].us_per_replica_step, 1e6 / (rows[0].steps_per_s * 2))
    figure = tmp_path / "scaling.png"
    scaling.draw([dataclass_replace(r, M=scaling.BASE["M"], N=scaling.BASE["N"], replicas=scaling.BASE["replicas"])
                  for r in rows[:1]], figure, "tiny")
    assert figure.stat().st_size > 1000


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_bench_refuses_cuda_without_a_gpu(capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--device", "cuda"])
    assert "no CUDA device is available here" in capsys.readouterr().err


@pytest.mark.slow
def test_the_tree_comparison_times_each_tree_in_its_own_process(capsys, tmp_path):
    compare = load_script("compare_trees")
    (ratio,) = compare.main(["--baseline", str(ROOT), "--rounds", "1", "--M", "12", "--N", "3", "--L", "3",
                             "--replicas", "2", "--steps", "3"])  # one run: the flags' shape
    out = capsys.readouterr().out
    assert ratio > 0 and "baseline" in out and "this tree" in out and "x" in out.splitlines()[-1]
    with pytest.raises(SystemExit):
        compare.main(["--baseline", str(tmp_path)])  # not a checkout: refused before any run
    assert "no benchmarks/bench.py" in capsys.readouterr().err


def test_the_tree_comparison_of_the_table_runs_every_shape_the_benchmark_accepts():
    runs = load_script("compare_trees").table_runs(["--threads", "1"])
    assert len(runs) == len(scaling.shapes())
    for run in runs:
        args = bench.parse_args(run["argv"])
        assert args.threads == 1 and run["seconds"] > 0

